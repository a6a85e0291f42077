"""Speed of the feature backends: extraction and matching, medians after warm-up, peak RSS.

    python3 tests/benchmarks/bench_features.py [--threads N] [--backends xfeat,aliked,sift,orb] [--runs R]
        [--concurrency]

Extraction is timed at 480x480, 640x480 and 1920x480 with 1024 and 2048 keypoints asked for; matching at
1024 x 1024 and 2048 x 2048 keypoints (real features of two images of the same scene), with the adaptive
matcher (default: LightGlue's early stopping / pruning) and at full depth. ``--concurrency``: one fine-stage
view's work (extract 1920x480 @ 1024 + match 1024 x 1024) one job at a time at 1 and N threads, and two jobs
at once on two threads of the process, each at 1 and N threads (can two views of one query use the cores
better than onnxruntime's own intra-op threads?). Images: KITTI
odometry 04 camera 2 frames (../shared/data/kitti-odom04) resized to each size, or the synthetic test image
when the data is absent. ALIKED runs only when its ONNX files were built (`lidar-reloc models export aliked`).
Wall-clock medians (``*_ms``) and process-CPU medians (``*_cpu_ms``, all threads: about twice the wall time at
2 threads on an idle machine, and much steadier than wall time on a shared one). Prints one JSON object on its
last line.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from app.errors import ModelError
from app.features import get_backend
from app.features.base import Features
from app.features.runtime import default_threads
from app.features.testimage import known_homography, textured_image, warp

DATA = ROOT.parent / "shared" / "data" / "kitti-odom04"
SIZES = ((480, 480), (640, 480), (1920, 480))
KEYPOINTS = (1024, 2048)


def source_images() -> tuple[list[np.ndarray], str]:
    paths = [DATA / "image_2" / f"{i:06d}.png" for i in (0, 2)]
    if all(p.is_file() for p in paths):
        return [
            cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2GRAY) for p in paths
        ], "kitti-odom04 image_2 0,2"
    image = textured_image(1920, 480)
    return [image, warp(image, known_homography(1920, 480))], "synthetic"


CPU_MS: dict[str, float] = {}  # process CPU time per call (all threads), keyed like the wall-clock entries


def median_ms(fn, runs: int, warmup: int = 2, key: str = "") -> float:
    """Median wall-clock ms over ``runs`` calls after ``warmup``; the median CPU ms goes to CPU_MS[key].

    CPU time barely depends on what else the machine runs, so it is the steadier figure on a shared machine.
    """
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(runs):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        wall.append((time.perf_counter() - t0) * 1000)
        cpu.append((time.process_time() - c0) * 1000)
    CPU_MS[key] = round(statistics.median(cpu), 1)
    return round(statistics.median(wall), 1)


def top(features: Features, n: int) -> Features:
    return features.subset(np.arange(min(n, len(features))))


def bench_backend(name: str, images: list[np.ndarray], threads: int, runs: int) -> dict:
    backend = get_backend(name, threads=threads)
    result: dict = {"extract_ms": {}, "match_ms": {}, "match_keypoints": {}}
    for width, height in SIZES:
        image = cv2.resize(images[0], (width, height), interpolation=cv2.INTER_AREA)
        for k in KEYPOINTS:
            slow = name == "aliked" and width > 1000
            key = f"{width}x{height}@{k}"
            ms = median_ms(
                lambda image=image, k=k: backend.extract(image, k),
                max(3, runs // 2) if slow else runs,
                key=key,
            )
            result["extract_ms"][key] = ms
            result.setdefault("extract_cpu_ms", {})[key] = CPU_MS[key]
    wide = [cv2.resize(im, (1920, 480), interpolation=cv2.INTER_AREA) for im in images]
    feats = [backend.extract(im, max(KEYPOINTS)) for im in wide]
    for k in KEYPOINTS:
        fa, fb = top(feats[0], k), top(feats[1], k)
        ms = median_ms(lambda fa=fa, fb=fb: backend.match(fa, (1920, 480), fb, (1920, 480)), runs, key="m")
        result["match_ms"][f"{k}x{k}"] = ms
        result.setdefault("match_cpu_ms", {})[f"{k}x{k}"] = CPU_MS["m"]
        result["match_keypoints"][f"{k}x{k}"] = [len(fa), len(fb)]
        result.setdefault("matches", {})[f"{k}x{k}"] = len(backend.match(fa, (1920, 480), fb, (1920, 480))[0])
        if name in ("xfeat", "aliked"):  # the same pairs through every layer, every point (no early exit)
            full = get_backend(name, threads=threads, adaptive_matching=False)
            ms = median_ms(
                lambda fa=fa, fb=fb, full=full: full.match(fa, (1920, 480), fb, (1920, 480)), runs, key="f"
            )
            result.setdefault("match_full_depth_ms", {})[f"{k}x{k}"] = ms
            result.setdefault("match_full_depth_cpu_ms", {})[f"{k}x{k}"] = CPU_MS["f"]
    return result


def bench_concurrency(name: str, images: list[np.ndarray], threads: int, runs: int) -> dict:
    """ms per view job (extract + match), one at a time and two at once, at 1 and ``threads`` threads."""
    wide = [cv2.resize(im, (1920, 480), interpolation=cv2.INTER_AREA) for im in images]
    result: dict = {}
    for n_threads in sorted({1, threads}):
        backend = get_backend(name, threads=n_threads)
        fixed = backend.extract(wide[1], 1024)

        def job(_: int = 0, backend=backend, fixed=fixed) -> None:
            backend.match(backend.extract(wide[0], 1024), (1920, 480), fixed, (1920, 480))

        one_at_a_time = median_ms(job, runs, key="job")
        with ThreadPoolExecutor(2) as pool:
            list(pool.map(job, range(4)))  # warm-up
            per_job = []
            for _ in range(max(3, runs // 2)):
                t0 = time.perf_counter()
                list(pool.map(job, range(8)))
                per_job.append((time.perf_counter() - t0) * 1000 / 8)
        result[f"{n_threads}_threads"] = {
            "one_at_a_time_ms_per_job": one_at_a_time,
            "two_at_once_ms_per_job": round(statistics.median(per_job), 1),
        }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=default_threads())
    parser.add_argument("--backends", default="xfeat,aliked,sift,orb")
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--concurrency", action="store_true", help="only the one-vs-two-jobs comparison")
    args = parser.parse_args()
    images, source = source_images()
    out: dict = {"benchmark": "features", "threads": args.threads, "images": source, "runs": args.runs}
    if args.concurrency:
        for name in args.backends.split(","):
            out[name] = bench_concurrency(name, images, args.threads, args.runs)
        print(json.dumps(out))
        return
    for name in args.backends.split(","):
        try:
            out[name] = bench_backend(name, images, args.threads, args.runs)
        except ModelError as exc:
            out[name] = {"skipped": str(exc)}
        else:  # the process peak so far: run one backend (--backends NAME) for its own peak
            out[name]["peak_rss_mb_so_far"] = round(
                resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1
            )
        print(f"{name}: {json.dumps(out[name])}", file=sys.stderr)
    out["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
