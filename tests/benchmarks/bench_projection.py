"""Projection speed on kitti-odom04: map from all 51 scans, a 1920x480 HEC panorama every 1 m, and perspective
renders at the camera-2 poses.

Run: ``python3 tests/benchmarks/bench_projection.py`` (from the repository root). Prints progress lines, then
one JSON object on the last line: points in the map, panoramas, seconds per panorama (wall and CPU), peak
RSS, and the perspective renderer's time for a 1226x370 view. Targets: <= 0.25 s per panorama, whole run
within 2 GB, <= 100 ms per perspective render. The machine's load average is printed too: wall times on a
shared 2-core machine depend on what else runs.
"""

from __future__ import annotations

import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))
DATA = REPO / ".." / "shared" / "data" / "kitti-odom04"


def main() -> None:
    from app.config import MapBuildConfig, ProjectionConfig
    from app.io.kitti import KittiSequence
    from app.projection import MapProjector, sample_poses_by_distance

    if not DATA.is_dir():
        print(json.dumps({"skipped": f"{DATA} not found"}))
        return
    config = ProjectionConfig()
    started = time.perf_counter()
    sequence = KittiSequence(DATA)
    cloud, trajectory = sequence.build_map(list(range(51)), MapBuildConfig())
    build_s = time.perf_counter() - started
    print(f"map: {len(cloud)} points from 51 scans in {build_s:.1f} s", file=sys.stderr)

    started = time.perf_counter()
    projector = MapProjector(cloud, config)
    prepare_s = time.perf_counter() - started
    poses = sample_poses_by_distance(trajectory, config.interval_m)

    wall, cpu = [], []
    for pose in poses:
        t0, c0 = time.perf_counter(), time.process_time()
        panorama = projector.project_panorama(pose)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    assert panorama.image.shape == (config.face_px, 4 * config.face_px)
    print(
        f"{len(poses)} panoramas: median {np.median(wall):.3f} s wall, {np.median(cpu):.3f} s CPU",
        file=sys.stderr,
    )

    camera = sequence.camera_intrinsics(2)
    render_wall, render_cpu = [], []
    for i in range(1, 51, 2):
        t0, c0 = time.perf_counter(), time.process_time()
        projector.render_perspective(sequence.T_world_camera(i, 2), camera)
        render_wall.append(time.perf_counter() - t0)
        render_cpu.append(time.process_time() - c0)

    result = {
        "benchmark": "projection",
        "data": "kitti-odom04 frames 0..50",
        "points_in_map": len(cloud),
        "panoramas": len(poses),
        "panorama_size": [config.face_px, 4 * config.face_px],
        "seconds_per_panorama": round(float(np.mean(wall)), 4),
        "seconds_per_panorama_median": round(float(np.median(wall)), 4),
        "cpu_seconds_per_panorama": round(float(np.mean(cpu)), 4),
        "perspective_render_ms_median": round(1000 * float(np.median(render_wall)), 1),
        "perspective_render_cpu_ms_median": round(1000 * float(np.median(render_cpu)), 1),
        "perspective_render_size": [camera.width, camera.height],
        "map_build_s": round(build_s, 2),
        "projector_prepare_s": round(prepare_s, 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
