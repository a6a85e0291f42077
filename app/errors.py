"""Typed input errors: each names its input and problem; the service maps it to a 4xx with a ``code``."""

from __future__ import annotations


class LidarRelocError(Exception):
    """Base class: something about the input or the request is wrong (never a bug in the service)."""

    code: str = "invalid_input"

    def __init__(self, message: str, *, source: str | None = None) -> None:
        self.source = source
        super().__init__(f"{source}: {message}" if source else message)


class PointCloudError(LidarRelocError):
    """A point cloud cannot be read or is unusable (no intensity, NaN coordinates, empty, ...)."""

    code = "invalid_point_cloud"


class TrajectoryError(LidarRelocError):
    code = "invalid_trajectory"


class SequenceError(LidarRelocError):
    """A KITTI-layout sequence directory is incomplete or inconsistent."""

    code = "invalid_sequence"


class ImageError(LidarRelocError):
    code = "invalid_image"


class CameraError(LidarRelocError):
    """Camera intrinsics are non-finite, non-positive or inconsistent with the image."""

    code = "invalid_camera"


class ModelError(LidarRelocError):
    """A feature model file is missing or does not match its manifest."""

    code = "model_unavailable"


class MapDatabaseError(LidarRelocError):
    """A map database on disk is missing, of an unknown version or corrupt."""

    code = "invalid_map_database"
