"""De-skewing of spinning-LiDAR sweeps to the forward-facing moment along the twist (KITTI raw: 0.1 s,
clockwise from behind the car); KITTI odometry scans are compensated already (``motion_compensated``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from app.errors import PointCloudError
from app.geometry import invert_pose
from app.io.types import PointCloud

SWEEP_S = 0.1  # HDL-64E at 10 Hz


def point_time_offsets_s(xyz: np.ndarray, sweep_s: float = SWEEP_S) -> np.ndarray:
    """(N,) capture time (s) from the forward-facing moment, in [-sweep/2, sweep/2] (azimuth falls)."""
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    return -azimuth / (2 * np.pi) * sweep_s


def sensor_twist(T_world_sensor: np.ndarray, times_s: np.ndarray, index: int) -> np.ndarray:
    """(6,) body-frame velocity (rad/s, then m/s) at pose ``index``: central difference of its neighbours."""
    n = len(T_world_sensor)
    if n < 2:
        raise PointCloudError("de-skewing needs at least two poses to know the motion")
    before, after = max(index - 1, 0), min(index + 1, n - 1)
    dt = float(times_s[after] - times_s[before])
    if not np.isfinite(dt) or dt <= 0:
        raise PointCloudError(f"timestamps of poses {before} and {after} do not increase ({dt} s)")
    relative = invert_pose(T_world_sensor[before]) @ T_world_sensor[after]
    # Both rates are expressed in the frame of pose ``index`` (the reference of the sweep).
    to_reference = (invert_pose(T_world_sensor[index]) @ T_world_sensor[before])[:3, :3]
    angular = to_reference @ (Rotation.from_matrix(relative[:3, :3]).as_rotvec() / dt)
    linear = to_reference @ (relative[:3, 3] / dt)
    return np.concatenate([angular, linear])


def deskew_scan(scan: PointCloud, twist: np.ndarray, sweep_s: float = SWEEP_S) -> PointCloud:
    """The scan in the sensor frame of the forward-facing moment (constant twist); raises if already done."""
    if scan.motion_compensated:
        raise PointCloudError(
            "the scan is already motion compensated; de-skewing it again would smear it",
            source=scan.source or None,
        )
    twist = np.asarray(twist, np.float64).reshape(6)
    offsets = point_time_offsets_s(scan.xyz, sweep_s)
    rotations = Rotation.from_rotvec(offsets[:, None] * twist[None, :3])
    xyz = rotations.apply(scan.xyz) + offsets[:, None] * twist[None, 3:]
    return PointCloud(xyz, scan.intensity, scan.ring, scan.scan_id, scan.source, motion_compensated=True)
