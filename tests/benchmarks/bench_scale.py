"""How ingest, storage, memory, retrieval and latency grow with the map: synthetic towns of 0.25 .. 2 km.

python3 tests/benchmarks/bench_scale.py [--sizes 0.25,0.5,1,2] [--queries 20] [--backend xfeat]
       [--prior-radius 10] [--interval 1.0] [--voxel 0.1] [--out DIR]

Per map length (each in a fresh process, so that peak memory is that size's own): generation time, ingest
time (read PCD + TUM as the service does, build_map_database), database size on disk, peak RSS of the
ingest, RSS of a loaded database + Relocalizer, Recall@1/5/10 of the retrieval (no prior: the whole map is
searched, which is what grows), and relocalization latency p50/p95 (full pipeline, with a pose prior of
--prior-radius m when given). The town grid grows with the length (ceil(sqrt(length / 144 m)) blocks a
side: about as much street as the drive is long), so longer drives see new streets as well as revisits.
The last line is one JSON object with the rows, a power-law fit (exponent of value ~ length^b) per
quantity, and its extrapolation to 10 km. Times depend on the machine's load: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

QUANTITIES = ("generate_s", "ingest_s", "db_mb", "ingest_peak_rss_mb", "serve_rss_mb", "latency_p50_ms")


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def _dir_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def measure_size(length_m: float, args: dict, out: Path) -> dict:
    """Everything for one map length; runs inside its own process."""
    from app.config import SyntheticTownConfig, resolve_config
    from app.evaluation import (
        first_correct_rank,
        perturbed_prior,
        retrieval_config,
        up_direction,
    )
    from app.geometry import pose_error
    from app.retrieval.query import preprocess_query
    from app.synthetic.dataset import read_synthetic_queries, write_synthetic_dataset
    from app.synthetic.demo import ingest_dataset

    # Enough street for the drive: an n x n grid has 2 n (n + 1) segments of ~72 m.
    blocks = int(np.clip(math.ceil(math.sqrt(length_m / 144.0)), 2, 10))
    config = SyntheticTownConfig(
        seed=args["seed"],
        blocks_x=blocks,
        blocks_y=blocks,
        map_length_m=length_m,
        drive_speed_mps=10.0,
        query_count=args["queries"],
        map_voxel_m=args["voxel"],
        appearance_change=args["appearance"],
    )
    tic = time.perf_counter()
    paths = write_synthetic_dataset(out / "dataset", config, workers=args["workers"])
    generate_s = time.perf_counter() - tic
    queries = read_synthetic_queries(paths.queries_json)
    method = resolve_config(sections={"map": {"backend": args["backend"]}})
    tic = time.perf_counter()
    db, db_config, n_points = ingest_dataset(
        paths.map_pcd,
        paths.trajectory_tum,
        out / "db",
        method,
        queries[0].camera,
        args["interval"],
        lambda _line: None,
    )
    ingest_s = time.perf_counter() - tic
    ingest_peak = _rss_mb()
    from app.localization.pipeline import Relocalizer
    from app.mapdb import MapDatabase

    del db
    db = MapDatabase.load(out / "db", verify=False)
    relocalizer = Relocalizer(db, db_config.backend, method.localization, retrieval_config(method, db_config))
    up = up_direction(np.asarray(db.panorama_poses))
    rng = np.random.default_rng(args["seed"])
    ranks, latencies, errors = [], [], []
    for query in queries:
        truth = query.T_world_camera
        processed = preprocess_query(query.image_bgr, query.camera, face_px=db.face_px, hec=db.hec)
        ranked = relocalizer.retriever.retrieve(processed, None, top_k=10).ranked
        ranks.append(first_correct_rank(ranked, truth[:3, 3]))
        prior = None
        if args["prior_radius"]:
            prior = perturbed_prior(truth[:3, 3], args["prior_radius"], up, rng)
        tic = time.perf_counter()
        result = relocalizer.relocalize(query.image_bgr, query.camera, prior)
        latencies.append((time.perf_counter() - tic) * 1e3)
        errors.append(pose_error(result.T_map_camera, truth) if result.localized else (np.inf, np.inf))
    serve_rss = _current_rss_mb()
    t_err, r_err = np.array(errors).T
    recall = {str(k): float(np.mean([r is not None and r <= k for r in ranks])) for k in (1, 5, 10)}
    return {
        "length_km": length_m / 1000.0,
        "blocks": blocks,
        "n_points": int(n_points),
        "n_panoramas": int(db.n_panoramas),
        "n_queries": len(queries),
        "generate_s": round(generate_s, 1),
        "ingest_s": round(ingest_s, 1),
        "db_mb": round(_dir_mb(out / "db"), 1),
        "map_pcd_mb": round(paths.map_pcd.stat().st_size / 2**20, 1),
        "ingest_peak_rss_mb": round(ingest_peak, 0),
        "serve_rss_mb": round(serve_rss, 0),
        "recall_at_k": recall,
        "rr_1m_3deg": float(np.mean((t_err < 1.0) & (r_err < 3.0))),
        "latency_p50_ms": round(float(np.percentile(latencies, 50)), 0),
        "latency_p95_ms": round(float(np.percentile(latencies, 95)), 0),
    }


def _child(length_m: float, args: dict, out: str, queue) -> None:
    try:
        queue.put(measure_size(length_m, args, Path(out)))
    except Exception as exc:  # noqa: BLE001  (report any failure, do not hang the parent)
        queue.put({"length_km": length_m / 1000.0, "error": f"{type(exc).__name__}: {exc}"})


def power_law(rows: list[dict], key: str) -> dict | None:
    """value ~ a * length^b fitted in log-log over the rows; the exponent and the 10 km extrapolation."""
    pts = [(r["length_km"], r[key]) for r in rows if "error" not in r and r.get(key)]
    if len(pts) < 2:
        return None
    x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    b, log_a = np.polyfit(x, y, 1)
    return {"exponent": round(float(b), 2), "at_10km": round(float(np.exp(log_a) * 10.0**b), 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="0.25,0.5,1,2", help="map lengths in km, comma-separated")
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--backend", default="xfeat")
    parser.add_argument(
        "--prior-radius", type=float, default=10.0, help="pose prior for latency/RR (0: none)"
    )
    parser.add_argument("--interval", type=float, default=1.0, help="panorama spacing (m)")
    parser.add_argument("--voxel", type=float, default=0.1, help="map voxel size of the generated cloud (m)")
    parser.add_argument("--appearance", type=float, default=0.3)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="keep the datasets and databases here (default: temp)")
    a = parser.parse_args()
    args = {
        "queries": a.queries,
        "backend": a.backend,
        "prior_radius": a.prior_radius,
        "interval": a.interval,
        "voxel": a.voxel,
        "appearance": a.appearance,
        "workers": a.workers,
        "seed": a.seed,
    }
    rows = []
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as scratch:
        root = Path(a.out) if a.out else Path(scratch)
        for km in (float(s) for s in a.sizes.split(",")):
            queue = context.Queue()
            process = context.Process(target=_child, args=(km * 1000.0, args, str(root / f"{km:g}km"), queue))
            process.start()
            row = queue.get()
            process.join()
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
    fits = {key: power_law(rows, key) for key in QUANTITIES}
    print(json.dumps({"settings": args, "rows": rows, "growth": fits}))


if __name__ == "__main__":
    main()
