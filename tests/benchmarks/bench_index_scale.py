"""Window search cost against map size: a pose prior's windows (the spatial filter) vs the whole index.

python3 tests/benchmarks/bench_index_scale.py [--panoramas 1000,10000] [--prior-panoramas 20]
       [--precision float16]

Random unit 2048-d descriptors (VLAD-32 of 64-d XFeat, the default) in 48 windows per panorama (the
KITTI camera's geometry at 480 px faces), 1 panorama per metre: 1000 panoramas ~ 1 km, 10000 ~ 10 km. A
10 m prior allows ~20 panoramas. Prints one JSON object: search p50 with the prior and without, per size.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from app.retrieval.descriptors import GlobalEncoder
from app.retrieval.index import WindowIndex
from app.retrieval.windows import WindowGeometry

GEOMETRY = WindowGeometry(face_px=480, width_px=400, stride_px=40, elevation_deg=(-15.0, 15.0))
DIM = 2048


def measure(n_panoramas: int, prior_panoramas: int, precision: str, rng: np.random.Generator) -> dict:
    n = n_panoramas * GEOMETRY.n_windows
    descriptors = rng.standard_normal((n, DIM), dtype=np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    index = WindowIndex.from_descriptors(
        GEOMETRY, GlobalEncoder("mean", DIM), descriptors, n_panoramas, precision
    )
    del descriptors
    query = rng.standard_normal(DIM).astype(np.float32)
    query /= np.linalg.norm(query)
    allowed = np.zeros((n_panoramas, GEOMETRY.n_windows), bool)
    start = n_panoramas // 2
    allowed[start : start + prior_panoramas] = True
    with_prior, without = [], []
    for _ in range(20):
        tic = time.perf_counter()
        index.search(query, allowed, 10)
        with_prior.append((time.perf_counter() - tic) * 1e3)
    for _ in range(3):
        tic = time.perf_counter()
        index.search(query, np.ones_like(allowed), 10)
        without.append((time.perf_counter() - tic) * 1e3)
    return {
        "panoramas": n_panoramas,
        "windows": n,
        "prior_search_p50_ms": round(float(np.median(with_prior)), 2),
        "full_search_p50_ms": round(float(np.median(without)), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--panoramas", default="1000,10000")
    parser.add_argument("--prior-panoramas", type=int, default=20)
    parser.add_argument("--precision", default="float16")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = [measure(int(m), args.prior_panoramas, args.precision, rng) for m in args.panoramas.split(",")]
    for row in rows:
        print(json.dumps(row), file=sys.stderr)
    print(json.dumps({"precision": args.precision, "rows": rows}))


if __name__ == "__main__":
    main()
