"""The cross-modal levers, one at a time, on kitti-odom04: precision at the true pose and RR after PnP.

    python3 research/bench_levers.py [--frames 1:51:2] [--levers baseline,ws07,...] [--backend xfeat]
        [--model-dir DIR]

Map: the even scans 0..50 (MapBuildConfig defaults: per-ring normalization, static filter, 5 cm voxels),
rendered by MapProjector (ProjectionConfig defaults: soft z-buffer, CLAHE). Queries: camera 2 of the given
odd frames. For every lever (a camera input, a working scale, a render scale, render-to-query rounds, dense
refinement) and query:

- **precision at the true pose**: the fine stage's two-stage matching (app.localization.matching) of the
  camera image against the render at the ground-truth pose; a match is correct when its lifted 3D point,
  projected with the true pose, lands within 4 px of the camera keypoint (as in
  tests/benchmarks/bench_crossmodal.py);
- **RR after PnP from a perturbed start**: the true pose moved by 0.5-2 m (horizontal, random direction,
  plus 5 cm vertical noise) and turned by 3-10 deg about a random axis (seeded per frame, the same for every
  lever); then render at the start -> match -> PnP (render_to_query, ``rounds`` rounds; with 2 or more rounds
  the result must converge as in RenderToQueryRefiner.run), then the dense NMI refiner (time-boxed, accept
  only when NMI improves) when the lever has it. RR at 0.5 m/1 deg, 1 m/3 deg, 3 m/5 deg over all queries
  (a query that is not localized counts as a miss).

The covisibility filter is off here (no map database: every map point is a candidate); retrieval is not
involved (``lidar-reloc evaluate`` measures the whole pipeline). Prints a table and one JSON object on its
last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.config import LocalizationConfig, MapBuildConfig
from app.features import get_backend
from app.geometry import make_pose, pose_error
from app.io.kitti import KittiSequence, parse_frames
from app.localization.lifting import lift_to_3d
from app.localization.matching import MatchImage, two_stage_match
from app.localization.pipeline import FineTrace
from app.localization.pnp import project_points
from app.projection.hec import face_focal_px
from app.projection.panorama import MapProjector
from app.types import Reason, Status
from research.config import DenseRefineConfig, InvariantInputConfig, RenderToQueryConfig
from research.dense import DenseNMIRefiner
from research.invariant import camera_to_gray
from research.render_to_query import QueryRenderView, converged, render_to_query

DATA = ROOT.parent / "shared" / "data" / "kitti-odom04"
CORRECT_PX = 4.0
RR = {"0.5m_1deg": (0.5, 1.0), "1m_3deg": (1.0, 3.0), "3m_5deg": (3.0, 5.0)}
PIPELINE_SCALE = face_focal_px(480, True) / 707.0912  # the query working scale of preprocess_query (0.432)


@dataclass(frozen=True)
class Lever:
    camera_input: str = "gray_clahe"
    working_scale: float = PIPELINE_SCALE
    render_scale: float = 1.0
    rounds: int = 1
    dense: bool = False
    dense_config: DenseRefineConfig = field(default_factory=DenseRefineConfig)
    ransac_threshold_deg: float = LocalizationConfig().ransac_threshold_deg
    max_keypoints: int = LocalizationConfig().max_keypoints  # stage 1 and stage 2 (crop) budgets alike
    two_stage: bool = True


LEVERS = {
    "baseline": Lever(),
    "invariant": Lever(camera_input="invariant"),
    "invariant_clahe": Lever(camera_input="invariant_clahe"),
    "blend": Lever(camera_input="blend"),
    "ws07": Lever(working_scale=0.7),
    "ws07_render05": Lever(working_scale=0.7, render_scale=0.5),
    "ws07_blend": Lever(camera_input="blend", working_scale=0.7),
    "r2q": Lever(rounds=4),
    "ws07_r2q": Lever(working_scale=0.7, rounds=4),
    "ws07_blend_r2q": Lever(camera_input="blend", working_scale=0.7, rounds=4),
    "ws07_thr1": Lever(working_scale=0.7, ransac_threshold_deg=1.0),
    "ws07_thr1_r2q": Lever(working_scale=0.7, ransac_threshold_deg=1.0, rounds=4),
    "ws07_blend_thr1_r2q": Lever(camera_input="blend", working_scale=0.7, ransac_threshold_deg=1.0, rounds=4),
    "kp2048": Lever(max_keypoints=2048),
    "ws07_kp2048": Lever(working_scale=0.7, max_keypoints=2048),
    "ws07_kp2048_thr1": Lever(working_scale=0.7, max_keypoints=2048, ransac_threshold_deg=1.0),
    "ws07_kp2048_thr1_r2q": Lever(working_scale=0.7, max_keypoints=2048, ransac_threshold_deg=1.0, rounds=3),
    "ws07_kp2048_thr1_r2q_dense": Lever(
        working_scale=0.7, max_keypoints=2048, ransac_threshold_deg=1.0, rounds=3, dense=True
    ),
    "ws07_kp2048_thr1_r2q_dense6": Lever(
        working_scale=0.7,
        max_keypoints=2048,
        ransac_threshold_deg=1.0,
        rounds=3,
        dense=True,
        dense_config=DenseRefineConfig(ground_constrained=False),
    ),
    "ws07_kp2048_1stage": Lever(working_scale=0.7, max_keypoints=2048, two_stage=False),
    "ws07_kp2048_1stage_thr1": Lever(
        working_scale=0.7, max_keypoints=2048, two_stage=False, ransac_threshold_deg=1.0
    ),
    "ws07_kp2048_1stage_thr1_r2q": Lever(
        working_scale=0.7, max_keypoints=2048, two_stage=False, ransac_threshold_deg=1.0, rounds=3
    ),
    "ws07_kp2048_1stage_thr1_r2q_dense": Lever(
        working_scale=0.7, max_keypoints=2048, two_stage=False, ransac_threshold_deg=1.0, rounds=3, dense=True
    ),
    "dense": Lever(dense=True),
    "ws07_r2q_dense": Lever(working_scale=0.7, rounds=4, dense=True),
    "ws07_blend_r2q_dense": Lever(camera_input="blend", working_scale=0.7, rounds=4, dense=True),
}


@dataclass
class _Points:
    points_xyz: np.ndarray
    covisibility: np.ndarray
    n_panoramas: int = 1


def perturbation(frame: int) -> np.ndarray:
    """The start offset of one frame (same for every lever): T_true -> T_true @ delta in the camera frame.

    0.5-2 m in a random horizontal direction (+ 5 cm vertical noise); 3-10 deg of heading (about the camera's
    vertical axis) with 0.5 deg (1 sigma) of pitch and roll: what a retrieved candidate looks like (a level
    camera at a panorama position, heading quantized by the window stride), not a tumbling camera.
    """
    rng = np.random.default_rng(1000 + frame)
    heading = rng.uniform(0, 2 * np.pi)
    distance = rng.uniform(0.5, 2.0)
    # Camera frame: x right, y down, z forward; "horizontal" = the x-z plane of a level camera.
    shift = np.array([distance * np.sin(heading), rng.normal(0, 0.05), distance * np.cos(heading)])
    yaw = rng.choice([-1.0, 1.0]) * rng.uniform(3.0, 10.0)
    pitch, roll = rng.normal(0, 0.5, 2)
    rotation = Rotation.from_euler("yxz", [yaw, pitch, roll], degrees=True).as_matrix()
    return make_pose(rotation, shift)


def precision_at_truth(backend, projector, camera, truth, gray, lever: Lever, config: LocalizationConfig):
    """(matches, lifted, correct) of two-stage matching against the render at the true pose."""
    view = QueryRenderView(projector, camera, lever.working_scale, truth, lever.render_scale).for_candidate(
        None
    )
    query = MatchImage.at_scale(gray, lever.working_scale)
    matches = two_stage_match(backend, query, MatchImage.at_scale(view.image, view.working_scale), config)
    ids = lift_to_3d(matches.map_xy, view.point_index, config.lift_radius_px)
    ok = ids >= 0
    pixels, _ = project_points(truth, projector.points_xyz(ids[ok]), camera.K)
    correct = int((np.linalg.norm(pixels - matches.query_xy[ok], axis=1) < CORRECT_PX).sum())
    return len(matches), int(ok.sum()), correct


def run(frames: list[int], lever_names: list[str], backend_name: str, model_dir: Path | None = None) -> dict:
    sequence = KittiSequence(DATA)
    tic = time.perf_counter()
    cloud, _ = sequence.build_map(range(0, 51, 2), MapBuildConfig())
    projector = MapProjector(cloud)
    _ = projector.point_tree  # built once, outside the timed refinements
    camera = sequence.camera_intrinsics(2)
    points = _Points(cloud.xyz, np.ones(len(cloud), np.int32))
    backend = get_backend(backend_name, model_dir=model_dir)
    config = replace(LocalizationConfig(), covisibility_filter=False)
    print(f"map: {len(cloud)} points in {time.perf_counter() - tic:.1f} s", file=sys.stderr)
    images = {i: cv2.imread(str(sequence.image_path(i, 2)), cv2.IMREAD_COLOR) for i in frames}
    precision_cache: dict[tuple, tuple[int, int, int]] = {}
    rows = []
    for name in lever_names:
        lever = LEVERS[name]
        lever_config = replace(
            config,
            ransac_threshold_deg=lever.ransac_threshold_deg,
            max_keypoints=lever.max_keypoints,
            crop_max_keypoints=lever.max_keypoints,
            two_stage=lever.two_stage,
        )
        counts = np.zeros(3, int)
        records = []
        for i in frames:
            truth = sequence.T_world_camera(i, 2)
            gray = camera_to_gray(images[i], InvariantInputConfig(mode=lever.camera_input))
            key = (
                i,
                lever.camera_input,
                lever.working_scale,
                lever.render_scale,
                lever.max_keypoints,
                lever.two_stage,
            )
            if key not in precision_cache:
                precision_cache[key] = precision_at_truth(
                    backend, projector, camera, truth, gray, lever, lever_config
                )
            counts += precision_cache[key]
            start = truth @ perturbation(i)
            refiner = DenseNMIRefiner(projector, lever.dense_config) if lever.dense else None
            trace = FineTrace()
            t0 = time.perf_counter()
            result = render_to_query(
                MatchImage.at_scale(gray, lever.working_scale),
                camera,
                start,
                projector,
                points,
                backend,
                lever_config,
                rounds=lever.rounds,
                render_scale=lever.render_scale,
                trace=trace,
            )
            if (
                result.localized
                and lever.rounds >= 2
                and not converged(trace, lever_config, RenderToQueryConfig())
            ):
                result = replace(result, status=Status.not_localized, reason=Reason.not_converged)
            if refiner is not None and result.localized:
                refined = refiner.refine(result.T_map_camera, gray, camera)
                if refined is not None:
                    result = replace(result, T_map_camera=refined)
            seconds = time.perf_counter() - t0
            record = {
                "frame": i,
                "start_error": [round(v, 3) for v in pose_error(start, truth)],
                "precision_at_truth": precision_cache[key],
                "localized": result.localized,
                "reason": result.reason.value if result.reason else None,
                "seconds": round(seconds, 2),
                "rounds": len(trace.rounds),
                "inliers": result.inliers,
            }
            if result.localized:
                pnp_poses = [p.T_map_camera for p in trace.pnp if p.success]
                record["pnp_error"] = [round(v, 3) for v in pose_error(pnp_poses[-1], truth)]
                record["error"] = [round(v, 3) for v in pose_error(result.T_map_camera, truth)]
                if refiner is not None and refiner.last_report is not None:
                    rep = refiner.last_report
                    record["dense"] = {
                        "accepted": rep.T_map_camera is not None,
                        "reason": rep.reason,
                        "nmi": [round(rep.nmi_start, 4), round(rep.nmi_refined, 4)],
                        "seconds": round(rep.elapsed_s, 2),
                    }
            records.append(record)
            print(
                f"{name:22s} frame {i:2d} start {record['start_error']} -> "
                f"{record.get('error', record['reason'])} (pnp {record.get('pnp_error')}) "
                f"prec {precision_cache[key]} {seconds:.1f}s",
                file=sys.stderr,
                flush=True,
            )
        errors = [r.get("error", [np.inf, np.inf]) for r in records]
        row = {
            "lever": name,
            **{k: v for k, v in vars(lever).items() if k != "dense_config"},
            "matches": int(counts[0]),
            "lifted": int(counts[1]),
            "correct": int(counts[2]),
            "precision": round(counts[2] / max(counts[1], 1), 4),
            "rr": {
                k: round(float(np.mean([e[0] < t and e[1] < r for e in errors])), 3)
                for k, (t, r) in RR.items()
            },
            "median_error_m": round(float(np.median([e[0] for e in errors])), 3),
            "median_seconds": round(float(np.median([r["seconds"] for r in records])), 2),
            "records": records,
        }
        rows.append(row)
        print(
            f"== {name:22s} precision {row['precision']:.3f} ({row['correct']}/{row['lifted']})  "
            f"RR {row['rr']}  median err {row['median_error_m']} m  {row['median_seconds']} s",
            file=sys.stderr,
            flush=True,
        )
    return {
        "benchmark": "levers",
        "frames": frames,
        "backend": backend_name,
        "model_dir": None if model_dir is None else str(model_dir),
        "rows": rows,
    }


def format_table(report: dict) -> str:
    lines = [
        "| lever | correct / lifted | precision at true pose | RR 0.5m/1° | RR 1m/3° | RR 3m/5° | median s |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in report["rows"]:
        rr = row["rr"]
        lines.append(
            f"| {row['lever']} | {row['correct']} / {row['lifted']} | {100 * row['precision']:.1f} % | "
            f"{rr['0.5m_1deg']:.2f} | {rr['1m_3deg']:.2f} | {rr['3m_5deg']:.2f} | {row['median_seconds']} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", default="1:51:10")
    parser.add_argument(
        "--levers", default="baseline,ws07,blend,ws07_blend,r2q,ws07_blend_r2q,ws07_blend_r2q_dense"
    )
    parser.add_argument("--backend", default="xfeat")
    parser.add_argument(
        "--model-dir",
        type=Path,
        default=None,
        help="the backend's model folder (e.g. from train-features); default: bundled",
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if not DATA.is_dir():
        print(json.dumps({"benchmark": "levers", "skipped": f"{DATA} not found"}))
        return
    unknown = [n for n in args.levers.split(",") if n not in LEVERS]
    if unknown:
        parser.error(f"unknown levers {unknown}; known: {', '.join(LEVERS)}")
    report = run(list(parse_frames(args.frames)), args.levers.split(","), args.backend, args.model_dir)
    print(format_table(report), file=sys.stderr)
    if args.json:
        args.json.write_text(json.dumps(report, indent=1))
    print(
        json.dumps(
            {
                k: v if k != "rows" else [{kk: vv for kk, vv in r.items() if kk != "records"} for r in v]
                for k, v in report.items()
            }
        )
    )


if __name__ == "__main__":
    main()
