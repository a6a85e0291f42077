"""The one override path of the method's settings: typed, named errors, nothing half applied."""

from __future__ import annotations

import pytest

from app.config import (
    ConfigOverrideError,
    LocalizationConfig,
    RetrievalConfig,
    override_config,
    parse_assignments,
)
from app.evaluation import EvaluationOptions, evaluate_kitti


def test_overrides_are_validated_against_the_field_types():
    config = override_config(LocalizationConfig(), {"min_inliers": 30, "rival_distance_m": None}, "localization")
    assert config.min_inliers == 30 and config.rival_distance_m is None
    assert config.min_inlier_ratio == LocalizationConfig().min_inlier_ratio
    assert override_config(RetrievalConfig(), {"window_elevation_deg": [-10, 12]}).window_elevation_deg == (-10, 12)
    with pytest.raises(ConfigOverrideError, match=r"localization: unknown setting\(s\) \['bogus'\]"):
        override_config(LocalizationConfig(), {"bogus": 1}, "localization")
    with pytest.raises(ConfigOverrideError, match="localization.min_inliers: Input should be a valid integer"):
        override_config(LocalizationConfig(), {"min_inliers": "many"}, "localization")


def test_assignments_parse_json_values_per_section():
    parsed = parse_assignments(["localization.min_inliers=30", "localization.solver=opencv_magsac",
                                "retrieval.top_k=20", "localization.rival_distance_m=null"])
    assert parsed == {"localization": {"min_inliers": 30, "solver": "opencv_magsac", "rival_distance_m": None},
                      "retrieval": {"top_k": 20}}
    for bad in ("min_inliers=3", "localization.min_inliers", ".x=1", "localization.=1"):
        with pytest.raises(ConfigOverrideError, match="section.field=value"):
            parse_assignments([bad])


def test_evaluate_refuses_a_bad_override_before_any_work(tmp_path):
    for overrides, message in ((("foo.x=1",), "unknown section"), (("localization.bogus=1",), "bogus")):
        with pytest.raises(ConfigOverrideError, match=message):
            evaluate_kitti(tmp_path / "absent", EvaluationOptions(overrides=overrides))
