"""The fine stage on kitti-odom04, measured against ground truth: where correspondences go wrong.

python3 tests/benchmarks/bench_fine_kitti.py [--backend xfeat] [--prior-radius 10 [--prior-offset 30]]
    [--frames 1:51:2] [--query-source camera|render] [--set max_keypoints=512 ...] [--draw /tmp/loc]
    [--cache-dir DIR]

--query-source render replaces each camera image by a render of the map at the true camera pose (the
method's assumption holding exactly, on real LiDAR geometry): the control for the cross-modal gap.
--set overrides LocalizationConfig fields (Python literals).

Map from the even frames (the evaluate command's map database, from its cache), queries = camera 2 of the
given frames. For every query it runs the Relocalizer once and then, on the same gathered correspondences:
- precision at the true pose: a correspondence is correct when its 3D point reprojects within 4 px
  (and within 8 px) of its query keypoint with the ground-truth pose;
- each PnP solver (poselib, opencv_magsac, opencv_accurate) on exactly those correspondences, with and
  without the covisibility filter: translation / rotation error and inliers;
- covisibility of the correct and the wrong correspondences (how the filter threshold was chosen);
- per-stage latency.
With --draw, query/map match pairs of a few queries are drawn (green: correct at the true pose, red: wrong).
Prints one JSON object on the last line.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from app.config import LocalizationConfig, resolve_config
from app.evaluation import map_database_config, open_map_database, retrieval_config
from app.geometry import pose_error
from app.io.kitti import KittiSequence, parse_frames
from app.localization.pipeline import Relocalizer, consistent_with_views, gather
from app.localization.pnp import SOLVERS, estimate_pose, project_points
from app.localization.views import view_consistency
from app.mapdb import resolve_backend
from app.types import PosePrior

KITTI = Path(__file__).resolve().parents[3] / "shared" / "data" / "kitti-odom04"


def reprojection_at_truth(T_true: np.ndarray, camera, query_xy: np.ndarray, points: np.ndarray) -> np.ndarray:
    pixels, depth = project_points(T_true, points, camera.K)
    error = np.linalg.norm(pixels - query_xy, axis=1)
    error[~(depth > 0)] = np.inf
    return error


def draw_pair(query_gray: np.ndarray, view_image: np.ndarray, query_xy, map_xy, correct, path: Path) -> None:
    """Query (top) over the map image (bottom, scaled to the query's width), matches as lines."""
    scale = query_gray.shape[1] / view_image.shape[1]
    bottom = cv2.resize(view_image, (query_gray.shape[1], round(view_image.shape[0] * scale)))
    canvas = cv2.cvtColor(np.vstack([query_gray, bottom]), cv2.COLOR_GRAY2BGR)  # gray inputs only
    offset = np.array([0.0, query_gray.shape[0]])
    for q, m, ok in zip(query_xy, map_xy * scale + offset, correct, strict=True):
        colour = (0, 200, 0) if ok else (0, 0, 255)
        cv2.line(canvas, tuple(int(v) for v in q), tuple(int(v) for v in m), colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, tuple(int(v) for v in q), 2, colour, -1)
    cv2.imwrite(str(path), canvas)


def run(args) -> dict:
    sequence = KittiSequence(args.root)
    camera = sequence.camera_intrinsics(2)
    method = resolve_config(sections={"map": {"backend": args.backend}})
    db_config = map_database_config(method, camera)
    backend = resolve_backend(args.backend)
    cache = Path(args.cache_dir) if args.cache_dir else Path.home() / ".cache" / "lidar-reloc" / "evaluate"
    db, info = open_map_database(
        sequence,
        list(parse_frames("0:51:2")),
        db_config,
        backend,
        cache,
        lambda line: print(line, file=sys.stderr),
    )
    overrides = {k: ast.literal_eval(v) for k, v in (item.split("=", 1) for item in args.set)}
    base = replace(LocalizationConfig(), **overrides)
    config = replace(base, covisibility_filter=False)  # the filter is applied below, to measure it
    relocalizer = Relocalizer(db, backend, config, retrieval_config(method, db_config))
    rng = np.random.default_rng(0)
    records, draw_dir = [], Path(args.draw) if args.draw else None
    covisibility = np.asarray(db.covisibility)
    positions = np.asarray(db.panorama_poses[:, :3, 3])
    road = np.gradient(positions, axis=0)
    road /= np.linalg.norm(road, axis=1, keepdims=True)
    for frame in parse_frames(args.frames):
        T_true = sequence.T_world_camera(frame, 2)
        image = cv2.imread(str(sequence.image_path(frame, 2)), cv2.IMREAD_COLOR)
        if args.query_source == "render":
            image = db.projector().render_perspective(T_true, camera).image
        prior = None
        if args.prior_radius and args.prior_offset:
            # Negatives: a prior centred prior_offset m along the road from the truth (towards the map's
            # middle), so that every candidate is at least prior_offset - prior_radius m away from it.
            middle = positions.mean(axis=0)
            nearest = int(np.argmin(np.linalg.norm(positions - T_true[:3, 3], axis=1)))
            along = road[nearest] * np.sign(road[nearest] @ (middle - T_true[:3, 3]) + 1e-9)
            prior = PosePrior(T_true[:3, 3] + args.prior_offset * along, args.prior_radius)
        elif args.prior_radius:
            offset = rng.normal(size=3) * [1, 0, 1]  # KITTI world: y is down; perturb in the ground plane
            offset *= rng.uniform(0, args.prior_radius) / max(np.linalg.norm(offset), 1e-9)
            prior = PosePrior(T_true[:3, 3] + offset, args.prior_radius)
        tic, cpu = time.perf_counter(), time.process_time()
        result, retrieval, trace = relocalizer.relocalize_detailed(image, camera, prior)
        latency, cpu_ms = (time.perf_counter() - tic) * 1e3, (time.process_time() - cpu) * 1e3
        traces = trace.rounds[0]
        correspondences = gather(traces)
        viewpoints = [t.view.viewpoint for t in traces if t.kept.any() and t.view.viewpoint is not None]
        error = reprojection_at_truth(T_true, camera, correspondences.query_xy, correspondences.positions)
        record = {
            "frame": frame,
            "latency_ms": round(latency, 1),
            "cpu_ms": round(cpu_ms, 1),
            "timings_ms": result.timings_ms,
            "status": result.status.value,
            "reason": result.reason and result.reason.value,
            "candidate_distance_m": [
                round(float(np.linalg.norm(c.position - T_true[:3, 3])), 1) for c in retrieval.selected
            ],
            "matches": int(sum(len(t.matches) for t in traces)),
            "stage2_matches": int(sum((t.matches.stage == 2).sum() for t in traces)),
            "correspondences": len(correspondences),
            "correct_4px": int((error < 4).sum()),
            "correct_8px": int((error < 8).sum()),
            "covisibility_correct": covisibility[correspondences.point_ids[error < 4]].tolist(),
            "covisibility_wrong": covisibility[correspondences.point_ids[error >= 8]].tolist(),
        }
        for min_covisibility in (0, 3, 5):
            keep = covisibility[correspondences.point_ids] >= min_covisibility
            for solver in SOLVERS:
                pnp = estimate_pose(
                    correspondences.query_xy[keep],
                    correspondences.positions[keep],
                    camera,
                    replace(base, solver=solver),
                )
                localized = (
                    pnp.success
                    and pnp.n_inliers >= config.min_inliers
                    and pnp.inlier_ratio >= config.min_inlier_ratio
                )
                dt, dr = pose_error(pnp.T_map_camera, T_true) if pnp.success else (None, None)
                entry = {
                    "localized": bool(localized),
                    "dt_m": dt and round(dt, 3),
                    "dr_deg": dr and round(dr, 3),
                    "inliers": pnp.n_inliers,
                    "n": int(keep.sum()),
                }
                if pnp.success and viewpoints:
                    gaps = np.array([view_consistency(pnp.T_map_camera, v) for v in viewpoints])
                    nearest = int(np.argmin(gaps[:, 0]))
                    entry["view_gap"] = [
                        round(float(g), 1) for g in gaps[nearest]
                    ]  # m, heading deg, tilt deg
                    entry["consistent"] = consistent_with_views(pnp.T_map_camera, viewpoints, base)
                    entry["localized"] = bool(localized and entry["consistent"])
                record[f"{solver}_cov{min_covisibility}"] = entry
        records.append(record)
        print(
            f"frame {frame}: {record['correspondences']} corr, {record['correct_4px']} correct@4px, "
            f"cands at {record['candidate_distance_m']} m, poselib {record['poselib_cov3']}, "
            f"{latency:.0f} ms",
            file=sys.stderr,
        )
        if draw_dir is not None and frame in args.draw_frames:
            for k, view_trace in enumerate(traces[:2]):
                ok = view_trace.kept
                err = reprojection_at_truth(
                    T_true, camera, view_trace.matches.query_xy[ok], view_trace.positions[ok]
                )
                gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                draw_pair(
                    gray,
                    view_trace.view.image,
                    view_trace.matches.query_xy[ok],
                    view_trace.matches.map_xy[ok],
                    err < 4,
                    draw_dir / f"matches_f{frame:02d}_c{k}.png",
                )
    summary = {}
    for key in [k for k in records[0] if k.startswith(SOLVERS)]:
        rows = [r[key] for r in records]
        good = [r for r in rows if r["localized"] and r["dt_m"] is not None]
        summary[key] = {
            "localized": len(good),
            "within_1m_3deg": sum(r["dt_m"] < 1 and r["dr_deg"] < 3 for r in good),
            "within_3m_5deg": sum(r["dt_m"] < 3 and r["dr_deg"] < 5 for r in good),
            "median_dt_m_localized": float(np.median([r["dt_m"] for r in good])) if good else None,
        }
    correct = np.concatenate([r["covisibility_correct"] for r in records]).astype(float)
    wrong = np.concatenate([r["covisibility_wrong"] for r in records]).astype(float)
    covis = {
        str(t): {
            "correct_kept": float((correct >= t).mean()) if len(correct) else None,
            "wrong_kept": float((wrong >= t).mean()) if len(wrong) else None,
        }
        for t in (1, 2, 3, 5, 8, 12)
    }
    for r in records:
        del r["covisibility_correct"], r["covisibility_wrong"]
    return {
        "backend": args.backend,
        "prior_radius": args.prior_radius,
        "prior_offset": args.prior_offset,
        "map_database": info,
        "n_queries": len(records),
        "precision_4px": sum(r["correct_4px"] for r in records)
        / max(1, sum(r["correspondences"] for r in records)),
        "precision_8px": sum(r["correct_8px"] for r in records)
        / max(1, sum(r["correspondences"] for r in records)),
        "query_source": args.query_source,
        "overrides": args.set,
        "latency_ms_p50": float(np.median([r["latency_ms"] for r in records])),
        "cpu_ms_p50": float(np.median([r["cpu_ms"] for r in records])),
        "solvers": summary,
        "covisibility_filter": covis,
        "n_correct_4px": len(correct),
        "n_wrong_8px": len(wrong),
        "queries": records,
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--root", default=str(KITTI))
    parser.add_argument("--backend", default="xfeat")
    parser.add_argument("--frames", default="1:51:2")
    parser.add_argument("--prior-radius", type=float, default=None)
    parser.add_argument(
        "--prior-offset",
        type=float,
        default=None,
        help="negatives: centre the prior this far along the road from the truth",
    )
    parser.add_argument("--draw", default=None)
    parser.add_argument("--draw-frames", type=int, nargs="*", default=[1, 21, 41])
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--query-source", choices=("camera", "render"), default="camera")
    parser.add_argument("--set", nargs="*", default=[])
    print(json.dumps(run(parser.parse_args())))
