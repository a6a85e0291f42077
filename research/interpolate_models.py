"""Weight-space averages of feature models: a "soup" of runs of one recipe, or WiSE-FT's interpolation
between the bundled descriptors and a fine-tuned model (Wortsman et al., "Robust fine-tuning of zero-shot
models", CVPR 2022: interpolating weights keeps the fine-tuned model's gains and recovers robustness
outside its training distribution, which is the synthetic-to-real question here).

    python3 research/interpolate_models.py --out /tmp/models/NAME MODEL_DIR:WEIGHT [MODEL_DIR:WEIGHT ...]

MODEL_DIR "bundled" stands for the bundled XFeat's own descriptor branch. Weights are normalised to sum 1.
The result is exported and parity-checked like a train-features folder.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from app.config import AdaptationConfig
from app.features.adapt.export import BRANCH_WEIGHTS, export_adapted
from app.features.adapt.model import AdaptedXFeat, bundled_xfeat_net
from app.features.runtime import read_manifest


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("models", nargs="+")
    args = parser.parse_args()
    model = AdaptedXFeat(bundled_xfeat_net(), "block3")
    bundled = {k: v.clone() for k, v in model.branch.state_dict().items()}
    parts, training = [], []
    for spec in args.models:
        folder, weight = spec.rsplit(":", 1)
        state = (
            bundled if folder == "bundled" else torch.load(Path(folder) / BRANCH_WEIGHTS, weights_only=True)
        )
        parts.append((float(weight), state))
        if folder != "bundled":
            entry = read_manifest(Path(folder))["files"]["xfeat.onnx"]
            training.append(
                {"model": folder, "weight": float(weight), "training_data": entry["training_data"]}
            )
    total = sum(w for w, _ in parts)
    mixed = {
        k: sum(w * state[k].float() for w, state in parts) / total if v.is_floating_point() else v
        for k, v in bundled.items()
    }
    model.branch.load_state_dict(mixed)
    data = training[0]["training_data"] if training else {"kitti": [], "shippable": True}
    shippable = all(t["training_data"].get("shippable") for t in training)
    report = {
        "interpolation": [
            {"model": s.rsplit(":", 1)[0], "weight": w / total}
            for s, (w, _) in zip(args.models, parts, strict=True)
        ],
        "sources": training,
        "training_data": {**data, "shippable": shippable},
    }
    export_adapted(model, args.out, AdaptationConfig(iterations=0), report)
    print(json.dumps({"out": str(args.out), "weights": report["interpolation"]}))


if __name__ == "__main__":
    main()
