"""Data that flows out of ``app.io`` into the rest of the pipeline."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class PointCloud:
    xyz: np.ndarray  # (N, 3) float64 m
    intensity: np.ndarray  # (N,) float32, sensor scale until the map build
    ring: np.ndarray | None = None  # (N,) int16 laser, -1 unknown
    scan_id: np.ndarray | None = None  # (N,) int32
    source: str = ""
    motion_compensated: bool = False  # already de-skewed

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def subset(self, mask_or_index: np.ndarray) -> PointCloud:
        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[mask_or_index]

        return PointCloud(
            self.xyz[mask_or_index],
            self.intensity[mask_or_index],
            pick(self.ring),
            pick(self.scan_id),
            self.source,
            self.motion_compensated,
        )


@dataclass(frozen=True)
class Trajectory:
    """A sequence of sensor poses T_world_sensor, (N, 4, 4) float64, with optional (N,) timestamps (s)."""

    poses: np.ndarray
    timestamps: np.ndarray | None = None
    source: str = ""

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics with optional OpenCV distortion coefficients (k1, k2, p1, p2[, k3, ...])."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = field(default_factory=tuple)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def vertical_fov_rad(self) -> float:
        return float(np.arctan(self.cy / self.fy) + np.arctan((self.height - self.cy) / self.fy))

    @property
    def horizontal_fov_rad(self) -> float:
        return float(np.arctan(self.cx / self.fx) + np.arctan((self.width - self.cx) / self.fx))


def scale_camera(camera: PinholeCamera, scale: float, width: int, height: int) -> PinholeCamera:
    """Intrinsics of the image resized by ``scale`` to width x height (pixel centres kept consistent)."""
    return PinholeCamera(
        width=width,
        height=height,
        fx=camera.fx * scale,
        fy=camera.fy * scale,
        cx=(camera.cx + 0.5) * scale - 0.5,
        cy=(camera.cy + 0.5) * scale - 0.5,
        distortion=camera.distortion,
    )
