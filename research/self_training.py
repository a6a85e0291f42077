"""Adapt a feature model to a street from the service's own accepted answers: no camera pose is given.

    python3 research/self_training.py ../shared/data/kitti-raw0005 --answers drive.json --out /tmp/models/NAME
        [--map-frames 0:39:2] [--start-model app/features/models/general] [--iterations 1000]
        [--camera 2] [--min-inliers 0] [--max-error 0] [--true-poses]

A LiDAR-only map has no camera images with known poses, but a robot that drives it has camera images and
the answers the service accepted for them. ``drive.json`` is ``lidar-reloc evaluate --json`` over such a
drive (e.g. the mapping frames' images, ``--query-frames 0:39:2``); every localized answer's estimated pose
(est_position + est_orientation_xyzw, never the ground truth) pairs its image with the map's render there,
and the start model is adapted on those pairs as ``train-features`` adapts on true poses; ``--min-inliers``
keeps only answers with that many (joint) inliers, a stricter gate for training data than for answers. The
answers' ground-truth errors are only printed, to say how clean the pseudo-labels were; ``--max-error M``
(> 0) drops answers more than M m off, the oracle that bounds what a perfect confidence would give, and
``--true-poses`` trains on the same frames at their true poses, the control that says what the pose
errors of the answers cost.
The model is trained on KITTI images: never commit or ship it (its manifest says so).
"""

from __future__ import annotations

import argparse
import ast
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from app.config import AdaptationConfig, MapBuildConfig, ProjectionConfig
from app.features.adapt.pairs import CameraView
from app.features.camera_input import camera_to_gray
from app.geometry import pose_from_quaternion
from app.io.kitti import KittiSequence, parse_frames
from app.projection.panorama import MapProjector


def accepted_views(
    answers: dict,
    sequence: KittiSequence,
    camera_index: int,
    max_error_m: float,
    true_poses: bool = False,
    min_inliers: int = 0,
):
    """(views at the answers' estimated poses, their ground-truth errors in m) of the localized answers
    with at least ``min_inliers``; ``true_poses``: the same frames at their true poses instead (the
    control for pose noise)."""
    camera = sequence.camera_intrinsics(camera_index)
    views, errors = [], []
    for record in answers["queries"]:
        if record["status"] != "localized" or record.get("est_orientation_xyzw") is None:
            continue
        if record["inliers"] < min_inliers:
            continue
        if max_error_m > 0 and record["t_err_m"] > max_error_m:
            continue
        pose = pose_from_quaternion(
            np.array(record["est_position"], float), np.array(record["est_orientation_xyzw"], float)
        )
        if true_poses:
            pose = sequence.T_world_camera(int(record["frame"]), camera_index)
        image = cv2.imread(str(sequence.image_path(record["frame"], camera_index)), cv2.IMREAD_COLOR)
        views.append(CameraView(camera_to_gray(image), pose, camera, int(record["frame"])))
        errors.append(float(record["t_err_m"]))
    return views, errors


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("street", type=Path)
    parser.add_argument("--answers", type=Path, required=True, help="lidar-reloc evaluate --json of a drive")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--map-frames", default=None, help="START:STOP:STEP (default: the even frames)")
    parser.add_argument("--start-model", type=Path, default=Path("app/features/models/general"))
    parser.add_argument("--iterations", type=int, default=1000)
    parser.add_argument("--camera", type=int, default=2)
    parser.add_argument("--max-error", type=float, default=0.0)
    parser.add_argument("--min-inliers", type=int, default=0, help="keep answers with this many inliers")
    parser.add_argument("--true-poses", action="store_true", help="control: the accepted frames' true poses")
    parser.add_argument("--set", action="append", default=[], help="AdaptationConfig field=value")
    args = parser.parse_args()
    from app.features.adapt.train import adapt_to_maps  # torch: the training set-up only, not the labels

    sequence = KittiSequence(args.street)
    frames = list(parse_frames(args.map_frames)) if args.map_frames else list(sequence.frames)[::2]
    answers = json.loads(args.answers.read_text())
    views, errors = accepted_views(
        answers, sequence, args.camera, args.max_error, args.true_poses, args.min_inliers
    )
    if not views:
        raise SystemExit(f"no localized answer in {args.answers} passes the filters: nothing to train on")
    print(
        f"{len(views)} accepted answers of {len(answers['queries'])}; ground-truth error median "
        f"{np.median(errors):.2f} m, max {np.max(errors):.2f} m, {sum(e > 3 for e in errors)} beyond 3 m",
        flush=True,
    )
    cloud, _ = sequence.build_map(list(frames), MapBuildConfig())
    projector = MapProjector(cloud, ProjectionConfig())
    overrides = {key: ast.literal_eval(value) for key, value in (item.split("=", 1) for item in args.set)}
    config = replace(AdaptationConfig(), iterations=args.iterations, **overrides)  # as train_from_pairs
    training_data = {
        "kind": "self-training on accepted answers",
        "kitti": [{"sequence": str(args.street), "answers": str(args.answers), "camera": args.camera}],
        "licence": "CC BY-NC-SA 3.0 (KITTI)",
        "shippable": False,
    }
    report = adapt_to_maps(
        [(projector, views)],
        args.out,
        config,
        log=lambda line: print(line, flush=True),
        start_model=args.start_model,
        training_data=training_data,
    )
    print(json.dumps({"out": str(args.out), "views": len(views), "train_s": report["train_s"]}))


if __name__ == "__main__":
    main()
