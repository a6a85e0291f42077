"""How ingest, storage, memory, retrieval and latency grow with the map: synthetic towns of 0.25 .. 10 km.

python3 tests/benchmarks/bench_scale.py [--sizes 0.25,0.5,1,2] [--queries 20] [--backend xfeat]
       [--prior-radius 10] [--interval 1.0] [--voxel 0.1] [--out DIR [--reuse]] [--index-precision P]
       [--set map.store_panoramas=false] [--set map.descriptor_precision=float16] [--cold]
       [--towns-from EARLIER_OUT]

Per map length, three fresh processes: one generates the town, one ingests it (ingest time as the
service reads PCD + TUM, database size on disk, peak RSS of the ingest alone), the third opens the database
as a serving process does and queries it with a pose prior of --prior-radius m and without one (Recall@1/5/10,
RR at 1 m / 3 deg, latency p50/p95 of the full pipeline, the median of each stage's timings_ms), then
reports its RSS after those queries and the median time to read one candidate's map data cold. --reuse
serves databases already under --out; --cold drops a database's files from the page cache before serving
it (otherwise what an earlier run read stays cached and its candidates read faster). --towns-from ingests
the towns an earlier --out generated, so that two codes' maps of the same towns can be served in turn.
The town grid grows with the length (ceil(sqrt(length / 144 m)) blocks a side: about as much street as
the drive is long), so longer drives see new streets as well as revisits.
The last line is one JSON object with the rows, a power-law fit (exponent of value ~ length^b) per
quantity, and its extrapolation to 10 km. Times depend on the machine's load: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

QUANTITIES = (
    "generate_s",
    "ingest_s",
    "db_mb",
    "ingest_peak_rss_mb",
    "serve_rss_mb",
    "latency_p50_ms",
    "latency_no_prior_p50_ms",
    "candidate_read_ms",
)


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def evict_page_cache(directory: Path) -> int:
    """Drop every file under directory from the page cache (posix_fadvise DONTNEED; no root needed): a
    run then reads the map from disk whatever the runs before it left cached. Returns the files dropped."""
    count = 0
    for path in directory.rglob("*"):
        if path.is_file():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
                count += 1
            finally:
                os.close(fd)
    return count


def _dir_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) / 2**20


def _town_config(length_m: float, args: dict):
    from app.config import SyntheticTownConfig

    # Enough street for the drive: an n x n grid has 2 n (n + 1) segments of ~72 m.
    blocks = int(np.clip(math.ceil(math.sqrt(length_m / 144.0)), 2, 10))
    return SyntheticTownConfig(
        seed=args["seed"],
        blocks_x=blocks,
        blocks_y=blocks,
        map_length_m=length_m,
        drive_speed_mps=10.0,
        query_count=args["queries"],
        map_voxel_m=args["voxel"],
        appearance_change=args["appearance"],
    )


def generate_size(length_m: float, args: dict, out: Path) -> dict:
    """Write the town's map cloud, trajectory and queries (its own process)."""
    from app.synthetic.dataset import write_synthetic_dataset

    config = _town_config(length_m, args)
    tic = time.perf_counter()
    paths = write_synthetic_dataset(out / "dataset", config, workers=args["workers"])
    return {
        "blocks": config.blocks_x,
        "generate_s": round(time.perf_counter() - tic, 1),
        "map_pcd_mb": round(paths.map_pcd.stat().st_size / 2**20, 1),
    }


def linked_town(source: Path, out: Path) -> dict:
    """--towns-from: ``source``'s generated town linked into ``out`` (ingested again, not generated)."""
    if not (source / "dataset" / "map.pcd").is_file():
        raise SystemExit(f"--towns-from: no generated town in {source / 'dataset'}")
    out.mkdir(parents=True, exist_ok=True)
    if not (out / "dataset").exists():
        (out / "dataset").symlink_to((source / "dataset").resolve())
    built = json.loads((source / "build.json").read_text()) if (source / "build.json").is_file() else {}
    return {k: built[k] for k in ("blocks", "generate_s", "map_pcd_mb") if k in built}


