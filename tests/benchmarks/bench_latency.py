"""Per-query latency of the Relocalizer on kitti-odom04 (camera 2 of the odd frames, map from the even ones).

python3 tests/benchmarks/bench_latency.py [--backend xfeat] [--threads 1 2] [--frames 1:51:2]
    [--set max_keypoints=512 ...] [--cache-dir DIR]

For each onnxruntime thread count: wall time and process CPU time per query (one warm-up query first),
the per-stage wall times (median), and the load average while it ran: on a shared machine the wall time
depends on the other processes, the single-thread CPU time much less. Prints one JSON object last.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from app.config import LocalizationConfig
from app.evaluation import EvaluationOptions, map_database_config, open_map_database, retrieval_config
from app.features import get_backend
from app.io.kitti import KittiSequence, parse_frames
from app.localization.pipeline import Relocalizer

KITTI = Path(__file__).resolve().parents[3] / "shared" / "data" / "kitti-odom04"


def run(args) -> dict:
    sequence = KittiSequence(args.root)
    camera = sequence.camera_intrinsics(2)
    options = EvaluationOptions(backend=args.backend)
    db_config = map_database_config(options, camera)
    cache = Path(args.cache_dir) if args.cache_dir else Path.home() / ".cache" / "lidar-reloc" / "evaluate"
    overrides = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.set)}
    config = replace(LocalizationConfig(), **overrides)
    images = [cv2.imread(str(sequence.image_path(f, 2)), cv2.IMREAD_COLOR) for f in parse_frames(args.frames)]
    report = {"backend": args.backend, "overrides": args.set, "n_queries": len(images), "cpus": os.cpu_count(),
              "runs": []}
    for threads in args.threads:
        backend = get_backend(args.backend, threads)
        db, _ = open_map_database(sequence, list(parse_frames("0:51:2")), db_config, backend, cache,
                                  lambda line: print(line, file=sys.stderr))
        relocalizer = Relocalizer(db, backend, config, retrieval_config(db_config, options))
        relocalizer.relocalize(images[0], camera)  # warm-up: sessions, caches
        walls, cpus, stages, loads, localized = [], [], {}, [], 0
        for image in images:
            tic, cpu = time.perf_counter(), time.process_time()
            result = relocalizer.relocalize(image, camera)
            walls.append(time.perf_counter() - tic)
            cpus.append(time.process_time() - cpu)
            loads.append(os.getloadavg()[0])
            localized += result.localized
            for stage, ms in result.timings_ms.items():
                stages.setdefault(stage, []).append(ms)
        run_report = {"threads": threads, "wall_s_p50": float(np.median(walls)),
                      "wall_s_p95": float(np.percentile(walls, 95)), "cpu_s_p50": float(np.median(cpus)),
                      "cpu_s_p95": float(np.percentile(cpus, 95)), "load_avg_1min_mean": float(np.mean(loads)),
                      "stage_ms_p50": {k: float(np.median(v)) for k, v in stages.items()}, "localized": localized}
        print(json.dumps(run_report), file=sys.stderr)
        report["runs"].append(run_report)
    return report


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--root", default=str(KITTI))
    parser.add_argument("--backend", default="xfeat")
    parser.add_argument("--frames", default="1:51:2")
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--set", nargs="*", default=[])
    parser.add_argument("--cache-dir", default=None)
    print(json.dumps(run(parser.parse_args())))
