"""Per-model acceptance gate (gate.json): P(pose within 3 m / 5 deg | PnP evidence) and its threshold."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from app.config import CHOICES
from app.errors import ModelError

GATE_FILE = "gate.json"
GATE_MODES = CHOICES["localization"]["gate"]
FEATURES = ("log1p_inliers", "inlier_ratio", "log1p_correspondences")


def gate_features(inliers: ArrayLike, inlier_ratio: ArrayLike, correspondences: ArrayLike) -> np.ndarray:
    """(N, 3) evidence of N PnP results, in FEATURES order."""
    return np.column_stack(
        [
            np.log1p(np.asarray(inliers, np.float64)),
            np.asarray(inlier_ratio, np.float64),
            np.log1p(np.asarray(correspondences, np.float64)),
        ]
    )


@dataclass(frozen=True)
class GateModel:
    """Logistic confidence over gate_features, the threshold a pose needs, and what it was fitted on."""

    coefficients: tuple[float, ...]
    intercept: float
    threshold: float
    calibration: dict = field(default_factory=dict)

    def confidence(self, inliers: int, inlier_ratio: float, correspondences: int) -> float:
        x = gate_features([inliers], [inlier_ratio], [correspondences])[0]
        return float(1.0 / (1.0 + np.exp(-(x @ np.asarray(self.coefficients) + self.intercept))))

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(json.dumps(asdict(self), indent=2) + "\n")
        return path


def load_gate(model_dir: str | Path | None) -> GateModel | None:
    if model_dir is None or not (Path(model_dir) / GATE_FILE).is_file():
        return None
    path = Path(model_dir) / GATE_FILE
    try:
        data = json.loads(path.read_text())
        gate = GateModel(
            tuple(float(c) for c in data["coefficients"]),
            float(data["intercept"]),
            float(data["threshold"]),
            dict(data.get("calibration", {})),
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ModelError(f"unreadable gate calibration: {exc}", source=str(path)) from None
    if len(gate.coefficients) != len(FEATURES) or not 0.0 <= gate.threshold <= 1.0:
        raise ModelError(
            f"gate calibration needs {len(FEATURES)} coefficients and a threshold in [0, 1]", source=str(path)
        )
    return gate


def roc_points(confidence: np.ndarray, right: np.ndarray) -> list[dict]:
    """(threshold, true-accept rate, false-accept rate) at every distinct confidence, highest first."""
    confidence, right = np.asarray(confidence, np.float64), np.asarray(right, bool)
    n_right, n_wrong = max(int(right.sum()), 1), max(int((~right).sum()), 1)
    points = []
    for t in np.unique(confidence)[::-1]:
        accepted = confidence >= t
        points.append(
            {
                "threshold": round(float(t), 6),
                "tar": round(float((accepted & right).sum() / n_right), 4),
                "far": round(float((accepted & ~right).sum() / n_wrong), 4),
            }
        )
    return points


def fit_gate(
    inliers: np.ndarray,
    inlier_ratio: np.ndarray,
    correspondences: np.ndarray,
    right: np.ndarray,
    max_false_accept: float = 0.01,
    calibration: dict | None = None,
) -> GateModel:
    """Balanced logistic regression of right vs wrong, then the lowest threshold within max_false_accept."""
    from sklearn.linear_model import LogisticRegression

    right = np.asarray(right, bool)
    if right.all() or not right.any():
        raise ModelError("calibrating the gate needs both right and wrong answers", source="calibrate-gate")
    x = gate_features(inliers, inlier_ratio, correspondences)
    regression = LogisticRegression(class_weight="balanced", max_iter=1000).fit(x, right)
    coefficients, intercept = tuple(float(c) for c in regression.coef_[0]), float(regression.intercept_[0])
    confidence = 1.0 / (1.0 + np.exp(-(x @ np.asarray(coefficients) + intercept)))
    roc = roc_points(confidence, right)
    allowed = [p for p in roc if p["far"] <= max_false_accept]
    threshold = min(p["threshold"] for p in allowed) if allowed else 1.0
    chosen = next((p for p in roc if p["threshold"] == threshold), {"tar": 0.0, "far": 0.0})
    summary = {
        **(calibration or {}),
        "n_right": int(right.sum()),
        "n_wrong": int((~right).sum()),
        "max_false_accept": max_false_accept,
        "true_accept_rate": chosen["tar"],
        "false_accept_rate": chosen["far"],
        "features": list(FEATURES),
        "roc": roc,
    }
    return GateModel(coefficients, intercept, float(threshold), summary)