def ingest_size(args: dict, out: Path) -> dict:
    """Ingest the written town as the service does (its own process: the peak RSS is the ingest's alone)."""
    from app.config import resolve_config
    from app.synthetic.dataset import read_synthetic_queries
    from app.synthetic.demo import ingest_dataset

    dataset = out / "dataset"
    queries = read_synthetic_queries(dataset / "queries.json")
    from app.config import parse_assignments

    sections: dict = parse_assignments(args["set"])
    sections.setdefault("map", {})["backend"] = args["backend"]
    if args["index_precision"]:
        sections.setdefault("retrieval", {})["index_precision"] = args["index_precision"]
    tic = time.perf_counter()
    _db, _db_config, n_points = ingest_dataset(
        dataset / "map.pcd",
        dataset / "trajectory.tum",
        out / "db",
        resolve_config(sections=sections),
        queries[0].camera,
        args["interval"],
        lambda _l: None,
    )
    return {
        "n_points": int(n_points),
        "ingest_s": round(time.perf_counter() - tic, 1),
        "ingest_peak_rss_mb": round(_rss_mb(), 0),
        "db_mb": round(_dir_mb(out / "db"), 1),
    }


def serve_size(args: dict, out: Path) -> dict:
    """Open the database as the service does (a fresh process) and query it: recall, latency, memory."""
    from app.config import resolve_config
    from app.evaluation import first_correct_rank, perturbed_prior, retrieval_config, up_direction
    from app.geometry import pose_error
    from app.localization.pipeline import Relocalizer
    from app.mapdb import MapDatabase
    from app.retrieval.query import preprocess_query
    from app.retrieval.windows import geometry_for_camera
    from app.synthetic.dataset import read_synthetic_queries

    queries = read_synthetic_queries(out / "dataset" / "queries.json")
    if args.get("cold"):
        evicted = evict_page_cache(out / "db")
    open_rss = _current_rss_mb()
    db = MapDatabase.load(out / "db", verify=False)
    method = resolve_config(sections={"map": {"backend": db.backend_name}})
    relocalizer = Relocalizer(db, db.backend_name, method.localization, retrieval_config(method, db.config))
    up = up_direction(np.asarray(db.panorama_poses))
    rng = np.random.default_rng(args["seed"])
    row: dict = {"n_panoramas": int(db.n_panoramas), "n_queries": len(queries)}
    if args.get("cold"):
        row["evicted_files"] = evicted
    for mode, radius in (("prior", args["prior_radius"]), ("no_prior", 0.0)):
        ranks, latencies, errors, stages = [], [], [], {}
        for query in queries:
            truth = query.T_world_camera
            prior = perturbed_prior(truth[:3, 3], radius, up, rng) if radius else None
            processed = preprocess_query(query.image_bgr, query.camera, face_px=db.face_px, hec=db.hec)
            ranked = relocalizer.retriever.retrieve(processed, prior, top_k=10).ranked
            ranks.append(first_correct_rank(ranked, truth[:3, 3]))
            tic = time.perf_counter()
            result = relocalizer.relocalize(query.image_bgr, query.camera, prior)
            latencies.append((time.perf_counter() - tic) * 1e3)
            for stage, ms in (result.timings_ms or {}).items():
                stages.setdefault(stage, []).append(ms)
            errors.append(pose_error(result.T_map_camera, truth) if result.localized else (np.inf, np.inf))
        t_err, r_err = np.array(errors).T
        row[mode] = {
            "recall_at_k": {
                str(k): float(np.mean([r is not None and r <= k for r in ranks])) for k in (1, 5, 10)
            },
            "rr_1m_3deg": float(np.mean((t_err < 1.0) & (r_err < 3.0))),
            "latency_p50_ms": round(float(np.percentile(latencies, 50)), 0),
            "latency_p95_ms": round(float(np.percentile(latencies, 95)), 0),
            # Per stage: what grows with the map (retrieval) apart from what the queries met (matching).
            "stage_p50_ms": {k: round(float(np.median(v)), 1) for k, v in sorted(stages.items())},
        }
    row["serve_rss_mb"] = round(_current_rss_mb(), 0)
    row["serve_peak_rss_mb"] = round(_rss_mb(), 0)
    row["serve_rss_over_start_mb"] = round(row["serve_rss_mb"] - open_rss, 0)
    # One candidate's map data read cold (the caches hold recent ones): its features and retrieval keypoints.
    reads = []
    for k in rng.choice(db.n_panoramas, min(20, db.n_panoramas), replace=False):
        fresh = MapDatabase.load(out / "db", verify=False)
        tic = time.perf_counter()
        fresh.panorama_features(int(k))
        fresh.map_keypoints().of_panorama(int(k))
        reads.append((time.perf_counter() - tic) * 1e3)
    row["candidate_read_ms"] = round(float(np.median(reads)), 2)
    # One candidate's panorama image and point index, cold: read from its file, or rendered from the points
    # (map.store_panoramas=false; the renderer is set up once per opened map, timed apart).
    fresh = MapDatabase.load(out / "db", verify=False)
    tic = time.perf_counter()
    if not fresh.config.store_panoramas:
        fresh.projector()
    row["panorama_setup_s"] = round(time.perf_counter() - tic, 2)
    reads = []
    for k in rng.choice(db.n_panoramas, min(20, db.n_panoramas), replace=False):
        tic = time.perf_counter()
        fresh.panorama_image(int(k)), fresh.panorama_point_index(int(k))
        reads.append((time.perf_counter() - tic) * 1e3)
    row["panorama_read_ms"] = round(float(np.median(reads)), 1)
    # One candidate window of the queries' camera, cold: what the fine stage reads (a map that renders its
    # panoramas renders only the window).
    width = geometry_for_camera(queries[0].camera, db.face_px, db.hec, method.retrieval).width_px
    fresh, reads = MapDatabase.load(out / "db", verify=False), []
    fresh.projector()
    for k in rng.choice(db.n_panoramas, min(20, db.n_panoramas), replace=False):
        tic = time.perf_counter()
        fresh.panorama_window(int(k), int(rng.integers(0, 4 * db.face_px)), width)
        reads.append((time.perf_counter() - tic) * 1e3)
    row["window_read_ms"] = round(float(np.median(reads)), 1)
    return row


