"""Model choices and folders: "general" / "bundled" / a path, and a folder that ships only its extractor."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from app.checksums import file_sha256
from app.features import GENERAL_MODEL_DIR, get_backend, resolve_model_dir
from app.features.runtime import MODELS_DIR
from app.features.testimage import textured_image


def test_model_choices_resolve_to_folders(tmp_path):
    assert resolve_model_dir(None) is None and resolve_model_dir("bundled") is None
    assert resolve_model_dir("general") == GENERAL_MODEL_DIR
    assert resolve_model_dir(str(tmp_path)) == Path(tmp_path)


def test_a_folder_without_its_own_matcher_is_matched_by_the_bundled_lighterglue(tmp_path):
    """An extractor-only folder (what the general model ships) loads, checks its extractor against its
    manifest, and matches with the bundled LighterGlue: same features and matches as the bundled model when
    the extractor is the bundled one."""
    shutil.copyfile(MODELS_DIR / "xfeat.onnx", tmp_path / "xfeat.onnx")
    manifest = {
        "format": 1,
        "files": {"xfeat.onnx": {"backend": "xfeat", "sha256": file_sha256(tmp_path / "xfeat.onnx")}},
    }
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    folder, bundled = get_backend("xfeat", model_dir=tmp_path), get_backend("xfeat")
    assert folder is not bundled
    image = textured_image(320, 240, seed=5)
    a, b = folder.extract(image, 512), bundled.extract(image, 512)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)
    shifted = np.roll(image, 7, axis=1)
    pairs_a, _ = folder.match(a, (320, 240), folder.extract(shifted, 512), (320, 240))
    pairs_b, _ = bundled.match(b, (320, 240), bundled.extract(shifted, 512), (320, 240))
    np.testing.assert_array_equal(pairs_a, pairs_b)
    assert len(pairs_a) > 50


def test_the_shipped_general_model_is_trained_on_generated_towns_and_keeps_the_keypoints():
    from app.features.runtime import read_manifest

    manifest = read_manifest(GENERAL_MODEL_DIR)
    entry = manifest["files"]["xfeat.onnx"]
    data = entry["training_data"]
    assert entry["shipped"] and data["shippable"] and data["kitti"] == [] and data["synthetic_towns"]["seeds"]
    assert "CC BY-NC" not in entry["licence"]
    assert manifest["backends"]["xfeat"]["parity"]["passed"]
    image = textured_image(320, 240, seed=9)
    general, bundled = get_backend("xfeat", model_dir=GENERAL_MODEL_DIR), get_backend("xfeat")
    a, b = general.extract(image, 512), bundled.extract(image, 512)
    np.testing.assert_array_equal(a.keypoints, b.keypoints)  # detection is the bundled network's
    assert np.mean(np.sum(a.descriptors * b.descriptors, axis=1)) < 0.99  # the descriptors are its own


def test_packaging_refuses_models_that_may_not_ship(tmp_path):
    import pytest

    from app.errors import ModelError
    from app.features.general import package_general_model

    source = tmp_path / "kitti_model"
    source.mkdir()
    for name in ("xfeat.onnx", "adapted_branch.pt"):
        shutil.copyfile(GENERAL_MODEL_DIR / name, source / name)
    manifest = json.loads((GENERAL_MODEL_DIR / "manifest.json").read_text())
    entry = manifest["files"]["xfeat.onnx"]
    entry["training_data"] = {
        **entry["training_data"],
        "kitti": [{"sequence": "kitti-odom04"}],
        "shippable": False,
    }
    (source / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelError, match="may not ship"):
        package_general_model(source, tmp_path / "out")
    (source / "adapted_branch.pt").unlink()
    with pytest.raises(ModelError, match="not a train-features model folder"):
        package_general_model(source, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def _two_sided_folder(folder: Path) -> Path:
    """A model folder whose camera side is the bundled extractor and whose map side is the general one."""
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(MODELS_DIR / "xfeat.onnx", folder / "xfeat.onnx")
    shutil.copyfile(GENERAL_MODEL_DIR / "xfeat.onnx", folder / "xfeat_map.onnx")
    files = {
        name: {"backend": "xfeat", "sha256": file_sha256(folder / name)}
        for name in ("xfeat.onnx", "xfeat_map.onnx")
    }
    (folder / "manifest.json").write_text(json.dumps({"format": 1, "files": files}))
    return folder


def test_a_map_side_extractor_describes_map_images_and_only_them(tmp_path):
    """An asymmetric folder: extract() runs its camera extractor, extract_map() its map extractor; the
    keypoints stay the bundled detector's on both sides; folders without one use one extractor for both."""
    folder = get_backend("xfeat", model_dir=_two_sided_folder(tmp_path / "two"))
    bundled, general = get_backend("xfeat"), get_backend("xfeat", model_dir=GENERAL_MODEL_DIR)
    assert folder.has_map_extractor and not bundled.has_map_extractor and not general.has_map_extractor
    image = textured_image(320, 240, seed=4)
    query_side, map_side = folder.extract(image, 512), folder.extract_map(image, 512)
    np.testing.assert_array_equal(query_side.descriptors, bundled.extract(image, 512).descriptors)
    np.testing.assert_array_equal(map_side.descriptors, general.extract(image, 512).descriptors)
    np.testing.assert_array_equal(query_side.keypoints, map_side.keypoints)
    assert np.mean(np.sum(query_side.descriptors * map_side.descriptors, axis=1)) < 0.99
    np.testing.assert_array_equal(
        bundled.extract_map(image, 512).descriptors, bundled.extract(image, 512).descriptors
    )


def test_an_altered_map_side_extractor_is_refused(tmp_path):
    import pytest

    from app.errors import ModelError
    from app.features.learned import XFeatBackend

    folder = _two_sided_folder(tmp_path / "two")
    with open(folder / "xfeat_map.onnx", "ab") as handle:
        handle.write(b"\0")
    with pytest.raises(ModelError, match="sha256"):
        XFeatBackend(model_dir=folder)


def test_packaging_keeps_the_map_side_of_an_asymmetric_model(tmp_path):
    from app.features.general import package_general_model
    from app.features.runtime import read_manifest

    source = _two_sided_folder(tmp_path / "source")
    for name in ("adapted_branch.pt", "adapted_map_branch.pt"):
        shutil.copyfile(GENERAL_MODEL_DIR / "adapted_branch.pt", source / name)
    general = read_manifest(GENERAL_MODEL_DIR)
    manifest = read_manifest(source)
    for name in ("xfeat.onnx", "xfeat_map.onnx"):
        manifest["files"][name].update(training_data=general["files"]["xfeat.onnx"]["training_data"])
    manifest["backends"] = general["backends"]
    (source / "manifest.json").write_text(json.dumps(manifest))
    packaged = package_general_model(source, tmp_path / "out")
    assert sorted(packaged["files"]) == ["xfeat.onnx", "xfeat_map.onnx"]
    assert (tmp_path / "out" / "adapted_map_branch.pt").is_file()
    backend = get_backend("xfeat", model_dir=tmp_path / "out")
    assert backend.has_map_extractor
