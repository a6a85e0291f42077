"""Generate synthetic-town training pairs once and pickle them, so training levers can be compared on the
same pairs without regenerating towns (~1.5 min per town on this machine).

    python3 research/town_pairs.py --seeds 1000:1010 --out /tmp/pairs [--views 24] [--generator 1]
        [--scales 0.35,0.5,0.7,1.0] [--upsampled-renders 0.35:1.0,0.35:0.7] [--set projection.FIELD=VALUE]

Writes one ``town_<seed>.pkl`` per town: the list of TrainingPair at the scales (default
AdaptationConfig().scales), plus, per ``R:S`` of --upsampled-renders, pairs whose camera image is at scale S
and whose render is made at scale R and resized to S: what the fine stage's second stage meets (a camera crop
at full resolution against a map crop zoomed up from the panorama's resolution), and, with --view-offset
M:DEG, one more pair per view and scale whose render is made up to M m and DEG deg from the camera (a
panorama is never at the camera), its correspondences through the map points (TrainingPair.camera_xy).
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import time
from pathlib import Path

import cv2
import numpy as np

from app.config import AdaptationConfig, ProjectionConfig, section_from_assignments
from app.features.adapt.pairs import TrainingPair, render_pair, view_pairs
from app.features.adapt.synthetic import synthetic_views, town_config
from research.offset_pairs import camera_perturbation, offset_render_pair


def upsampled_render_pair(view, projector, render_scale: float, scale: float) -> TrainingPair:
    """The camera image at ``scale`` against the render at ``render_scale`` resized to the same size."""
    pair, _ = render_pair(view.gray, projector, view.T_map_camera, view.camera, view.frame, scale)
    low, _ = render_pair(view.gray, projector, view.T_map_camera, view.camera, view.frame, render_scale)
    size = (pair.camera_gray.shape[1], pair.camera_gray.shape[0])
    render = cv2.resize(low.render_gray, size, interpolation=cv2.INTER_LINEAR)
    valid = cv2.resize(low.valid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool)
    return dataclasses.replace(pair, render_gray=render, valid=valid)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", default="1000:1010")
    parser.add_argument("--views", type=int, default=24)
    parser.add_argument("--generator", type=int, default=1)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--scales", default=None)
    parser.add_argument("--upsampled-renders", default="")
    parser.add_argument(
        "--view-offset",
        default="",
        help="M:DEG: also one pair per view and scale rendered up to M m / DEG deg away from the camera",
    )
    parser.add_argument(
        "--set", action="append", default=[], help="projection.FIELD=VALUE: the renders' projection settings"
    )
    args = parser.parse_args()
    projection = section_from_assignments(ProjectionConfig(), "projection", args.set)
    start, stop = (int(s) for s in args.seeds.split(":"))
    args.out.mkdir(parents=True, exist_ok=True)
    for seed in range(start, stop):
        path = args.out / f"town_{seed}.pkl"
        if path.exists():
            continue
        t0 = time.perf_counter()
        projector, views = synthetic_views(town_config(seed, args.views, version=args.generator), projection)
        scales = (
            AdaptationConfig().scales
            if args.scales is None
            else tuple(float(x) for x in args.scales.split(","))
        )
        pairs = view_pairs(views, projector, scales)
        for spec in filter(None, args.upsampled_renders.split(",")):
            render_scale, scale = (float(x) for x in spec.split(":"))
            pairs += [upsampled_render_pair(v, projector, render_scale, scale) for v in views]
        if args.view_offset:
            offset_m, offset_deg = (float(x) for x in args.view_offset.split(":"))
            rng = np.random.default_rng(seed)
            pairs += [
                offset_render_pair(
                    v.gray,
                    projector,
                    v.T_map_camera,
                    v.camera,
                    camera_perturbation(offset_m, offset_deg, rng),
                    v.frame,
                    scale,
                )
                for v in views
                for scale in scales
            ]
        with open(path.with_suffix(".tmp"), "wb") as f:
            pickle.dump(pairs, f, protocol=pickle.HIGHEST_PROTOCOL)
        path.with_suffix(".tmp").rename(path)
        print(f"town {seed}: {len(pairs)} pairs, {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
