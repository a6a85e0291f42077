"""The calibrated acceptance gate: fitting on labelled answers, its file, and its use in the fine stage."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pose_scenes import street_database
from test_relocalizer import CAMERA

from app.errors import ModelError
from app.features.classical import OpenCVBackend
from app.geometry import make_pose, pose_error
from app.localization.gate import GATE_FILE, GateModel, fit_gate, load_gate, roc_points
from app.localization.pipeline import Relocalizer
from app.localization.views import level_camera_pose
from app.types import Reason


def _answers(seed: int = 0):
    """Right answers have more inliers at higher ratios than wrong ones, with overlap (as measured)."""
    rng = np.random.default_rng(seed)
    right_inliers = rng.integers(30, 250, 200)
    wrong_inliers = rng.integers(5, 60, 300)
    inliers = np.concatenate([right_inliers, wrong_inliers])
    correspondences = inliers * rng.uniform(3, 15, inliers.size)
    ratio = inliers / correspondences
    right = np.concatenate([np.ones(200, bool), np.zeros(300, bool)])
    return inliers, ratio, correspondences, right


def test_fitted_gate_lets_through_at_most_the_allowed_share_of_wrong_answers():
    inliers, ratio, correspondences, right = _answers()
    gate = fit_gate(
        inliers, ratio, correspondences, right, max_false_accept=0.01, calibration={"streets": ["x"]}
    )
    confidence = np.array(
        [gate.confidence(i, r, c) for i, r, c in zip(inliers, ratio, correspondences, strict=True)]
    )
    accepted = confidence >= gate.threshold
    assert (accepted & ~right).sum() <= 0.01 * (~right).sum()
    assert (accepted & right).mean() > 0 and gate.calibration["true_accept_rate"] == pytest.approx(
        (accepted & right).sum() / right.sum(), abs=1e-4
    )
    assert gate.confidence(200, 0.3, 600) > gate.confidence(10, 0.02, 500)
    assert gate.calibration["streets"] == ["x"] and gate.calibration["n_wrong"] == 300
    with pytest.raises(ModelError, match="both right and wrong"):
        fit_gate(inliers[:10], ratio[:10], correspondences[:10], np.ones(10, bool))


def test_roc_points_count_accepts_at_each_threshold():
    points = roc_points(np.array([0.9, 0.8, 0.3, 0.2]), np.array([True, False, True, False]))
    assert [p["threshold"] for p in points] == [0.9, 0.8, 0.3, 0.2]
    assert [(p["tar"], p["far"]) for p in points] == [(0.5, 0.0), (0.5, 0.5), (1.0, 0.5), (1.0, 1.0)]


def test_gate_file_round_trip_and_refusals(tmp_path):
    assert load_gate(tmp_path) is None and load_gate(None) is None
    gate = GateModel((1.0, 2.0, -0.5), -3.0, 0.8, {"n_right": 5})
    gate.save(tmp_path / GATE_FILE)
    assert load_gate(tmp_path) == gate
    (tmp_path / GATE_FILE).write_text('{"coefficients": [1, 2], "intercept": 0, "threshold": 0.5}')
    with pytest.raises(ModelError, match="3 coefficients"):
        load_gate(tmp_path)
    (tmp_path / GATE_FILE).write_text("{")
    with pytest.raises(ModelError, match="unreadable"):
        load_gate(tmp_path)


@pytest.fixture(scope="module")
def street_db(tmp_path_factory):
    return street_database(tmp_path_factory.mktemp("db") / "street")


def test_the_fine_stage_decides_by_the_gate_where_the_model_has_one(street_db):
    T_true = level_camera_pose(make_pose(np.eye(3), [1.0, 0.5, 1.6]), np.array([1.0, 0.1, 0.0]))
    image = street_db.projector().render_perspective(T_true, CAMERA).image
    relocalizer = Relocalizer(street_db, OpenCVBackend("sift"))
    assert relocalizer.gate is None  # SIFT has no model folder
    plain = relocalizer.relocalize(image, CAMERA)
    assert plain.localized and plain.confidence is None
    # A gate that trusts inliers: the render's evidence clears it, and the confidence is reported.
    relocalizer.gate = GateModel((2.0, 0.0, 0.0), -2.0 * np.log1p(20), 0.5)
    gated = relocalizer.relocalize(image, CAMERA)
    assert gated.localized and gated.confidence > 0.5
    assert pose_error(gated.T_map_camera, T_true)[0] < 0.1
    # A threshold above that confidence refuses the same pose as low_confidence, with its confidence.
    relocalizer.gate = replace(relocalizer.gate, threshold=min(1.0, gated.confidence + 1e-6))
    refused = relocalizer.relocalize(image, CAMERA)
    assert refused.reason is Reason.low_confidence and refused.T_map_camera is None
    assert refused.confidence == pytest.approx(gated.confidence)
    # gate "thresholds" ignores the calibration and applies min_inliers / min_inlier_ratio.
    relocalizer.config = replace(relocalizer.config, gate="thresholds")
    assert relocalizer.relocalize(image, CAMERA).localized


def test_the_answer_carries_the_confidence_and_the_reason():
    from app.api.models import RelocalizeResponse
    from app.types import RelocalizationResult, Status

    refused = RelocalizationResult(
        Status.not_localized,
        Reason.low_confidence,
        inliers=40,
        n_correspondences=400,
        inlier_ratio=0.1,
        confidence=0.31,
    )
    answer = RelocalizeResponse.from_result("m", refused, {})
    assert (
        answer.reason == "low_confidence" and answer.confidence == pytest.approx(0.31) and answer.pose is None
    )
    assert (
        RelocalizeResponse.from_result("m", RelocalizationResult(Status.not_localized), {}).confidence is None
    )
