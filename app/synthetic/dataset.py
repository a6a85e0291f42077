"""A synthetic town written as a dataset in the real input formats, and read back.

map.pcd, trajectory.tum (T_world_lidar: x forward, y left, z up), queries/NNNN.png (BGR) and queries.json
(intrinsics, each query's T_world_camera (x right, y down, z forward), the generating config).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from app.config import SyntheticTownConfig
from app.errors import ImageError, LidarRelocError
from app.geometry import quaternion_xyzw
from app.io.pointcloud import write_pcd
from app.io.trajectory import write_tum
from app.io.types import PinholeCamera
from app.synthetic.camera import SyntheticQuery, simulate_queries
from app.synthetic.lidar import simulate_mapping_drive
from app.synthetic.town import generate_town

FORMAT_VERSION = 1


class SyntheticDatasetError(LidarRelocError):
    code = "invalid_synthetic_dataset"


@dataclass(frozen=True)
class SyntheticDatasetPaths:
    root: Path
    map_pcd: Path
    trajectory_tum: Path
    queries_json: Path
    query_images: list[Path]


def write_synthetic_dataset(
    out_dir: str | Path, config: SyntheticTownConfig, workers: int = 1, pcd_encoding: str = "binary"
) -> SyntheticDatasetPaths:
    """Generate the town of `config`, drive it, render its queries, and write everything under out_dir."""
    root = Path(out_dir)
    (root / "queries").mkdir(parents=True, exist_ok=True)
    town = generate_town(config)
    cloud, trajectory = simulate_mapping_drive(town, config, workers=workers)
    map_pcd, trajectory_tum = root / "map.pcd", root / "trajectory.tum"
    write_pcd(map_pcd, cloud, encoding=pcd_encoding)
    write_tum(trajectory_tum, trajectory)
    queries = simulate_queries(town, config)
    images, records = [], []
    for k, query in enumerate(queries):
        path = root / "queries" / f"{k:04d}.png"
        cv2.imwrite(str(path), query.image_bgr)
        images.append(path)
        records.append(
            {
                "image": str(path.relative_to(root)),
                "T_world_camera": query.T_world_camera.tolist(),
                "position": query.T_world_camera[:3, 3].tolist(),
                "quaternion_xyzw": quaternion_xyzw(query.T_world_camera).tolist(),
                "route_s_m": query.route_s_m,
            }
        )
    camera = queries[0].camera if queries else None
    document = {
        "format_version": FORMAT_VERSION,
        "camera": None if camera is None else camera_to_dict(camera),
        "queries": records,
        "map": {
            "cloud": map_pcd.name,
            "trajectory": trajectory_tum.name,
            "points": len(cloud),
            "scans": len(trajectory),
            "route_length_m": town.route_length_m,
        },
        "config": dataclasses.asdict(config),
    }
    queries_json = root / "queries.json"
    queries_json.write_text(json.dumps(document, indent=1))
    return SyntheticDatasetPaths(root, map_pcd, trajectory_tum, queries_json, images)


def camera_to_dict(camera: PinholeCamera) -> dict:
    return {
        "width": camera.width,
        "height": camera.height,
        "fx": camera.fx,
        "fy": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
        "distortion": list(camera.distortion),
    }


def read_synthetic_queries(queries_json: str | Path) -> list[SyntheticQuery]:
    path = Path(queries_json)
    try:
        document = json.loads(path.read_text())
        cam = document["camera"]
        records = document["queries"]
        camera = (
            None
            if cam is None
            else PinholeCamera(
                int(cam["width"]),
                int(cam["height"]),
                float(cam["fx"]),
                float(cam["fy"]),
                float(cam["cx"]),
                float(cam["cy"]),
                tuple(cam.get("distortion", ())),
            )
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SyntheticDatasetError(f"cannot read queries: {exc}", source=str(path)) from None
    queries = []
    for k, record in enumerate(records):
        image_path = path.parent / record["image"]
        image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
        if image is None:
            raise ImageError("cannot decode query image", source=str(image_path))
        pose = np.asarray(record["T_world_camera"], dtype=np.float64)
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise SyntheticDatasetError(
                f"queries[{k}].T_world_camera is not a finite 4x4 matrix", source=str(path)
            )
        if camera is None:
            raise SyntheticDatasetError(f"queries[{k}] but no camera", source=str(path))
        queries.append(SyntheticQuery(image, camera, pose, float(record.get("route_s_m", 0.0))))
    return queries
