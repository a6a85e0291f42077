"""What retrieval's map reads and FAISS cost: candidates' keypoints read cold one at a time or four at a time,
and FAISS k-means and flat search on one OpenMP thread or one per core.

    python3 tests/benchmarks/bench_map_reads.py --map-dir DB [--candidates 30] [--trials 8]

DB: a map database (e.g. bench_scale's ``--out DIR/10km/db``). Each trial draws --candidates panoramas, drops
the feature files from the page cache, opens the map afresh and reads their retrieval keypoints one at a
time (``of_panorama``) or through ``prefetch`` (as heading voting does); then the same panoramas again from
a fresh map with the OS cache warm. FAISS: the vocabulary k-means of ingest (100k x 64 -> 32 words) and a
flat inner-product search of 48k x 2048 windows for one query, with the calling thread's OpenMP count at 1
and at the core count. Prints the medians; the last line is one JSON object. Run it on a quiet machine,
and once beside other work to see what FAISS's spinning threads cost there.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench_scale import evict_page_cache

from app.config import RetrievalConfig
from app.mapdb import MapDatabase


def keypoint_reads(root: Path, candidates: int, trials: int, seed: int) -> dict:
    """Median ms to read ``candidates`` panoramas' retrieval keypoints: cold serial, cold prefetched, warm."""
    rng = np.random.default_rng(seed)
    n_panoramas = MapDatabase.load(root, verify=False).n_panoramas
    times: dict[str, list[float]] = {"cold_one_at_a_time": [], "cold_prefetched": [], "warm": []}
    for _ in range(trials):
        for mode in ("cold_one_at_a_time", "cold_prefetched"):
            ks = [int(k) for k in rng.choice(n_panoramas, min(candidates, n_panoramas), replace=False)]
            evict_page_cache(root / "features")
            keypoints = MapDatabase.load(root, verify=False).map_keypoints()
            tic = time.perf_counter()
            if mode == "cold_prefetched":
                keypoints.prefetch(ks)
            for k in ks:
                keypoints.of_panorama(k)
            times[mode].append((time.perf_counter() - tic) * 1e3)
            warm = MapDatabase.load(root, verify=False).map_keypoints()
            tic = time.perf_counter()
            for k in ks:
                warm.of_panorama(k)
            times["warm"].append((time.perf_counter() - tic) * 1e3)
    return {name: round(float(np.median(values)), 1) for name, values in times.items()}


def faiss_threads(threads: int, seed: int) -> dict:
    """k-means seconds and flat-search ms with the calling thread's OpenMP count at ``threads``."""
    rng = np.random.default_rng(seed)
    faiss.omp_set_num_threads(threads)
    # The vocabulary's k-means as ingest runs it (train_vocabulary itself always sets one thread).
    sample = rng.standard_normal((100_000, 64)).astype(np.float32)
    sample /= np.linalg.norm(sample, axis=1, keepdims=True)
    config = RetrievalConfig()
    words = config.vocabulary_size
    kmeans = faiss.Kmeans(
        64,
        words,
        niter=config.kmeans_iterations,
        seed=0,
        nredo=3,
        max_points_per_centroid=len(sample) // words + 1,
    )
    tic = time.perf_counter()
    kmeans.train(sample)
    kmeans_s = time.perf_counter() - tic
    index = faiss.IndexFlatIP(2048)
    index.add(rng.standard_normal((48_000, 2048)).astype(np.float32))
    query = rng.standard_normal((1, 2048)).astype(np.float32)
    searches = []
    for _ in range(10):
        tic = time.perf_counter()
        index.search(query, 50)
        searches.append((time.perf_counter() - tic) * 1e3)
    return {"kmeans_s": round(kmeans_s, 2), "flat_search_ms": round(float(np.median(searches)), 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--map-dir", required=True, help="a map database directory")
    parser.add_argument("--candidates", type=int, default=30, help="panoramas per trial (heading votes: 30)")
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cores = len(os.sched_getaffinity(0))
    row = {
        "map_dir": args.map_dir,
        "candidates": args.candidates,
        "keypoints_ms": keypoint_reads(Path(args.map_dir), args.candidates, args.trials, args.seed),
        "faiss_one_thread": faiss_threads(1, args.seed),
        f"faiss_{cores}_threads": faiss_threads(cores, args.seed),
    }
    print(json.dumps(row))


if __name__ == "__main__":
    main()
