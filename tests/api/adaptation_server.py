"""A service process whose adaptation trainer is a stand-in, so that the adaptation job can be tested on
machines without torch (CI installs no torch). Run as ``adaptation_server.py --port P --data-dir D``.

The stand-in does what the real trainer (app.features.adapt.train.adapt_to_map) does before and after the
training itself: it pairs every uploaded view with the map rendered at its pose (app.features.adapt.pairs,
numpy only) and refuses views whose render is blank, reports progress, and writes a model folder in the
layout train-features exports, here with the bundled XFeat weights and an adaptation record in its
manifest. Everything after it is the service's own code: re-extraction of the map's features with that
folder, the database swap, the file rows, and the model the map is then served with. The real trainer runs
end to end in test_adaptation.py's torch test. STANDIN_TRAIN_S (env) makes the "training" last that long,
so that tests can act while a job runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

import uvicorn

from app.api.app import create_app
from app.errors import ModelError
from app.features import learned
from app.features.adapt.pairs import view_pairs
from app.features.runtime import MANIFEST_NAME, MODELS_DIR, read_manifest
from app.settings import load_settings


# start_model is unused: it is part of the trainer signature that the worker calls.
def standin_trainer(projector, views, out_dir, config, log, progress, start_model=None) -> dict:  # noqa: ARG001
    pairs = view_pairs(views, projector, config.scales[:1])
    blank = [pair.frame for pair in pairs if pair.valid_fraction < 0.05]
    if blank:
        raise ModelError(
            f"views {blank}: the map rendered at their poses is blank", source="stand-in trainer"
        )
    seconds = float(os.environ.get("STANDIN_TRAIN_S", "0"))
    for step in range(10):
        progress(step / 10)
        time.sleep(seconds / 10)
    out_dir = Path(out_dir)
    names = [
        learned.XFEAT_FILE,
        *learned.matcher_files(learned.LIGHTERGLUE_DIR, learned.XFeatBackend.matcher_layers),
    ]
    for name in names:
        (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(MODELS_DIR / name, out_dir / name)
    manifest = read_manifest(MODELS_DIR)
    manifest["backends"]["xfeat"]["adaptation"] = {
        "config": dataclasses.asdict(config),
        "training": {
            "stand_in": True,
            "history": [{"iteration": config.iterations, "loss": 0.0}],
            # what it trained on: a self-labelled job's poses are the service's answers
            "views": [{"frame": v.frame, "T_map_camera": v.T_map_camera.tolist()} for v in views],
        },
    }
    (out_dir / MANIFEST_NAME).write_text(json.dumps(manifest, indent=2, default=str))
    log(f"stand-in model written to {out_dir}")
    return {"views": len(views), "pairs": len(pairs), "train_s": seconds, "history": []}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--data-dir", type=Path, required=True)
    parser.add_argument("--log-level", default="warning")
    args = parser.parse_args()
    app = create_app(load_settings(data_dir=args.data_dir))
    app.state.service.adapt_features = standin_trainer
    uvicorn.run(app, host="127.0.0.1", port=args.port, log_level=args.log_level, workers=1)


if __name__ == "__main__":
    main()
