"""Cross-modal matching quality: KITTI camera images against LiDAR intensity renders at the true pose.

    python3 tests/benchmarks/bench_crossmodal.py [--backends xfeat,aliked,sift,orb] [--max-keypoints 2048]
        [--model-dir DIR] [--queries 1,11,21,31,41 | odd] [--min-match-score S] [--data DIR]
        [--set projection.FIELD=VALUE]

Map: the even scans of ../shared/data/kitti-odom04 (``--data``: another street; MapBuildConfig defaults).
Queries: camera 2 of odd frames 1, 11, 21, 31, 41 (``odd``: every odd frame; camera_to_gray: grayscale +
CLAHE). Each query is matched against the perspective
intensity render of the map (MapProjector, ProjectionConfig defaults) made at its ground-truth pose with the
true intrinsics. A match is correct when the render keypoint's 3D map point, projected with the true pose,
lands within 4 px of the camera keypoint; render keypoints on empty pixels count as wrong. ``chance`` is the
same test with the camera keypoints shifted by 20-60 px (what random matches score). This is the yardstick of
the cross-modal pipeline (see shared/notes/crossmodal-evidence.md). ``--model-dir DIR`` adds XFeat loaded from
that model folder (e.g. written by ``lidar-reloc train-features``), reported as ``xfeat_adapted``, on the same
renders. ``--min-match-score S`` keeps only matches the matcher scores at least S (the pipeline's
LocalizationConfig.min_match_score); every backend's entry also has ``by_score``: matches, correct and
precision among the matches scored at least 0.1, 0.2, 0.3 and 0.5. Prints one JSON object on its last line.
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

from app.config import MapBuildConfig, ProjectionConfig, section_from_assignments
from app.errors import ModelError
from app.features import get_backend
from app.features.camera_input import camera_to_gray
from app.geometry import invert_pose, transform_points
from app.io.kitti import KittiSequence
from app.projection.panorama import MapProjector

DATA = ROOT.parent / "shared" / "data" / "kitti-odom04"
QUERIES = (1, 11, 21, 31, 41)
CORRECT_PX = 4.0
SCORE_LEVELS = (0.1, 0.2, 0.3, 0.5)


def project(points_map: np.ndarray, T_map_camera: np.ndarray, camera) -> np.ndarray:
    """Pixel positions of map points seen by the camera (NaN behind it or for NaN points)."""
    p = transform_points(invert_pose(T_map_camera), points_map)
    z = np.where(p[:, 2] > 0.1, p[:, 2], np.nan)
    return np.stack([camera.fx * p[:, 0] / z + camera.cx, camera.fy * p[:, 1] / z + camera.cy], axis=1)


def render_points(render, keypoints: np.ndarray) -> np.ndarray:
    """Map-point index under each render keypoint (nearest pixel), -1 on empty pixels."""
    height, width = render.point_index.shape
    col = np.clip(np.rint(keypoints[:, 0]).astype(int), 0, width - 1)
    row = np.clip(np.rint(keypoints[:, 1]).astype(int), 0, height - 1)
    return render.point_index[row, col]


def correct_mask(query_kp, render_kp, pairs, render, projector, pose, camera) -> np.ndarray:
    """Per match: does the render keypoint's map point project within CORRECT_PX of the camera keypoint."""
    if len(pairs) == 0:
        return np.zeros(0, bool)
    points = projector.points_xyz(render_points(render, render_kp[pairs[:, 1]]))
    predicted = project(points, pose, camera)
    return np.linalg.norm(predicted - query_kp[pairs[:, 0]].astype(np.float64), axis=1) < CORRECT_PX


