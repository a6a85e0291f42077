"""The one override path of the method's settings: typed, named errors, nothing half applied."""

from __future__ import annotations

import pytest

from app.config import (
    ConfigOverrideError,
    LocalizationConfig,
    ProjectionConfig,
    RetrievalConfig,
    override_config,
    parse_assignments,
    section_from_assignments,
)
from app.evaluation import EvaluationOptions, evaluate_kitti


def test_overrides_are_validated_against_the_field_types():
    config = override_config(
        LocalizationConfig(), {"min_inliers": 30, "rival_distance_m": None}, "localization"
    )
    assert config.min_inliers == 30 and config.rival_distance_m is None
    assert config.min_inlier_ratio == LocalizationConfig().min_inlier_ratio
    assert override_config(RetrievalConfig(), {"window_elevation_deg": [-10, 12]}).window_elevation_deg == (
        -10,
        12,
    )
    with pytest.raises(ConfigOverrideError, match=r"localization: unknown setting\(s\) \['bogus'\]"):
        override_config(LocalizationConfig(), {"bogus": 1}, "localization")
    with pytest.raises(
        ConfigOverrideError, match="localization.min_inliers: Input should be a valid integer"
    ):
        override_config(LocalizationConfig(), {"min_inliers": "many"}, "localization")


def test_assignments_parse_json_values_per_section():
    parsed = parse_assignments(
        [
            "localization.min_inliers=30",
            "localization.solver=opencv_magsac",
            "retrieval.top_k=20",
            "localization.rival_distance_m=null",
        ]
    )
    assert parsed == {
        "localization": {"min_inliers": 30, "solver": "opencv_magsac", "rival_distance_m": None},
        "retrieval": {"top_k": 20},
    }
    for bad in ("min_inliers=3", "localization.min_inliers", ".x=1", "localization.=1"):
        with pytest.raises(ConfigOverrideError, match="section.field=value"):
            parse_assignments([bad])


def test_one_section_scripts_take_its_assignments_and_refuse_the_rest():
    config = section_from_assignments(ProjectionConfig(), "projection", ["projection.depth_edge_weight=0.6"])
    assert config.depth_edge_weight == 0.6 and config.radius_m == ProjectionConfig().radius_m
    assert section_from_assignments(ProjectionConfig(), "projection", []) == ProjectionConfig()
    with pytest.raises(ConfigOverrideError, match=r"only projection.FIELD=VALUE .* \['localization'\]"):
        section_from_assignments(ProjectionConfig(), "projection", ["localization.min_inliers=3"])
    with pytest.raises(ConfigOverrideError, match=r"projection.depth_edge_weight: .*got 2"):
        section_from_assignments(ProjectionConfig(), "projection", ["projection.depth_edge_weight=2"])


def test_evaluate_refuses_a_bad_override_before_any_work(tmp_path):
    for overrides, message in ((("foo.x=1",), "unknown section"), (("localization.bogus=1",), "bogus")):
        with pytest.raises(ConfigOverrideError, match=message):
            evaluate_kitti(tmp_path / "absent", EvaluationOptions(overrides=overrides))


def test_presets_are_overrides_over_the_defaults_and_sets_go_on_top():
    from app.config import PRESETS, MethodConfig, resolve_config

    assert resolve_config() == MethodConfig() == resolve_config("default")
    fast = resolve_config("adapted-fast")
    assert fast.localization.min_match_score == 0.3
    assert fast.retrieval == MethodConfig().retrieval  # nothing else moves
    full = resolve_config(
        "full-matching",
        parse_assignments(
            [
                "localization.min_inliers=30",
                "projection.face_px=320",
                "retrieval.top_k=20",
                "map.backend=sift",
            ]
        ),
    )
    assert full.localization.early_exit_inliers is None and full.localization.min_inliers == 30
    assert (full.projection.face_px, full.map.projection.face_px, full.retrieval.top_k) == (320, 320, 20)
    assert full.map.backend == "sift"
    for name in PRESETS:  # every preset is valid as it stands
        resolve_config(name)
    with pytest.raises(ConfigOverrideError, match=r"preset: unknown preset 'fastest' \(known: \['default'"):
        resolve_config("fastest")


@pytest.mark.parametrize(
    ("assignment", "words"),
    [
        ("localization.cluster_min_samples=0", "localization.cluster_min_samples: must be >= 1, got 0"),
        ("projection.face_px=8", "projection.face_px: must lie in [32, 4096], got 8"),
        ("map.backend=superpoint", "map.backend: 'superpoint' is not one of"),
        ("localization.solver=bogus", "localization.solver: 'bogus' is not one of"),
        ("localization.min_match_score=NaN", "localization.min_match_score: must be a finite number"),
        ("render.rounds=3", "unknown section(s) ['render']"),
    ],
)
def test_every_section_is_range_checked_on_the_one_path(assignment, words):
    from app.config import resolve_config

    with pytest.raises(ConfigOverrideError) as error:
        resolve_config(None, parse_assignments([assignment]))
    assert words in str(error.value)


def test_a_map_params_preset_decides_its_settings_and_keys_name_what_the_caller_sent():
    from app.config import MapParamsError, config_from_params

    config = config_from_params(
        {"preset": "adapted-fast", "face_px": 320, "localization": {"min_inliers": 30}}
    )
    assert config.localization.min_match_score == 0.3 and config.localization.min_inliers == 30
    assert config.projection.face_px == 320
    with pytest.raises(MapParamsError, match="params.preset: unknown preset 'quick'"):
        config_from_params({"preset": "quick"})
    with pytest.raises(MapParamsError, match="params.preset: expected a preset name"):
        config_from_params({"preset": 3})
    with pytest.raises(MapParamsError, match=r"params.face_px: must lie in \[32, 4096\]"):
        config_from_params({"face_px": 8})


def test_a_maps_params_switch_on_retrieval_verification_and_refuse_a_negative_count():
    from app.config import config_from_params

    map_config = config_from_params({"retrieval": {"verify_candidates": 50}}).map
    assert map_config.retrieval.verify_candidates == 50
    assert config_from_params({}).map.retrieval.verify_candidates == 0  # off by default
    with pytest.raises(ConfigOverrideError, match="verify_candidates"):
        config_from_params({"retrieval": {"verify_candidates": -1}})
