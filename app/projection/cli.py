"""``project-kitti`` and ``project``: per pose k ``pano_KKKK.png`` and ``pano_KKKK.npz`` (``point_index``
int32, -1 empty; ``depth`` float32 m, 0 empty; ``pose`` T_map_pano), ``panoramas.json``, and for
project-kitti the map as ``cloud.pcd`` (the indices index its points)."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer

from app.config import ConfigOverrideError, MapBuildConfig, ProjectionConfig, resolve_config
from app.errors import LidarRelocError
from app.io.kitti import KittiSequence, parse_frames
from app.io.pointcloud import read_point_cloud, write_pcd
from app.io.trajectory import check_trajectory_fits_cloud, read_trajectory
from app.projection.panorama import MapProjector
from app.projection.sampling import sample_poses_by_distance

OutOption = Annotated[Path, typer.Option(help="Output directory (created if missing).")]
IntervalOption = Annotated[
    float, typer.Option(help="Distance between projection poses along the trajectory (m).")
]
RadiusOption = Annotated[
    float, typer.Option(help="Map points within this range of a pose are projected (m).")
]
FaceOption = Annotated[int, typer.Option(help="Face size in px (a panorama is 4*face x face).")]
# Bool options are flags (metavar "": typer's rich help would show "<bool>" as if they took a value).
HecOption = Annotated[
    bool, typer.Option("--hec/--cube", help="HEC faces, or the plain perspective cube.", metavar="")
]
EqualizeOption = Annotated[bool, typer.Option(help="Rank-equalize the map's intensities.", metavar="")]
ClaheOption = Annotated[bool, typer.Option(help="CLAHE on each panorama.", metavar="")]
SoftOption = Annotated[
    bool, typer.Option(help="Soft z-buffer (depth-band mean) instead of the nearest point.", metavar="")
]
LimitOption = Annotated[int | None, typer.Option(help="Write only the first N panoramas.")]


def _projection_config(
    interval: float, radius: float, face_px: int, hec: bool, equalize: bool, clahe: bool, soft_zbuffer: bool
) -> ProjectionConfig:
    fields = {
        "interval_m": interval,
        "radius_m": radius,
        "face_px": face_px,
        "hec": hec,
        "equalization": equalize,
        "clahe": clahe,
        "soft_zbuffer": soft_zbuffer,
    }
    try:
        return resolve_config(sections={"projection": fields}).projection
    except ConfigOverrideError as exc:  # e.g. --face-px 8
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


def write_panoramas(
    cloud, trajectory, config: ProjectionConfig, out: Path, cloud_file: str, limit: int | None = None
) -> int:
    """Write the panoramas of the cloud every ``config.interval_m`` along the trajectory to ``out``."""
    from tqdm import tqdm

    poses = sample_poses_by_distance(trajectory, config.interval_m)
    if limit is not None:
        poses = poses[: max(limit, 0)]
    out.mkdir(parents=True, exist_ok=True)
    projector = MapProjector(cloud, config)
    started = time.perf_counter()
    for k, pose in enumerate(tqdm(poses, desc="panoramas", unit="pano")):
        panorama = projector.project_panorama(pose)
        cv2.imwrite(str(out / f"pano_{k:04d}.png"), panorama.image)
        np.savez_compressed(
            out / f"pano_{k:04d}.npz",
            point_index=panorama.point_index,
            depth=panorama.depth,
            pose=panorama.pose,
        )
    manifest = {
        "cloud": cloud_file,
        "points": len(cloud),
        "panoramas": len(poses),
        "poses_T_map_pano": poses.reshape(len(poses), 16).tolist(),
        "projection": dataclasses.asdict(config),
        "seconds": round(time.perf_counter() - started, 3),
    }
    (out / "panoramas.json").write_text(json.dumps(manifest, indent=1) + "\n")
    return len(poses)


def project_kitti(
    directory: Annotated[
        Path, typer.Argument(help="KITTI odometry sequence (velodyne/, poses.txt, calib.txt).")
    ],
    out: OutOption,
    frames: Annotated[
        str, typer.Option(help="Scans to build the map from: start:stop[:step] or a,b,c.")
    ] = "0:51:2",
    interval: IntervalOption = 1.0,
    radius: RadiusOption = 50.0,
    face_px: FaceOption = 480,
    hec: HecOption = True,
    equalize: EqualizeOption = True,
    clahe: ClaheOption = True,
    soft_zbuffer: SoftOption = True,
    static_min_scans: Annotated[
        int, typer.Option(help="Static-map filter: drop cells seen by fewer scans (0: off).")
    ] = MapBuildConfig().static_min_scans,
    ring_normalization: Annotated[
        bool, typer.Option(help="Per-laser intensity normalization.", metavar="")
    ] = True,
    limit: LimitOption = None,
) -> None:
    """Build the map of a KITTI sequence and write its HEC panoramas (PNG) and index arrays (npz)."""
    build = dataclasses.replace(
        MapBuildConfig(), static_min_scans=static_min_scans, ring_normalization=ring_normalization
    )
    config = _projection_config(interval, radius, face_px, hec, equalize, clahe, soft_zbuffer)
    try:
        cloud, trajectory = KittiSequence(directory).build_map(parse_frames(frames), build)
        out.mkdir(parents=True, exist_ok=True)
        write_pcd(out / "cloud.pcd", cloud)
        count = write_panoramas(cloud, trajectory, config, out, "cloud.pcd", limit)
    except LidarRelocError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"{out}: {count} panoramas of a {len(cloud)}-point map (cloud.pcd)")


def project(
    cloud_path: Annotated[
        Path, typer.Argument(help="Map point cloud with intensity (PCD, PLY, LAS/LAZ, bin, npy).")
    ],
    trajectory_path: Annotated[Path, typer.Argument(help="Trajectory of the mapping sensor (TUM or KITTI).")],
    out: OutOption,
    interval: IntervalOption = 1.0,
    radius: RadiusOption = 50.0,
    face_px: FaceOption = 480,
    hec: HecOption = True,
    equalize: EqualizeOption = True,
    clahe: ClaheOption = True,
    soft_zbuffer: SoftOption = True,
    limit: LimitOption = None,
) -> None:
    """Write the HEC panoramas (PNG) and index arrays (npz) of a cloud along a trajectory."""
    config = _projection_config(interval, radius, face_px, hec, equalize, clahe, soft_zbuffer)
    try:
        cloud = read_point_cloud(cloud_path)
        trajectory = read_trajectory(trajectory_path)
        check_trajectory_fits_cloud(trajectory, cloud)
        count = write_panoramas(cloud, trajectory, config, out, str(cloud_path.resolve()), limit)
    except LidarRelocError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"{out}: {count} panoramas of {cloud_path} ({len(cloud)} points)")


def register(app: typer.Typer) -> None:
    app.command("project-kitti")(project_kitti)
    app.command("project")(project)
