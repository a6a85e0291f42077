"""Coarse retrieval on kitti-odom04: Recall@1/5/10 per global-descriptor option, camera vs control queries.

Map from the even scans (panoramas every 1 m), queries = camera 2 of the odd frames. For every descriptor
option the same queries are retrieved twice: the real camera image (cross-modal), and, as a control, an
intensity render of the map at the true camera pose (same modality as the map: shows what the descriptor
can do when the appearance gap is removed). With and without a 10 m prior (truth + random offset).

    python3 tests/benchmarks/bench_retrieval.py [--backend xfeat] [--cache-dir DIR] [--step 2]

Prints one JSON object on its last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from app.config import resolve_config
from app.evaluation import (
    RECALL_KS,
    default_cache_dir,
    first_correct_rank,
    map_database_config,
    open_map_database,
    perturbed_prior,
    read_query_image,
    up_direction,
)
from app.io.kitti import KittiSequence, parse_frames
from app.mapdb import resolve_backend
from app.retrieval.query import preprocess_query
from app.retrieval.retriever import Retriever

DATA = ROOT.parent / "shared" / "data" / "kitti-odom04"
OPTIONS = {
    "vlad": {"descriptor": "vlad"},
    "vlad_pca256": {"descriptor": "vlad", "pca_dim": 256},
    "vlad_rerank": {"descriptor": "vlad", "rerank": True},
    "mean": {"descriptor": "mean"},
}


def recall(ranks: list[int | None]) -> dict[str, float]:
    return {
        str(k): round(sum(1 for r in ranks if r is not None and r <= k) / len(ranks), 3)
        for k in RECALL_KS[:3]
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--backend", default="xfeat")
    parser.add_argument("--cache-dir", type=Path, default=default_cache_dir())
    parser.add_argument("--step", type=int, default=2, help="every step-th odd frame is a query")
    parser.add_argument("--prior-radius", type=float, default=10.0)
    args = parser.parse_args()
    if not args.data.is_dir():
        print(json.dumps({"skipped": f"{args.data} is absent"}))
        return
    sequence = KittiSequence(args.data)
    camera = sequence.camera_intrinsics(2)
    backend = resolve_backend(args.backend)
    db_config = map_database_config(resolve_config(sections={"map": {"backend": args.backend}}), camera)
    db, _ = open_map_database(
        sequence, list(parse_frames("0:51:2")), db_config, backend, args.cache_dir, print
    )
    projector = db.projector()
    frames = list(parse_frames("1:51:2"))[:: args.step]
    up = up_direction(np.asarray(db.panorama_poses))
    queries = []
    for frame in frames:
        truth = sequence.T_world_camera(frame, 2)
        camera_image = read_query_image(sequence.image_path(frame, 2))
        render = projector.render_perspective(truth, camera).image_u8
        queries.append(
            (
                truth,
                preprocess_query(camera_image, camera, face_px=db.face_px, hec=db.hec),
                preprocess_query(render, camera, face_px=db.face_px, hec=db.hec),
            )
        )
    rng = np.random.default_rng(0)
    priors = [perturbed_prior(t[:3, 3], args.prior_radius, up, rng) for t, _, _ in queries]
    result = {
        "backend": backend.name,
        "n_queries": len(queries),
        "n_panoramas": db.n_panoramas,
        "options": {},
    }
    for name, changes in OPTIONS.items():
        retriever = Retriever(db, backend, replace(db.retrieval_config, **changes))
        entry = {}
        for prior_name, prior_list in (("no_prior", [None] * len(queries)), ("prior_10m", priors)):
            for kind, pick in (("camera", 1), ("render_control", 2)):
                tic = time.perf_counter()
                ranks = [
                    first_correct_rank(retriever.retrieve(q[pick], prior).ranked, q[0][:3, 3])
                    for q, prior in zip(queries, prior_list, strict=True)
                ]
                entry[f"{kind}_{prior_name}"] = {
                    "recall_at_k": recall(ranks),
                    "ms_per_query": round((time.perf_counter() - tic) * 1e3 / len(queries), 1),
                }
        result["options"][name] = entry
        print(name, json.dumps(entry))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
