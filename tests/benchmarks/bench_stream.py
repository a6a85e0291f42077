"""Multi-frame queries through the HTTP service: accuracy and latency of a robot streaming one street.

    python3 tests/benchmarks/bench_stream.py [--data DIR] [--map-frames 0:51:2] [--query-frames 1:51:2]
        [--frames 1,3,5] [--prior-radius 10]

The map of --map-frames is ingested through POST /v1/maps; one client streams camera 2 of --query-frames in
order through LidarRelocClient's FrameStream, each request joining up to N-1 earlier frames (N from
--frames; 1: single-frame queries). Odometry: the true motion between consecutive frames with wheel-odometry
noise (app.evaluation.odometry_with_noise, chained); each query has a prior of --prior-radius m around the
truth (0: none). Prints per N: RR at 0.5 m / 1 deg, 1 m / 3 deg, 3 m / 5 deg over all queries, localized,
wrong (outside 3 m / 5 deg), p50 / p95 request ms; one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "tests" / "api"))
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(REPO_ROOT / "tests" / "benchmarks"))

from bench_service import kitti_queries, publish_map
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, service_env

from app.client import FrameStream, LidarRelocClient
from app.evaluation import odometry_with_noise, perturbed_prior, up_direction
from app.geometry import pose_error
from app.io.kitti import KittiSequence, parse_frames

DEFAULT_DATA = REPO_ROOT.parent / "shared" / "data" / "kitti-odom04"
THRESHOLDS = ((0.5, 1.0), (1.0, 3.0), (3.0, 5.0))


def streamed_answers(
    client: LidarRelocClient,
    map_id: str,
    camera,
    queries: list,
    n_frames: int,
    radius_m: float,
    up,
    seeds: tuple[int, int] = (0, 1),
    stream_id: str | None = None,
):
    """(answer, truth, latency ms) per query of one FrameStream over ``queries`` ((image, truth), in drive
    order): odometry the true motion with wheel-odometry noise, chained; a prior of radius_m around the
    truth (0: none). ``seeds``: the priors' and the odometry noise's."""
    stream = FrameStream(client, map_id, camera, stream_id or f"bench-{n_frames}", n_frames=n_frames)
    truths = [truth for _, truth in queries]
    for (image, truth), (T_odom, prior) in zip(
        queries, drive_inputs(truths, radius_m, up, seeds), strict=True
    ):
        started = time.perf_counter()
        answer = stream.localize(image, T_odom, prior)
        yield answer, truth, (time.perf_counter() - started) * 1e3


def drive_inputs(truths: list, radius_m: float, up, seeds: tuple[int, int] = (0, 1)):
    """(T_odom_camera, prior or None) per true camera pose of a drive, in order: the odometry the true motion
    with wheel-odometry noise, chained from the identity; a prior of radius_m around the truth (0: none)."""
    prior_rng, odometry_rng = (np.random.default_rng(seed) for seed in seeds)
    T_odom, previous = np.eye(4), None
    for truth in truths:
        if previous is not None:
            T_odom = T_odom @ odometry_with_noise(previous, truth, odometry_rng)
        prior = perturbed_prior(truth[:3, 3], radius_m, up, prior_rng) if radius_m > 0 else None
        yield T_odom, prior
        previous = truth


def stream_street(
    client: LidarRelocClient, map_id: str, camera, queries: list, n_frames: int, radius_m: float, up
) -> dict:
    """One stream over the queries: RR, localized, wrong, latency."""
    errors, ms = [], []
    for answer, truth, latency in streamed_answers(client, map_id, camera, queries, n_frames, radius_m, up):
        ms.append(latency)
        errors.append(pose_error(answer.T_map_camera(), truth) if answer.status == "localized" else None)
    n = len(queries)
    within = [sum(e is not None and e[0] <= t and e[1] <= r for e in errors) / n for t, r in THRESHOLDS]
    localized = sum(e is not None for e in errors)
    return {
        "frames_per_query": n_frames,
        "queries": n,
        "rr": {f"{t:g}m_{r:g}deg": round(v, 3) for (t, r), v in zip(THRESHOLDS, within, strict=True)},
        "localized": localized,
        "wrong": localized - sum(e is not None and e[0] <= 3.0 and e[1] <= 5.0 for e in errors),
        "p50_ms": round(float(np.percentile(ms, 50)), 1),
        "p95_ms": round(float(np.percentile(ms, 95)), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--map-frames", default="0:51:2")
    parser.add_argument("--query-frames", default="1:51:2")
    parser.add_argument("--frames", default="1,3,5")
    parser.add_argument("--prior-radius", type=float, default=10.0)
    args = parser.parse_args()
    if not (args.data / "poses.txt").is_file():
        print(json.dumps({"skipped": f"{args.data} not found (see ../shared/data/README.md)"}))
        return
    work = Path(tempfile.mkdtemp(prefix="bench-stream-"))
    ingest = ["ingest-kitti", str(args.data), "--frames", args.map_frames, "--out", str(work / "map")]
    subprocess.run([sys.executable, "-m", "app.cli", *ingest], cwd=REPO_ROOT, check=True)
    sequence = KittiSequence(args.data)
    camera = sequence.camera_intrinsics(2)
    queries = kitti_queries(sequence, args.query_frames)
    cores = os.cpu_count() or 1
    server = ServerProcess(work / "data", service_env(backend="xfeat", threads=cores)).start()
    rows = []
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY, timeout_s=3600) as operator:
            map_id = publish_map(operator, work / "map", "stream")
        up = up_direction(np.stack([sequence.T_world_lidar(i) for i in parse_frames(args.map_frames)]))
        with LidarRelocClient(server.url, ROBOT_KEY, timeout_s=600) as robot:
            robot.relocalize(map_id, queries[0][0], camera)  # warm-up: load the map
            for n_frames in (int(f) for f in args.frames.split(",")):
                row = stream_street(robot, map_id, camera, queries, n_frames, args.prior_radius, up)
                print(json.dumps(row), file=sys.stderr)
                rows.append(row)
    finally:
        server.stop()
    for r in rows:
        rr = " / ".join(f"{v:.2f}" for v in r["rr"].values())
        print(
            f"{r['frames_per_query']} frames: RR {rr}, {r['localized']} localized ({r['wrong']} wrong), "
            f"p50 {r['p50_ms']} ms, p95 {r['p95_ms']} ms"
        )
    print(json.dumps({"data": str(args.data), "prior_radius_m": args.prior_radius, "rows": rows}))


if __name__ == "__main__":
    main()
