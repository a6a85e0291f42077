"""Service benchmark: a real server on loopback with the kitti-odom04 map, 1, 2 and 4 concurrent clients.

    python3 tests/benchmarks/bench_service.py [--duration 60] [--clients 1,2,4] [--backend xfeat]

Builds the map files with `lidar-reloc ingest-kitti` (even frames), uploads them through POST /v1/maps, waits
for the job, then each client loops over the odd frames' image_2 queries for --duration seconds. Prints a
table and, on its last line, one JSON object: ingest time, map load time and the server's RSS before/after
loading the map, and per client count the throughput, p50/p95/p99 latency, 4xx/5xx counts, localized share
and median pose errors against KITTI's ground truth, and the server's peak RSS.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "tests" / "api"))
sys.path.insert(0, str(REPO_ROOT))

from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, service_env

from app.client import LidarRelocClient, ServiceError
from app.geometry import pose_error
from app.io.kitti import KittiSequence, parse_frames

DEFAULT_DATA = REPO_ROOT.parent / "shared" / "data" / "kitti-odom04"


def rss_mb(pid: int) -> tuple[float, float]:
    """(current RSS, peak RSS) of a process in MiB, from /proc."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        fields[key] = value.strip()
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


def kitti_queries(sequence: KittiSequence, frames: str, camera: int = 2) -> list[tuple[bytes, np.ndarray]]:
    """(image file bytes, true T_world_camera) of one camera's images at ``frames`` ("start:stop:step")."""
    return [
        (sequence.image_path(i, camera).read_bytes(), sequence.T_world_camera(i, camera))
        for i in parse_frames(frames)
    ]


def publish_map(operator: LidarRelocClient, map_dir: Path, name: str) -> str:
    """Upload ``ingest-kitti``'s cloud.pcd + trajectory.tum through POST /v1/maps; the map id once ready."""
    created = operator.create_map(map_dir / "cloud.pcd", map_dir / "trajectory.tum", name)
    operator.wait_for_job(created.job_id, timeout_s=3600)
    return created.map_id


def run_in_threads(target, arguments: list) -> float:
    """Run target(argument) for every argument in its own thread at once; the wall seconds until all end."""
    threads = [threading.Thread(target=target, args=(argument,)) for argument in arguments]
    wall = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return time.perf_counter() - wall


