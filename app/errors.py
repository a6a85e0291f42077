"""Typed input errors naming their input; the service answers them with a 4xx and their ``code``."""

from __future__ import annotations


class LidarRelocError(Exception):
    """Something about the input or the request is wrong (never a bug in the service)."""

    code: str = "invalid_input"

    def __init__(self, message: str, *, source: str | None = None) -> None:
        self.source = source
        super().__init__(f"{source}: {message}" if source else message)


class PointCloudError(LidarRelocError):
    code = "invalid_point_cloud"


class TrajectoryError(LidarRelocError):
    code = "invalid_trajectory"


class SequenceError(LidarRelocError):
    code = "invalid_sequence"


class ImageError(LidarRelocError):
    code = "invalid_image"


class CameraError(LidarRelocError):
    code = "invalid_camera"


class ModelError(LidarRelocError):
    code = "model_unavailable"


class MapDatabaseError(LidarRelocError):
    code = "invalid_map_database"
