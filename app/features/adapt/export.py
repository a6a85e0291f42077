"""Export of an adapted XFeat in the bundled folder's layout, checked against bundled and PyTorch outputs."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from app.checksums import file_sha256
from app.config import AdaptationConfig
from app.errors import ModelError
from app.features import learned
from app.features.adapt.model import AdaptedXFeat, AdaptedXFeatGraph
from app.features.base import Features
from app.features.export import tool
from app.features.parity import compare_features, pair_keypoints
from app.features.runtime import MANIFEST_NAME, MODELS_DIR, create_session, read_manifest
from app.features.testimage import textured_image

Log = Callable[[str], None]
BRANCH_WEIGHTS, MAP_BRANCH_WEIGHTS = learned.BRANCH_WEIGHTS, learned.MAP_BRANCH_WEIGHTS


def _export_extractor(model: AdaptedXFeat, path: Path, side: str = "query") -> None:
    image = torch.from_numpy(textured_image(*tool.CHECK_SIZE).astype(np.float32) / np.float32(255.0))[
        None, None
    ]
    height, width = 32 * torch.export.Dim("h32", min=1), 32 * torch.export.Dim("w32", min=1)
    with torch.no_grad():
        tool._export_one(
            AdaptedXFeatGraph(model, side).eval(),
            (image, torch.tensor(tool.CHECK_MAX_KEYPOINTS)),
            ({2: height, 3: width}, None),
            tool.EXTRACTOR_IO,
            path,
        )


def _torch_features(model: AdaptedXFeat, image: np.ndarray, max_keypoints: int, side: str) -> Features:
    x = torch.from_numpy(image.astype(np.float32) / np.float32(255.0))[None, None]
    with torch.no_grad():
        graph = AdaptedXFeatGraph(model, side).eval()
        keypoints, scores, descriptors = graph(x, torch.tensor(max_keypoints))
    keep = scores.numpy() > 0
    return Features(keypoints.numpy()[keep], scores.numpy()[keep], descriptors.numpy()[keep])


def check_adapted(model: AdaptedXFeat, out_dir: Path) -> dict:
    """Parity of the exported extractor (and an asymmetric model's map extractor) with PyTorch and with the
    bundled keypoints."""
    create_session.cache_clear()  # a re-export in this process must not reuse old sessions
    report = _check_side(model, out_dir, "query")
    if model.asymmetric:
        report["map_side"] = _check_side(model, out_dir, "map")
        report["passed"] = bool(report["passed"] and report["map_side"]["passed"])
    return report


def _check_side(model: AdaptedXFeat, out_dir: Path, side: str) -> dict:
    image = textured_image(*tool.CHECK_SIZE)
    backend = learned.XFeatBackend(model_dir=out_dir)
    extract = backend.extract_map if side == "map" else backend.extract
    adapted = extract(image, tool.CHECK_MAX_KEYPOINTS)
    bundled = learned.XFeatBackend().extract(image, tool.CHECK_MAX_KEYPOINTS)
    same = compare_features(bundled, adapted, 0.0)
    torch_features = _torch_features(model, image, tool.CHECK_MAX_KEYPOINTS, side)
    vs_torch = compare_features(torch_features, adapted, 1e-3)
    index = pair_keypoints(bundled.keypoints, adapted.keypoints, 0.0)
    changed = (
        1.0 - np.sum(bundled.descriptors[index] * adapted.descriptors, axis=1)
        if index is not None
        else np.array([np.nan])
    )
    report = {
        "image_size": list(tool.CHECK_SIZE),
        "keypoints": len(adapted),
        "same_keypoints_as_bundled": same.same_keypoints,
        "max_score_diff_vs_bundled": same.max_score_diff,
        "mean_cosine_distance_to_bundled": round(float(np.mean(changed)), 5),
        "same_keypoints_as_torch": vs_torch.same_keypoints,
        "max_descriptor_diff_vs_torch": vs_torch.max_descriptor_diff,
    }
    report["passed"] = bool(
        same.same_keypoints
        and vs_torch.same_keypoints
        and vs_torch.max_descriptor_diff <= tool.DESCRIPTOR_TOL
    )
    return report


def _manifest(out_dir: Path, config: AdaptationConfig, training: dict, check: dict | None) -> dict:
    bundled = read_manifest(MODELS_DIR)
    files = {}
    for name in learned.matcher_files(learned.LIGHTERGLUE_DIR, learned.XFeatBackend.matcher_layers):
        entry = dict(bundled.get("files", {}).get(name, {"backend": "xfeat"}))
        path = out_dir / name
        entry.update(bytes=path.stat().st_size, sha256=file_sha256(path))
        files[name] = entry
    data = training.get("training_data") or {}
    sides = [(learned.XFEAT_FILE, BRANCH_WEIGHTS, "camera and map images")]
    if (out_dir / learned.XFEAT_MAP_FILE).is_file():
        sides = [
            (learned.XFEAT_FILE, BRANCH_WEIGHTS, "camera images"),
            (learned.XFEAT_MAP_FILE, MAP_BRANCH_WEIGHTS, "map images"),
        ]
    for name, weights, describes in sides:
        path = out_dir / name
        files[name] = {
            "backend": "xfeat",
            "model": f"XFeat, descriptors adapted by lidar-reloc train-features ({describes})",
            "training_data": data,
            "licence": data.get("licence", "trained on the operator's map"),
            "bytes": path.stat().st_size,
            "sha256": file_sha256(path),
            "shipped": False,
            "base_sha256": file_sha256(MODELS_DIR / learned.XFEAT_FILE),
            "inputs": tool.EXTRACTOR_IO[0],
            "outputs": tool.EXTRACTOR_IO[1],
            "weights": weights,
            "weights_sha256": file_sha256(out_dir / weights),
        }
    xfeat = dict(bundled.get("backends", {}).get("xfeat", {}))
    xfeat.update(
        files=sorted(files),
        bytes=sum(e["bytes"] for e in files.values()),
        parity=check,
        adaptation={"config": dataclasses.asdict(config), "training": training},
    )
    xfeat.pop("fixture", None)
    return {"format": 1, "exporter": bundled.get("exporter"), "files": files, "backends": {"xfeat": xfeat}}


def export_adapted(
    model: AdaptedXFeat, out_dir: Path, config: AdaptationConfig, training: dict, log: Log = print
) -> dict:
    """Write the adapted model folder and check it; raises ModelError when the check fails."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if out_dir.resolve() == MODELS_DIR.resolve():
        raise ModelError("refusing to overwrite the bundled model folder", source=str(out_dir))
    torch.save(model.branch.state_dict(), out_dir / BRANCH_WEIGHTS)
    _export_extractor(model, out_dir / learned.XFEAT_FILE)
    for stale in (MAP_BRANCH_WEIGHTS, learned.XFEAT_MAP_FILE):
        (out_dir / stale).unlink(missing_ok=True)
    if model.map_branch is not None:
        torch.save(model.map_branch.state_dict(), out_dir / MAP_BRANCH_WEIGHTS)
        _export_extractor(model, out_dir / learned.XFEAT_MAP_FILE, side="map")
    for name in learned.matcher_files(learned.LIGHTERGLUE_DIR, learned.XFeatBackend.matcher_layers):
        (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(MODELS_DIR / name, out_dir / name)
    (out_dir / MANIFEST_NAME).write_text(
        json.dumps(_manifest(out_dir, config, training, None), indent=2) + "\n"
    )
    check = check_adapted(model, out_dir)
    (out_dir / MANIFEST_NAME).write_text(
        json.dumps(_manifest(out_dir, config, training, check), indent=2, default=str) + "\n"
    )
    log("  check " + json.dumps(check))
    if not check["passed"]:
        raise ModelError(
            "the exported extractor does not reproduce the bundled keypoints or the PyTorch "
            "descriptors (see the check line above)",
            source=str(out_dir),
        )
    log(f"  wrote {out_dir}")
    return check