def score_matches(query_kp, render_kp, pairs, render, projector, pose, camera, rng) -> tuple[int, int, int]:
    """(matches, correct, correct by chance) for one query."""
    if len(pairs) == 0:
        return 0, 0, 0
    points = projector.points_xyz(render_points(render, render_kp[pairs[:, 1]]))
    predicted = project(points, pose, camera)
    camera_kp = query_kp[pairs[:, 0]].astype(np.float64)
    error = np.linalg.norm(predicted - camera_kp, axis=1)
    shift = rng.uniform(20, 60, size=(len(pairs), 1)) * rng.choice([-1, 1], size=(len(pairs), 2))
    chance = np.linalg.norm(predicted - (camera_kp + shift), axis=1)
    return len(pairs), int(np.sum(error < CORRECT_PX)), int(np.sum(chance < CORRECT_PX))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", default="xfeat,aliked,sift,orb")
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--model-dir", type=Path, default=None, help="also run XFeat from this model folder")
    parser.add_argument(
        "--queries", default=",".join(map(str, QUERIES)), help="comma-separated query frames, or odd"
    )
    parser.add_argument("--data", type=Path, default=DATA, help="KITTI-layout street (default kitti-odom04)")
    parser.add_argument(
        "--min-match-score",
        type=float,
        default=None,
        help="drop matches scored below this (default: all the matcher returns)",
    )
    parser.add_argument(
        "--set", action="append", default=[], help="projection.FIELD=VALUE: the renders' projection settings"
    )
    args = parser.parse_args()
    projection = section_from_assignments(ProjectionConfig(), "projection", args.set)
    if not args.data.is_dir():
        print(json.dumps({"benchmark": "crossmodal", "skipped": f"{args.data} not found"}))
        return
    t0 = time.perf_counter()
    sequence = KittiSequence(args.data)
    frames = list(sequence.frames)
    queries = frames[1::2] if args.queries == "odd" else [int(q) for q in args.queries.split(",")]
    cloud, _ = sequence.build_map(frames[::2], MapBuildConfig())
    projector = MapProjector(cloud, projection)
    camera = sequence.camera_intrinsics(2)
    t_map = time.perf_counter() - t0
    size = (camera.width, camera.height)
    views = []
    for i in queries:
        pose = sequence.T_world_camera(i, 2)
        query = camera_to_gray(cv2.imread(str(sequence.image_path(i, 2)), cv2.IMREAD_COLOR))
        views.append((i, pose, query, projector.render_perspective(pose, camera)))
    out: dict = {
        "benchmark": "crossmodal",
        "street": args.data.name,
        "queries": queries,
        "max_keypoints": args.max_keypoints,
        "min_match_score": args.min_match_score,
        "projection_overrides": args.set,
        "map_points": len(cloud),
        "map_and_render_s": round(t_map, 1),
    }
    names = args.backends.split(",")
    if args.model_dir is not None:
        names.append("xfeat_adapted")
        out["model_dir"] = str(args.model_dir)
    for name in names:
        try:
            backend = (
                get_backend("xfeat", model_dir=args.model_dir)
                if name == "xfeat_adapted"
                else get_backend(name)
            )
        except ModelError as exc:
            out[name] = {"skipped": str(exc)}
            continue
        rng = np.random.default_rng(0)
        t1 = time.perf_counter()
        per_query, totals, all_scores, all_correct = [], np.zeros(3, int), [], []
        for i, pose, query, render in views:
            fq = backend.extract(query, args.max_keypoints)
            fr = backend.extract_map(render.image, args.max_keypoints)
            pairs, scores = backend.match(fq, size, fr, size)
            scores = np.asarray(scores, np.float64)
            if args.min_match_score is not None:
                pairs, scores = pairs[scores >= args.min_match_score], scores[scores >= args.min_match_score]
            all_scores.append(scores)
            all_correct.append(
                correct_mask(fq.keypoints, fr.keypoints, pairs, render, projector, pose, camera)
            )
            counts = score_matches(fq.keypoints, fr.keypoints, pairs, render, projector, pose, camera, rng)
            totals += counts
            per_query.append(
                {"frame": i, "keypoints": [len(fq), len(fr)], "matches": counts[0], "correct": counts[1]}
            )
        matches, correct, chance = (int(v) for v in totals)
        out[name] = {
            "matches": matches,
            "correct": correct,
            "precision": round(correct / matches, 4) if matches else 0.0,
            "chance_precision": round(chance / matches, 4) if matches else 0.0,
            "seconds": round(time.perf_counter() - t1, 1),
            "per_query": per_query,
        }
        scores, correct_all = np.concatenate(all_scores), np.concatenate(all_correct)
        out[name]["by_score"] = {
            str(level): {
                "matches": int((scores >= level).sum()),
                "correct": int(correct_all[scores >= level].sum()),
                "precision": round(float(correct_all[scores >= level].mean()), 4)
                if (scores >= level).any()
                else 0.0,
            }
            for level in SCORE_LEVELS
        }
        print(f"{name}: {json.dumps(out[name])}", file=sys.stderr)
    out["total_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
