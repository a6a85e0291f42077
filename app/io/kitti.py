"""KITTI odometry sequences: ``calib.txt`` (P0..P3 rectified 3×4, ``Tr`` LiDAR -> cam0), ``poses.txt``
(3×4 ``T_world_cam0`` per frame), ``times.txt``, ``velodyne/NNNNNN.bin``, ``image_K/NNNNNN.png``."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from functools import cached_property
from pathlib import Path

import numpy as np

from app.config import MapBuildConfig
from app.errors import LidarRelocError, SequenceError
from app.geometry import invert_pose, make_pose
from app.io.deskew import deskew_scan, sensor_twist
from app.io.mapbuild import build_map_from_scans, estimate_rings
from app.io.pointcloud import read_point_cloud
from app.io.trajectory import read_kitti_poses
from app.io.types import PinholeCamera, PointCloud, Trajectory

CALIB_KEYS = ("P0", "P1", "P2", "P3")


def parse_frames(spec: str) -> range | list[int]:
    """Frames of a CLI string: ``"0:51:2"`` (Python slice, end excluded), ``"3,7,9"`` or ``"12"``."""
    text = spec.strip()
    try:
        if ":" in text:
            parts = [int(p) if p.strip() else None for p in text.split(":")]
            if len(parts) > 3:
                raise ValueError
            start, stop, step = (parts + [None, None])[:3]
            if stop is None:
                raise SequenceError(f"frame range '{spec}' needs an end (e.g. 0:51:2)", source="--frames")
            if step is not None and step <= 0:
                raise ValueError
            frames: range | list[int] = range(start or 0, stop, step or 1)
        else:
            frames = [int(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise SequenceError(
            f"cannot read frame selection '{spec}' (expected start:stop[:step] or a,b,c)", source="--frames"
        ) from None
    if len(frames) == 0 or min(frames) < 0:
        raise SequenceError(f"frame selection '{spec}' selects no valid frame", source="--frames")
    return frames


def _camera_index(camera: int | str) -> int:
    index = int(str(camera).removeprefix("image_").removeprefix("cam")) if str(camera).strip() else -1
    if index not in range(4):
        raise SequenceError(f"unknown camera '{camera}' (expected 0-3, 'cam2' or 'image_2')")
    return index


class KittiSequence:
    """One KITTI sequence directory; ``deskew`` only for raw drives (odometry scans are compensated)."""

    def __init__(self, root: str | Path, deskew: bool = False) -> None:
        self.root = Path(root)
        self.deskew = bool(deskew)
        if not self.root.is_dir():
            raise SequenceError("sequence directory not found", source=str(self.root))
        for required in ("calib.txt", "poses.txt", "velodyne"):
            if not (self.root / required).exists():
                raise SequenceError(f"missing {required}", source=str(self.root))
        self.calib = self._read_calib(self.root / "calib.txt")
        try:
            self.poses_cam0 = read_kitti_poses(self.root / "poses.txt").poses
        except LidarRelocError as error:
            raise SequenceError(str(error), source=str(self.root)) from error
        self.times = self._read_times(self.root / "times.txt", len(self.poses_cam0))
        indices = sorted(int(p.stem) for p in (self.root / "velodyne").glob("*.bin") if p.stem.isdigit())
        self.frames = [i for i in indices if i < len(self.poses_cam0)]
        if not self.frames:
            raise SequenceError("no velodyne/NNNNNN.bin scan with a pose", source=str(self.root))
        if self.deskew and self.times is None:
            raise SequenceError("de-skewing needs times.txt (the motion per second)", source=str(self.root))

    @staticmethod
    def _read_calib(path: Path) -> dict[str, np.ndarray]:
        """P0..P3 as 3×4 and Tr (LiDAR -> cam0) as 4×4."""
        entries: dict[str, np.ndarray] = {}
        for number, line in enumerate(path.read_text().splitlines(), start=1):
            if ":" not in line:
                continue
            key, values = line.split(":", 1)
            try:
                numbers = np.array([float(v) for v in values.split()])
            except ValueError:
                raise SequenceError(f"line {number}: not a number in '{key}'", source=str(path)) from None
            if numbers.size != 12:
                raise SequenceError(
                    f"line {number}: '{key}' has {numbers.size} values, not 12", source=str(path)
                )
            entries[key.strip()] = numbers.reshape(3, 4)
        tr = entries.get("Tr", entries.get("Tr_velo_to_cam"))
        missing = [k for k in CALIB_KEYS if k not in entries] + (["Tr"] if tr is None else [])
        if missing:
            raise SequenceError(f"missing {', '.join(missing)}", source=str(path))
        assert tr is not None
        calib = {k: entries[k] for k in CALIB_KEYS}
        calib["Tr"] = np.vstack([tr, [0.0, 0.0, 0.0, 1.0]])
        return calib

    @staticmethod
    def _read_times(path: Path, n_poses: int) -> np.ndarray | None:
        if not path.exists():
            return None
        try:
            times = np.loadtxt(path, dtype=np.float64, ndmin=1)
        except ValueError as error:
            raise SequenceError(f"unreadable times ({error})", source=str(path)) from error
        if times.shape != (n_poses,):
            raise SequenceError(f"{times.size} timestamps for {n_poses} poses", source=str(path))
        return times

    def _check_frame(self, i: int) -> int:
        if i not in self.frames:
            raise SequenceError(
                f"frame {i} is not available "
                f"(frames {self.frames[0]}..{self.frames[-1]}, {len(self.frames)} in all)",
                source=str(self.root),
            )
        return int(i)

    def scan_path(self, i: int) -> Path:
        return self.root / "velodyne" / f"{self._check_frame(i):06d}.bin"

    def image_path(self, i: int, camera: int | str = 2) -> Path:
        return self.root / f"image_{_camera_index(camera)}" / f"{self._check_frame(i):06d}.png"

    def read_scan(self, i: int) -> PointCloud:
        """Scan i in the LiDAR frame, with ring ids from its point order (de-skewed with ``deskew``)."""
        cloud = read_point_cloud(self.scan_path(i))
        scan = PointCloud(cloud.xyz, cloud.intensity, estimate_rings(cloud.xyz), None, cloud.source)
        if not self.deskew:
            return scan
        poses = np.stack([self.T_world_lidar(f) for f in self.frames])
        assert self.times is not None  # __init__ requires times.txt to de-skew
        twist = sensor_twist(poses, self.times[self.frames], self.frames.index(i))
        return deskew_scan(scan, twist)

    @cached_property
    def image_size(self) -> tuple[int, int]:
        import cv2

        for camera in range(4):
            for i in self.frames:
                path = self.root / f"image_{camera}" / f"{i:06d}.png"
                if path.exists():
                    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                    if image is None:
                        raise SequenceError("unreadable image", source=str(path))
                    return int(image.shape[1]), int(image.shape[0])
                break
        raise SequenceError("no image_K/NNNNNN.png to take the image size from", source=str(self.root))

    def camera_intrinsics(self, camera: int | str = 2) -> PinholeCamera:
        """Pinhole intrinsics of rectified camera k from P_k (no distortion: the images are rectified)."""
        projection = self.calib[f"P{_camera_index(camera)}"]
        width, height = self.image_size
        fx, fy, cx, cy = (float(v) for v in projection[[0, 1, 0, 1], [0, 1, 2, 2]])
        return PinholeCamera(width, height, fx, fy, cx, cy)

    def T_camera_cam0(self, camera: int | str) -> np.ndarray:
        """Rectified camera k relative to cam0: a pure translation K⁻¹·P_k[:, 3]."""
        projection = self.calib[f"P{_camera_index(camera)}"]
        return make_pose(np.eye(3), np.linalg.solve(projection[:, :3], projection[:, 3]))

    def T_world_camera(self, i: int, camera: int | str = 2) -> np.ndarray:
        """T_world_camk of frame i = T_world_cam0 · inv(T_camk_cam0)."""
        return self.poses_cam0[self._check_frame(i)] @ invert_pose(self.T_camera_cam0(camera))

    def T_world_lidar(self, i: int) -> np.ndarray:
        """T_world_lidar of frame i = T_world_cam0 · Tr (LiDAR axes: x forward, y left, z up)."""
        return self.poses_cam0[self._check_frame(i)] @ self.calib["Tr"]

    def lidar_trajectory(self, frames: Sequence[int] | None = None) -> Trajectory:
        frames = list(self.frames if frames is None else frames)
        poses = np.stack([self.T_world_lidar(i) for i in frames])
        times = None if self.times is None else self.times[frames]
        return Trajectory(poses, times, f"{self.root}/poses.txt (LiDAR)")

    def build_map(
        self,
        frames: Sequence[int] | None = None,
        config: MapBuildConfig | None = None,
        progress: Callable[[int, int], None] | None = None,
    ) -> tuple[PointCloud, Trajectory]:
        """Map cloud (world frame) from the scans of ``frames``; progress(done, total) after each scan."""
        config = config or MapBuildConfig()
        frames = list(self.frames if frames is None else frames)
        if not frames:
            raise SequenceError("no frames selected", source=str(self.root))
        for i in frames:
            self._check_frame(i)
        scans = []
        for done, i in enumerate(frames, start=1):
            scans.append(self.read_scan(i))
            if progress is not None:
                progress(done, len(frames))
        trajectory = self.lidar_trajectory(frames)
        name = f"{self.root.name} frames {frames[0]}..{frames[-1]} ({len(frames)} scans)"
        return build_map_from_scans(scans, trajectory.poses, config, source=name), trajectory