def run_clients(
    url: str, map_id: str, queries: list, camera: dict, n_clients: int, duration_s: float
) -> dict:
    records: list[tuple[float, int, float | None, float | None, str]] = []
    stage_ms: dict[str, list[float]] = {}
    lock = threading.Lock()
    stop_at = time.monotonic() + duration_s

    def client_loop(offset: int) -> None:
        with LidarRelocClient(url, ROBOT_KEY, timeout_s=120) as client:
            i = offset
            while time.monotonic() < stop_at:
                png, truth = queries[i % len(queries)]
                i += 1
                started = time.perf_counter()
                try:
                    result = client.relocalize(map_id, png, camera)
                    status, outcome = 200, result.status
                    with lock:
                        for stage, ms in result.timings_ms.items():
                            stage_ms.setdefault(stage, []).append(ms)
                    t_err, r_err = pose_error(result.T_map_camera(), truth) if result.pose else (None, None)
                except ServiceError as error:
                    status, outcome, t_err, r_err = error.status, error.code, None, None
                with lock:
                    records.append((time.perf_counter() - started, status, t_err, r_err, outcome))

    wall = run_in_threads(client_loop, [k * 7 for k in range(n_clients)])
    latencies = np.array([r[0] for r in records if r[1] == 200]) * 1000.0
    t_errors = [r[2] for r in records if r[2] is not None]
    r_errors = [r[3] for r in records if r[3] is not None]
    pct = (lambda q: round(float(np.percentile(latencies, q)), 1)) if latencies.size else (lambda _q: None)
    return {
        "clients": n_clients,
        "requests": len(records),
        "throughput_rps": round(sum(r[1] == 200 for r in records) / wall, 3),
        "p50_ms": pct(50),
        "p95_ms": pct(95),
        "p99_ms": pct(99),
        "errors_4xx": sum(400 <= r[1] < 500 for r in records),
        "errors_5xx": sum(r[1] >= 500 for r in records),
        "error_codes": {
            code: sum(r[4] == code for r in records)
            for code in sorted({r[4] for r in records if r[1] != 200})
        },
        "localized_share": round(sum(r[4] == "localized" for r in records) / max(len(records), 1), 3),
        "median_t_err_m": round(float(np.median(t_errors)), 3) if t_errors else None,
        "median_r_err_deg": round(float(np.median(r_errors)), 3) if r_errors else None,
        "median_stage_ms": {stage: round(float(np.median(v)), 1) for stage, v in sorted(stage_ms.items())},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--map-frames", default="0:51:2")
    parser.add_argument("--query-frames", default="1:51:2")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--clients", default="1,2,4")
    parser.add_argument("--backend", default="xfeat")
    parser.add_argument("--params", default="{}", help="extra map params JSON")
    args = parser.parse_args()
    if not (args.data / "poses.txt").is_file():
        print(json.dumps({"skipped": f"{args.data} not found (see ../shared/data/README.md)"}))
        return
    cores = os.cpu_count() or 1
    work = Path(tempfile.mkdtemp(prefix="bench-service-"))
    started = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "app.cli",
            "ingest-kitti",
            str(args.data),
            "--frames",
            args.map_frames,
            "--out",
            str(work / "map"),
        ],
        cwd=REPO_ROOT,
        check=True,
    )
    files_s = time.perf_counter() - started
    sequence = KittiSequence(args.data)
    camera_model = sequence.camera_intrinsics(2)
    camera = json.loads((work / "map" / "camera.json").read_text())
    queries = kitti_queries(sequence, args.query_frames)
    env = service_env(
        backend=args.backend,
        threads=cores,
        max_concurrent_relocalizations=cores,
        max_queued_relocalizations=8,
    )
    server = ServerProcess(work / "data", env).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY, timeout_s=600) as client:
            started = time.perf_counter()
            params = {"backend": args.backend, **json.loads(args.params)}
            created = client.create_map(
                work / "map" / "cloud.pcd", work / "map" / "trajectory.tum", "kitti-odom04", params
            )
            job = client.wait_for_job(created.job_id, timeout_s=3600)
            ingest_s = time.perf_counter() - started
            info = client.get_map(created.map_id)
    finally:
        server.stop()
    # A fresh process for the measurements: its memory holds the loaded map, not what the ingest left behind.
    server = ServerProcess(work / "data", env).start()
    pid = server.process.pid
    try:
        rss_idle, _ = rss_mb(pid)
        with LidarRelocClient(server.url, ROBOT_KEY, timeout_s=600) as client:
            started = time.perf_counter()
            client.relocalize(created.map_id, queries[0][0], camera_model)
            first_request_ms = (time.perf_counter() - started) * 1000.0
            rss_after_load, _ = rss_mb(pid)
        disk_bytes = sum(
            p.stat().st_size for p in (work / "data" / "maps" / created.map_id).rglob("*") if p.is_file()
        )
        runs = []
        for n_clients in [int(c) for c in args.clients.split(",")]:
            run = run_clients(server.url, created.map_id, queries, camera, n_clients, args.duration)
            run["server_peak_rss_mb"] = round(rss_mb(pid)[1], 1)
            runs.append(run)
    finally:
        server.stop()
    print(
        f"{'clients':>7} {'req':>5} {'rps':>6} {'p50 ms':>8} {'p95 ms':>8} "
        f"{'p99 ms':>8} {'4xx':>4} {'5xx':>4} "
        f"{'loc %':>6} {'t err m':>8} {'peak MB':>8}"
    )
    for r in runs:
        print(
            f"{r['clients']:>7} {r['requests']:>5} {r['throughput_rps']:>6} "
            f"{r['p50_ms']!s:>8} {r['p95_ms']!s:>8} "
            f"{r['p99_ms']!s:>8} {r['errors_4xx']:>4} {r['errors_5xx']:>4} "
            f"{100 * r['localized_share']:>6.1f} "
            f"{r['median_t_err_m']!s:>8} {r['server_peak_rss_mb']:>8}"
        )
    print(
        json.dumps(
            {
                "backend": args.backend,
                "cores": cores,
                "duration_s": args.duration,
                "map_files_s": round(files_s, 1),
                "ingest_s": round(ingest_s, 1),
                "job_stage": job.stage,
                "n_points": info.n_points,
                "n_panoramas": info.n_panoramas,
                "map_disk_mb": round(disk_bytes / 2**20, 1),
                "server_rss_idle_mb": round(rss_idle, 1),
                "server_rss_after_map_load_mb": round(rss_after_load, 1),
                "first_request_ms": round(first_request_ms, 1),
                "runs": runs,
            }
        )
    )


if __name__ == "__main__":
    main()
