"""Cross-street protocol: every model on every street, with the streets it was trained on named.

    python3 tests/benchmarks/bench_generalization.py \
        --model bundled \
        --model odom04=DIR_A:kitti-odom04 --model raw0005=DIR_B:kitti-raw0005 \
        --model synthetic=DIR_C:synthetic \
        [--streets kitti-odom04,kitti-raw0005] [--data-root ../shared/data] [--priors 10,none]
        [--deskew kitti-raw0005] [--frames-per-query 1] [--min-match-score S]

A model is ``LABEL`` (the bundled XFeat) or ``LABEL=MODEL_DIR:STREET+STREET`` (a train-features folder and the
streets it was trained on; ``synthetic`` for generated towns only). On each street the map is built from the
even frames' scans and the odd frames' camera 2 images are the queries (never trained on: training uses the
even frames' images). Per (model, street): precision of the matches at the true pose (the query against the
map's render there, 5 queries; bench_crossmodal's test) and, per prior, evaluate's R@1, RR, RMSE, localized,
wrong (localized outside 3 m / 5 deg) and p50 latency. ``seen`` says whether the street was in the model's
training data: only rows with seen false measure generalization. One JSON row per (model, street) as it is
done; the last line is one JSON object with all rows.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_crossmodal import correct_mask

from app.config import MapBuildConfig, ProjectionConfig
from app.evaluation import ERROR_GATE, EvaluationOptions, default_cache_dir, evaluate_kitti
from app.features import get_backend, resolve_model_dir
from app.features.camera_input import camera_to_gray
from app.io.kitti import KittiSequence
from app.projection.panorama import MapProjector

PRECISION_QUERIES = 5
MAX_KEYPOINTS = 2048


def parse_model(spec: str) -> dict:
    """``LABEL`` or ``LABEL=DIR:STREET+STREET`` -> {label, model_dir, trained_on} (DIR may be general)."""
    if "=" not in spec:
        return {"label": spec, "model_dir": None, "trained_on": []}
    label, rest = spec.split("=", 1)
    directory, _, streets = rest.partition(":")
    return {
        "label": label,
        "model_dir": resolve_model_dir(directory),
        "trained_on": [s for s in streets.split("+") if s],
    }


def precision_at_true_pose(
    sequence: KittiSequence, frames: list[int], queries: list[int], model_dir, min_match_score: float | None
) -> dict:
    """Matches of each query image against the map rendered at its true pose: correct within 4 px."""
    cloud, _ = sequence.build_map(frames, MapBuildConfig())
    projector = MapProjector(cloud, ProjectionConfig())
    camera = sequence.camera_intrinsics(2)
    backend = get_backend("xfeat", model_dir=model_dir)
    size = (camera.width, camera.height)
    matches = correct = 0
    for i in queries:
        pose = sequence.T_world_camera(i, 2)
        query = camera_to_gray(cv2.imread(str(sequence.image_path(i, 2)), cv2.IMREAD_COLOR))
        render = projector.render_perspective(pose, camera)
        fq, fr = backend.extract(query, MAX_KEYPOINTS), backend.extract_map(render.image, MAX_KEYPOINTS)
        pairs, scores = backend.match(fq, size, fr, size)
        if min_match_score is not None:
            pairs = pairs[np.asarray(scores) >= min_match_score]
        matches += len(pairs)
        correct += int(correct_mask(fq.keypoints, fr.keypoints, pairs, render, projector, pose, camera).sum())
    return {
        "matches": matches,
        "correct": correct,
        "precision": round(correct / matches, 4) if matches else 0.0,
    }


def evaluate_row(
    root: Path,
    sequence: KittiSequence,
    model_dir,
    prior: float | None,
    deskew: bool,
    frames_per_query: int,
    min_match_score: float | None,
) -> dict:
    n = len(sequence.frames)
    overrides = () if min_match_score is None else (f"localization.min_match_score={min_match_score}",)
    options = EvaluationOptions(
        map_frames=f"0:{n}:2",
        query_frames=f"1:{n}:2",
        camera=2,
        deskew=deskew,
        prior_radius_m=prior,
        model_dir=model_dir,
        cache_dir=default_cache_dir(),
        frames_per_query=frames_per_query,
        overrides=overrides,
    )
    report = evaluate_kitti(root, options, log=lambda _line: None)
    wrong = sum(
        1
        for q in report["queries"]
        if q["status"] == "localized"
        and not (q["t_err_m"] < ERROR_GATE[0] and q["r_err_deg"] < ERROR_GATE[1])
    )
    return {
        "prior_m": prior,
        "n_queries": report["n_queries"],
        "r_at_1": round(report["recall_at_k"]["1"], 3),
        "rr": {k: round(v, 3) for k, v in report["rr"].items()},
        "rmse_m": report["rmse_m"],
        "n_localized": report["n_localized"],
        "n_wrong": wrong,
        "p50_ms": report["latency_ms"]["p50"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", action="append", default=None, help="LABEL or LABEL=DIR:STREET+STREET")
    parser.add_argument("--streets", default="kitti-odom04,kitti-raw0005")
    parser.add_argument("--data-root", type=Path, default=ROOT.parent / "shared" / "data")
    parser.add_argument("--priors", default="10,none", help="comma-separated prior radii in m, or none")
    parser.add_argument("--deskew", default="", help="comma-separated streets whose scans are de-skewed")
    parser.add_argument("--frames-per-query", type=int, default=1)
    parser.add_argument("--min-match-score", type=float, default=None)
    args = parser.parse_args()
    models = [parse_model(spec) for spec in (args.model or ["bundled"])]
    priors = [None if p.strip() == "none" else float(p) for p in args.priors.split(",")]
    deskewed = {s for s in args.deskew.split(",") if s}
    rows, t0 = [], time.perf_counter()
    for street in args.streets.split(","):
        root = args.data_root / street
        if not (root / "calib.txt").exists():
            rows.append({"street": street, "skipped": f"{root} not found"})
            print(json.dumps(rows[-1]), flush=True)
            continue
        sequence = KittiSequence(root, deskew=street in deskewed)
        map_frames, query_frames = sequence.frames[0::2], sequence.frames[1::2]
        step = max(1, len(query_frames) // PRECISION_QUERIES)
        probes = query_frames[::step][:PRECISION_QUERIES]
        for model in models:
            tic = time.perf_counter()
            row = {
                "model": model["label"],
                "trained_on": model["trained_on"] or ["bundled XFeat (none of ours)"],
                "street": street,
                "seen": street in model["trained_on"],
                "deskew": street in deskewed,
                "frames_per_query": args.frames_per_query,
                "min_match_score": args.min_match_score,
                "precision_at_true_pose": precision_at_true_pose(
                    sequence, map_frames, probes, model["model_dir"], args.min_match_score
                ),
                "runs": [
                    evaluate_row(
                        root,
                        sequence,
                        model["model_dir"],
                        prior,
                        street in deskewed,
                        args.frames_per_query,
                        args.min_match_score,
                    )
                    for prior in priors
                ],
            }
            row["seconds"] = round(time.perf_counter() - tic, 1)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(
        json.dumps(
            {"benchmark": "generalization", "rows": rows, "total_s": round(time.perf_counter() - t0, 1)}
        )
    )


if __name__ == "__main__":
    main()
