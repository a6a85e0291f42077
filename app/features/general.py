"""Packaging a train-features folder as ``models/general``; only if its training data may ship (not KITTI)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from app.checksums import file_sha256
from app.errors import ModelError
from app.features import learned
from app.features.runtime import MANIFEST_NAME, read_manifest

EXTRACTOR, WEIGHTS = learned.XFEAT_FILE, learned.BRANCH_WEIGHTS
# An asymmetric model's map side.
MAP_EXTRACTOR, MAP_WEIGHTS = learned.XFEAT_MAP_FILE, learned.MAP_BRANCH_WEIGHTS


def package_general_model(source: Path, target: Path) -> dict:
    """Copy extractor and weights to ``target`` with a manifest (source, data, licence, parity); return it."""
    source, target = Path(source), Path(target)
    manifest = read_manifest(source)
    entry = manifest.get("files", {}).get(EXTRACTOR)
    if entry is None or not (source / EXTRACTOR).is_file() or not (source / WEIGHTS).is_file():
        raise ModelError(
            f"not a train-features model folder ({EXTRACTOR}, {WEIGHTS}, manifest)", source=str(source)
        )
    data = entry.get("training_data") or {}
    if not data.get("shippable") or data.get("kitti"):
        raise ModelError(
            "its training data may not ship (only generated towns may: KITTI is CC BY-NC-SA)",
            source=str(source),
        )
    extractors = [EXTRACTOR]
    if (source / MAP_EXTRACTOR).is_file():
        extractors.append(MAP_EXTRACTOR)
    for name in extractors:
        recorded = manifest.get("files", {}).get(name) or {}
        if file_sha256(source / name) != recorded.get("sha256"):
            raise ModelError(f"{name} does not match its manifest", source=str(source))
    xfeat = manifest["backends"]["xfeat"]
    if not (xfeat.get("parity") or {}).get("passed"):
        raise ModelError("the export's parity check did not pass", source=str(source))
    target.mkdir(parents=True, exist_ok=True)
    weights = [WEIGHTS] + ([MAP_WEIGHTS] if MAP_EXTRACTOR in extractors else [])
    for name in [*extractors, *weights]:
        shutil.copyfile(source / name, target / name)
    for stale in {MAP_EXTRACTOR, MAP_WEIGHTS} - set(extractors) - set(weights):
        (target / stale).unlink(missing_ok=True)
    sides = {
        EXTRACTOR: "camera images" if len(extractors) > 1 else "camera and map images",
        MAP_EXTRACTOR: "map images",
    }
    files = {
        name: {
            **manifest["files"][name],
            "model": f"XFeat, descriptors trained on generated towns (the general model; {sides[name]})",
            "shipped": True,
            "bytes": (target / name).stat().st_size,
        }
        for name in extractors
    }
    packaged = {
        "format": 1,
        "exporter": manifest.get("exporter"),
        "files": files,
        "backends": {
            "xfeat": {
                **{k: v for k, v in xfeat.items() if k not in ("files", "bytes")},
                "files": extractors,
                "bytes": sum(files[name]["bytes"] for name in extractors),
                "matcher_files": "the bundled LighterGlue (app/features/models/lighterglue_xfeat)",
            }
        },
    }
    (target / MANIFEST_NAME).write_text(json.dumps(packaged, indent=2, default=str) + "\n")
    return packaged
