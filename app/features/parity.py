"""ONNX vs PyTorch result comparison and parity fixtures; keypoints compare as sets (TopK reorders them)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from app.errors import ModelError
from app.features.base import Features


@dataclass(frozen=True)
class FeatureParity:
    n_reference: int
    n_candidate: int
    same_keypoints: bool
    max_keypoint_diff_px: float
    max_descriptor_diff: float
    max_score_diff: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def pair_keypoints(reference: np.ndarray, candidate: np.ndarray, tol_px: float) -> np.ndarray | None:
    """Index into ``reference`` per candidate keypoint, or None unless the sets match within ``tol_px``."""
    if reference.shape != candidate.shape:
        return None
    if len(reference) == 0:
        return np.zeros((0,), np.int64)
    distance, index = cKDTree(reference, balanced_tree=False).query(candidate, k=1)
    if np.max(distance) > tol_px or len(np.unique(index)) != len(index):
        return None
    return index.astype(np.int64)


def compare_features(reference: Features, candidate: Features, tol_px: float) -> FeatureParity:
    index = pair_keypoints(reference.keypoints, candidate.keypoints, tol_px)
    if index is None:
        return FeatureParity(len(reference), len(candidate), False, float("inf"), float("inf"), float("inf"))
    ref = reference.subset(index)
    kp = float(np.max(np.abs(ref.keypoints - candidate.keypoints), initial=0.0))
    de = float(np.max(np.abs(ref.descriptors - candidate.descriptors), initial=0.0))
    sc = float(np.max(np.abs(ref.scores - candidate.scores), initial=0.0))
    return FeatureParity(len(reference), len(candidate), True, kp, de, sc)


def same_matches(reference_pairs: np.ndarray, candidate_pairs: np.ndarray) -> bool:
    a = {tuple(p) for p in np.asarray(reference_pairs).reshape(-1, 2).tolist()}
    b = {tuple(p) for p in np.asarray(candidate_pairs).reshape(-1, 2).tolist()}
    return len(a) == len(reference_pairs) and a == b


def fixture_path(model_dir: Path, backend: str) -> Path:
    return Path(model_dir) / f"{backend}_parity.npz"


def save_fixture(path: Path, **arrays: np.ndarray) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]  # numpy stub: **arrays vs allow_pickle
    tmp.replace(path)


def load_fixture(path: Path) -> dict[str, np.ndarray]:
    if not Path(path).is_file():
        raise ModelError(
            "parity fixture is missing; it is written by `lidar-reloc models export`", source=str(path)
        )
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def fixture_features(fixture: dict[str, np.ndarray], which: int) -> Features:
    return Features(fixture[f"keypoints{which}"], fixture[f"scores{which}"], fixture[f"descriptors{which}"])
