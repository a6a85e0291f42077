"""Relocalization latency through the HTTP service, per mode, for 1 and 4 concurrent clients, against the
previous code path in the same server process (a ratio: this machine is shared and noisy).

    python3 tests/benchmarks/bench_latency.py [--clients 1,4] [--query-frames 1:51:4] [--baseline JSON]

kitti-odom04: map from the even frames (ingested through POST /v1/maps), queries camera 2 of --query-frames.
Modes: global_prior (a 10 m prior around the truth), global_none (no prior), tracking (each client streams
the frames in order through LidarRelocClient's Tracker, with the true motion plus wheel-odometry noise; the
tracked requests are timed, a lost track's global fallback counts as global_prior). Paths: "current" (the
map's default settings) and "baseline" (PATCH {"localization": --baseline}; default: early exit off, the
fine stage before it). Prints per (path, clients, mode) p50/p95 ms, throughput (answers/s), localized
share, 5xx count; then the current/baseline p50 ratios; one JSON object on the last line.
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

from bench_service import kitti_queries, publish_map, run_in_threads
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, service_env

from app.client import LidarRelocClient, ServiceError, Tracker
from app.evaluation import odometry_with_noise, perturbed_prior, up_direction
from app.io.kitti import KittiSequence, parse_frames

DEFAULT_DATA = REPO_ROOT.parent / "shared" / "data" / "kitti-odom04"
MODES = ("global_prior", "global_none", "tracking")


def client_run(
    url: str, map_id: str, camera, queries: list, mode: str, seed: int, up: np.ndarray
) -> list[dict]:
    """One client's requests of one mode over the queries in order: [{mode, ms, status, code}]."""
    rng = np.random.default_rng(seed)
    records = []
    with LidarRelocClient(url, ROBOT_KEY, timeout_s=300) as client:
        tracker = Tracker(client, map_id, camera, fallback_prior=None)
        previous_truth = None
        for png, truth in queries:
            prior = perturbed_prior(truth[:3, 3], 10.0, up, rng)
            started = time.perf_counter()
            try:
                if mode == "tracking":
                    tracker.fallback_prior = prior
                    motion = (
                        None if previous_truth is None else odometry_with_noise(previous_truth, truth, rng)
                    )
                    answer = tracker.localize(png, motion)
                    kind = "tracking" if answer.mode == "tracking" else "global_prior"
                else:
                    answer = client.relocalize(map_id, png, camera, prior if mode == "global_prior" else None)
                    kind = mode
                records.append(
                    {
                        "mode": kind,
                        "ms": (time.perf_counter() - started) * 1e3,
                        "status": 200,
                        "localized": answer.status == "localized",
                    }
                )
            except ServiceError as error:
                records.append(
                    {
                        "mode": mode,
                        "ms": (time.perf_counter() - started) * 1e3,
                        "status": error.status,
                        "localized": False,
                    }
                )
            previous_truth = truth
    return records


def measure(url: str, map_id: str, camera, queries: list, mode: str, n_clients: int, up: np.ndarray) -> dict:
    results: list[list[dict]] = [[] for _ in range(n_clients)]

    def one(k: int) -> None:  # client k starts k / n_clients of the way through the frames
        shift = k * len(queries) // n_clients
        results[k] = client_run(url, map_id, camera, queries[shift:] + queries[:shift], mode, 100 + k, up)

    wall = run_in_threads(one, list(range(n_clients)))
    records = [r for rs in results for r in rs]
    timed = [r for r in records if r["status"] == 200 and r["mode"] == mode]
    ms = np.array([r["ms"] for r in timed])
    return {
        "mode": mode,
        "clients": n_clients,
        "requests": len(records),
        "timed": len(timed),
        "p50_ms": round(float(np.percentile(ms, 50)), 1) if len(ms) else None,
        "p95_ms": round(float(np.percentile(ms, 95)), 1) if len(ms) else None,
        "throughput_per_s": round(sum(r["status"] == 200 for r in records) / wall, 3),
        "localized_share": round(float(np.mean([r["localized"] for r in timed])), 3) if timed else None,
        "errors_5xx": sum(r["status"] >= 500 and r["status"] != 503 for r in records),
        "overloaded_503": sum(r["status"] == 503 for r in records),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--query-frames", default="1:51:4")
    parser.add_argument("--clients", default="1,4")
    parser.add_argument(
        "--baseline",
        default='{"early_exit_inliers": null}',
        help="localization settings of the previous code path (PATCH body's localization)",
    )
    args = parser.parse_args()
    if not (args.data / "poses.txt").is_file():
        print(json.dumps({"skipped": f"{args.data} not found (see ../shared/data/README.md)"}))
        return
    work = Path(tempfile.mkdtemp(prefix="bench-latency-"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "app.cli",
            "ingest-kitti",
            str(args.data),
            "--frames",
            "0:51:2",
            "--out",
            str(work / "map"),
        ],
        cwd=REPO_ROOT,
        check=True,
    )
    sequence = KittiSequence(args.data)
    camera = sequence.camera_intrinsics(2)
    queries = kitti_queries(sequence, args.query_frames)
    cores = os.cpu_count() or 1
    env = service_env(
        backend="xfeat", threads=cores, max_concurrent_relocalizations=cores, max_queued_relocalizations=8
    )
    server = ServerProcess(work / "data", env).start()
    rows = []
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY, timeout_s=3600) as operator:
            map_id = publish_map(operator, work / "map", "odom04")
            poses = np.stack([sequence.T_world_lidar(i) for i in parse_frames("0:51:2")])
            up = up_direction(poses)
            for path, settings in (("baseline", json.loads(args.baseline)), ("current", {})):
                operator.update_map(map_id, settings)
                operator.relocalize(map_id, queries[0][0], camera)  # warm-up: load the map
                for n_clients in (int(c) for c in args.clients.split(",")):
                    for mode in MODES:
                        row = {
                            "path": path,
                            **measure(server.url, map_id, camera, queries, mode, n_clients, up),
                        }
                        print(json.dumps(row), file=sys.stderr)
                        rows.append(row)
    finally:
        server.stop()
    ratios = {}
    for row in rows:
        if row["path"] != "current":
            continue
        base = next(
            r
            for r in rows
            if r["path"] == "baseline" and r["mode"] == row["mode"] and r["clients"] == row["clients"]
        )
        if row["p50_ms"] and base["p50_ms"]:
            ratios[f"{row['mode']}@{row['clients']}"] = round(base["p50_ms"] / row["p50_ms"], 3)
    print(
        f"{'path':<9} {'clients':>7} {'mode':<13} {'p50 ms':>8} {'p95 ms':>8} "
        f"{'ans/s':>6} {'loc':>5} {'5xx':>4}"
    )
    for r in rows:
        print(
            f"{r['path']:<9} {r['clients']:>7} {r['mode']:<13} {r['p50_ms']!s:>8} {r['p95_ms']!s:>8} "
            f"{r['throughput_per_s']:>6} {r['localized_share']!s:>5} {r['errors_5xx']:>4}"
        )
    print("speedup (baseline p50 / current p50): " + ", ".join(f"{k} {v}" for k, v in ratios.items()))
    print(
        json.dumps(
            {
                "cores": cores,
                "query_frames": args.query_frames,
                "baseline": json.loads(args.baseline),
                "rows": rows,
                "speedup_p50": ratios,
            }
        )
    )


if __name__ == "__main__":
    main()