def measure_size(length_m: float, args: dict, out: Path, context) -> dict:
    """One map length: generate, ingest and serve, each in a process of its own."""
    if args["reuse"] and (out / "db" / "manifest.json").is_file() and (out / "build.json").is_file():
        row = json.loads((out / "build.json").read_text())
    else:
        towns = args.get("towns_from")
        row = (
            linked_town(Path(towns) / out.name, out)
            if towns
            else _in_process(context, generate_size, length_m, args, out)
        )
        if "error" not in row:
            row = {**row, **_in_process(context, ingest_size, args, out)}
            (out / "build.json").write_text(json.dumps(row))
    if "error" not in row:
        served = _in_process(context, serve_size, args, out)
        row = {**row, **served}
        if "error" not in served:
            row["latency_p50_ms"] = row["prior"]["latency_p50_ms"]
            row["latency_no_prior_p50_ms"] = row["no_prior"]["latency_p50_ms"]
    return row


def _run_child(function, queue, *args) -> None:
    try:
        queue.put(function(*args))
    except Exception as exc:  # noqa: BLE001  (report any failure, do not hang the parent)
        queue.put({"error": f"{type(exc).__name__}: {exc}"})


def _in_process(context, function, *args) -> dict:
    queue = context.Queue()
    process = context.Process(target=_run_child, args=(function, queue, *args))
    process.start()
    row = queue.get()
    process.join()
    return row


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
    parser.add_argument("--reuse", action="store_true", help="serve databases already built under --out")
    parser.add_argument(
        "--towns-from",
        default=None,
        help="ingest the towns generated under this earlier --out (linked, not generated again)",
    )
    parser.add_argument(
        "--cold",
        action="store_true",
        help="drop each database's files from the page cache before serving it (runs compare alike)",
    )
    parser.add_argument("--index-precision", default="", help="float32 / float16 (default: the config's)")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        help="map build setting, e.g. map.store_panoramas=false or map.descriptor_precision=float16",
    )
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
        "reuse": a.reuse,
        "towns_from": a.towns_from,
        "cold": a.cold,
        "index_precision": a.index_precision,
        "set": a.set,
    }
    rows = []
    context = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="bench-scale-") as scratch:
        root = Path(a.out) if a.out else Path(scratch)
        for km in (float(s) for s in a.sizes.split(",")):
            row = measure_size(km * 1000.0, args, root / f"{km:g}km", context)
            rows.append({"length_km": km, **row})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    fits = {key: power_law(rows, key) for key in QUANTITIES}
    print(json.dumps({"settings": args, "rows": rows, "growth": fits}))


if __name__ == "__main__":
    main()
