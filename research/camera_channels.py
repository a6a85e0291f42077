"""Correct matches at the true pose per camera-channel mix (luminance, red, vegetation-brightened, ...).

    python3 research/camera_channels.py ../shared/data/kitti-raw0005 [--model-dir app/features/models/general]

LiDAR intensity is near-infrared reflectance; this asks whether a channel mix of the colour camera closer to
it (red; green-dominant pixels brightened as NIR brightens foliage) gives the feature model more correct
matches against the map's render at the true pose than luminance does. Map: the street's even scans;
queries: camera 2 of every 4th odd frame; CLAHE after each mix (the pipeline's rule). bench_crossmodal's
4 px test. Prints one JSON object (per mix: matches, correct, precision) on its last line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "benchmarks"))

from bench_crossmodal import score_matches  # noqa: E402

from app.config import MapBuildConfig, ProjectionConfig  # noqa: E402
from app.features import get_backend  # noqa: E402
from app.features.camera_input import apply_camera_clahe  # noqa: E402
from app.io.kitti import KittiSequence  # noqa: E402
from app.projection.panorama import MapProjector  # noqa: E402


def channel_mixes(bgr: np.ndarray) -> dict[str, np.ndarray]:
    """uint8 (H, W) images of one BGR image: luminance and the alternatives, each with CLAHE."""
    b, g, r = (bgr[:, :, i].astype(np.float32) for i in range(3))
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    excess_green = np.clip(g - np.maximum(r, b), 0, None)
    mixes = {
        "gray": gray,
        "red": r,
        "red_green": 0.5 * (r + g),
        "gray_plus_1.5_excess_green": gray + 1.5 * excess_green,
        "gray_plus_3_excess_green": gray + 3.0 * excess_green,
        "max_rgb": np.maximum(np.maximum(r, g), b),
    }
    return {k: apply_camera_clahe(np.clip(v, 0, 255).astype(np.uint8), 2.5, 8) for k, v in mixes.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("street", type=Path)
    parser.add_argument("--model-dir", default=str(ROOT / "app" / "features" / "models" / "general"))
    args = parser.parse_args()
    sequence = KittiSequence(args.street)
    cloud, _ = sequence.build_map(sequence.frames[::2], MapBuildConfig())
    projector = MapProjector(cloud, ProjectionConfig())
    camera = sequence.camera_intrinsics(2)
    size = (camera.width, camera.height)
    backend = get_backend("xfeat", model_dir=args.model_dir)
    totals: dict[str, list[int]] = {}
    for i in sequence.frames[1::4]:
        pose = sequence.T_world_camera(i, 2)
        render = projector.render_perspective(pose, camera)
        map_features = backend.extract_map(render.image, 2048)
        bgr = cv2.imread(str(sequence.image_path(i, 2)), cv2.IMREAD_COLOR)
        for name, image in channel_mixes(bgr).items():
            query = backend.extract(image, 2048)
            pairs, _ = backend.match(query, size, map_features, size)
            rng = np.random.default_rng(0)
            m, c, _ = score_matches(
                query.keypoints, map_features.keypoints, pairs, render, projector, pose, camera, rng
            )
            total = totals.setdefault(name, [0, 0])
            total[0] += m
            total[1] += c
    print(
        json.dumps(
            {
                k: {"matches": m, "correct": c, "precision": round(c / max(m, 1), 3)}
                for k, (m, c) in totals.items()
            }
        )
    )


if __name__ == "__main__":
    main()
