"""Evaluation metrics on constructed records, the prior perturbation, the report files, a KITTI smoke run."""

import json
from pathlib import Path

import numpy as np
import pytest

from app.config import ConfigOverrideError
from app.evaluation import (
    EvaluationOptions,
    QueryRecord,
    ScoredAnswer,
    TopCandidate,
    evaluate_kitti,
    first_correct_rank,
    format_table,
    method_config,
    perturbed_prior,
    summarize,
    up_direction,
    write_report,
)
from app.types import Candidate

KITTI = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti-odom04"


def record(frame, rank, t, r, status="localized", latency=100.0, mode="global"):
    answer = ScoredAnswer(
        status=status,
        mode=mode,
        reason=None if status == "localized" else "too_few_inliers",
        inliers=30,
        n_correspondences=60,
        t_err_m=t,
        r_err_deg=r,
        est_position=None if t is None else [float(frame) + t, 0.0, 0.0],
    )
    return QueryRecord(
        frame=frame,
        gt_position=[float(frame), 0.0, 0.0],
        prior_position=None,
        first_correct_rank=rank,
        answer=answer,
        latency_ms=latency,
    )


RECORDS = [
    record(0, 1, 0.2, 0.5, latency=100),  # inside every threshold
    record(1, 3, 0.8, 2.0, latency=200),  # 1 m / 3 deg and 3 m / 5 deg
    record(2, 12, 2.5, 4.0, latency=300),  # 3 m / 5 deg only
    record(3, None, 10.0, 1.0, latency=400),  # localized far away
    record(4, 40, None, None, status="not_localized", latency=500),
]


def test_metrics_follow_their_definitions():
    m = summarize(RECORDS, retrieval_only=False)
    assert m["n_queries"] == 5 and m["n_localized"] == 4
    assert m["recall_at_k"] == {"1": 0.2, "5": 0.4, "10": 0.4, "30": 0.6, "50": 0.8}
    assert m["rr"] == {"0.5m_1deg": 0.2, "1m_3deg": 0.4, "3m_5deg": 0.6}
    inside = np.array([0.2, 0.8, 2.5])
    assert m["n_inside_3m_5deg"] == 3
    assert m["rmse_m"] == pytest.approx(np.sqrt(np.mean(inside**2)))
    assert m["mse_m2"] == pytest.approx(np.mean(inside**2))
    assert m["mae_m"] == pytest.approx(inside.mean())
    assert m["max_m"] == pytest.approx(2.5)
    assert m["latency_ms"] == {"p50": 300.0, "p95": pytest.approx(480.0)}
    assert "rr" not in summarize(RECORDS, retrieval_only=True)


def test_no_query_inside_the_gate_gives_no_error_statistics():
    m = summarize([record(0, None, 9.0, 1.0)], retrieval_only=False)
    assert m["rmse_m"] is None and m["max_m"] is None and m["rr"]["3m_5deg"] == 0.0


def test_prior_offsets_stay_in_the_horizontal_disc():
    up = up_direction(np.stack([np.eye(4)] * 3) @ np.diag([1.0, -1.0, -1.0, 1.0]))  # z axis flipped
    np.testing.assert_allclose(up, [0, 0, -1.0])
    rng = np.random.default_rng(0)
    truth = np.array([5.0, 2.0, 1.0])
    offsets = np.stack([perturbed_prior(truth, 10.0, up, rng).position - truth for _ in range(500)])
    distance = np.linalg.norm(offsets, axis=1)
    assert distance.max() <= 10.0 and distance.mean() > 5.0  # uniform in area: mean 2/3 R
    np.testing.assert_allclose(offsets @ up, 0.0, atol=1e-9)
    assert perturbed_prior(truth, 10.0, up, rng).radius_m == 10.0


def test_first_correct_rank_uses_five_metres():
    ranked = [Candidate(i, 1.0, np.array([x, 0.0, 0.0])) for i, x in enumerate([20.0, 5.5, 4.9, 0.0])]
    assert first_correct_rank(ranked, np.zeros(3)) == 3
    assert first_correct_rank(ranked[:2], np.zeros(3)) is None


def test_report_files_and_table(tmp_path):
    report = summarize(RECORDS, retrieval_only=False)
    report["settings"] = {
        "sequence": "constructed",
        "options": {**EvaluationOptions().__dict__, "cache_dir": None},
        "backend": "sift",
        "map_database": {"n_panoramas": 5},
    }
    report["map_positions"] = [[float(i), 0.0, 0.0] for i in range(5)]
    report["up"] = [0.0, 0.0, 1.0]
    report["queries"] = [r.to_dict() for r in RECORDS]
    table = format_table(report)
    assert "0.200" in table and "1m_3deg: 0.400" in table and "too_few_inliers" in table
    json_path, png_path = write_report(report, tmp_path / "out" / "eval.json")
    assert json.loads(json_path.read_text())["rr"]["3m_5deg"] == 0.6
    assert png_path == tmp_path / "out" / "eval.png" and png_path.read_bytes()[:4] == b"\x89PNG"
    # Retrieval-only reports plot the top-1 panoramas instead of estimates.
    retrieval = {
        **summarize(RECORDS, retrieval_only=True),
        **{k: report[k] for k in ("settings", "map_positions", "up")},
    }
    retrieval["queries"] = [{**r, "top1_position": r["gt_position"]} for r in report["queries"]]
    assert "RR" not in format_table(retrieval)
    _, png = write_report(retrieval, tmp_path / "retrieval.json")
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_records_keep_the_reports_keys_and_order():
    """QueryRecord.to_dict: the per-query JSON object reports have always had (retrieval-only, full, demo)."""
    top1 = TopCandidate(7, [1.0, 2.0, 3.0], 0.5)
    retrieval_only = QueryRecord(3, [1.0, 2.0, 3.5], None, 1, top1=top1)
    assert list(retrieval_only.to_dict()) == [
        "frame",
        "gt_position",
        "prior_position",
        "first_correct_rank",
        "top1_panorama",
        "top1_position",
        "top1_distance_m",
    ]
    answer_keys = [
        "status",
        "mode",
        "reason",
        "inliers",
        "n_correspondences",
        "inlier_ratio",
        "confidence",
        "reprojection_error_px",
        "candidates",
        "timings_ms",
        "t_err_m",
        "r_err_deg",
        "est_position",
        "est_orientation_xyzw",
    ]
    full = QueryRecord(3, [1.0, 2.0, 3.5], [0.0, 0.0, 0.0], 1, ScoredAnswer("localized"), 120.0, [3, 1], top1)
    assert list(full.to_dict()) == [
        "frame",
        "gt_position",
        "prior_position",
        "latency_ms",
        "frames",
        *answer_keys,
        "first_correct_rank",
        "top1_panorama",
        "top1_position",
        "top1_distance_m",
    ]
    demo = QueryRecord(0, [0.0, 0.0, 0.0], None, None, ScoredAnswer("not_localized"), 90.0, prior_draws=2)
    assert list(demo.to_dict()) == [
        "frame",
        "gt_position",
        "prior_position",
        "prior_draws",
        "latency_ms",
        *answer_keys,
        "first_correct_rank",
    ]
    assert full.localized and not demo.localized and not retrieval_only.localized
    joint = QueryRecord(3, [1.0, 2.0, 3.5], None, 1, ScoredAnswer("localized", frame_inliers=[90, 0, 40]))
    keys = list(joint.to_dict())
    assert keys[keys.index("est_position") + 2] == "frame_inliers"
    assert joint.to_dict()["frame_inliers"] == [90, 0, 40]


def test_a_preset_is_resolved_with_the_overrides_on_top():
    config = method_config(
        EvaluationOptions(preset="full-matching", overrides=("localization.min_inliers=30",))
    )
    assert config.localization.early_exit_inliers is None and config.localization.min_inliers == 30
    assert method_config(EvaluationOptions()).localization.early_exit_inliers == 150
    fast = method_config(EvaluationOptions(preset="adapted-fast", overrides=("projection.hec=false",)))
    assert fast.localization.min_match_score == 0.3 and fast.map.projection.hec is False


def test_only_map_settings_change_the_map_database():
    """Retrieval and fine-stage settings apply per query (a cached map serves them); the map section and
    projection decide the map, whose windows are sized for the camera unless the run set them."""
    from app.evaluation import map_database_config, retrieval_config
    from app.io.types import PinholeCamera

    camera = PinholeCamera(1226, 370, 707.0912, 707.0912, 601.8873, 183.1104)
    base = map_database_config(method_config(EvaluationOptions()), camera)
    ablation = method_config(
        EvaluationOptions(
            preset="full-matching",
            overrides=(
                "retrieval.descriptor=mean",
                "retrieval.clustering=false",
                "localization.two_stage=false",
            ),
        )
    )
    assert map_database_config(ablation, camera) == base
    assert retrieval_config(ablation, base).descriptor == "mean"
    assert retrieval_config(ablation, base).window_hfov_deg == base.retrieval.window_hfov_deg != 80.0
    sift = method_config(EvaluationOptions(overrides=("map.backend=sift", "projection.hec=false")))
    sift_map = map_database_config(sift, camera)
    assert (sift_map.backend, sift_map.projection.hec) == ("sift", False)
    wide = method_config(EvaluationOptions(overrides=("retrieval.window_hfov_deg=100",)))
    assert retrieval_config(wide, map_database_config(wide, camera)).window_hfov_deg == 100


def test_an_unknown_preset_is_refused_before_any_work(tmp_path):
    from typer.testing import CliRunner

    from app.cli import app as cli

    with pytest.raises(ConfigOverrideError, match="unknown preset 'nope'"):
        evaluate_kitti(tmp_path / "absent", EvaluationOptions(preset="nope"))
    cache = tmp_path / "cache"
    for args in (["--preset", "nope"], ["--set", "projection.hec=maybe"], ["--backend", "sift"]):
        result = CliRunner().invoke(
            cli, ["evaluate", str(tmp_path / "absent"), "--cache-dir", str(cache), *args]
        )
        assert result.exit_code == 2, (args, result.output)
    assert (
        "preset: unknown preset 'nope'"
        in CliRunner().invoke(cli, ["evaluate", str(tmp_path / "absent"), "--preset", "nope"]).output
    )
    assert not cache.exists()


@pytest.fixture(scope="module")
def kitti_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("kitti-cache")  # one small sift map for the runs below


@pytest.mark.skipif(not KITTI.is_dir(), reason="../shared/data/kitti-odom04 is not available")
def test_kitti_retrieval_only_smoke(kitti_cache):
    options = EvaluationOptions(
        map_frames="0:5:2",
        query_frames="1:4:2",
        retrieval_only=True,
        cache_dir=kitti_cache,
        overrides=("map.backend=sift",),
    )
    report = evaluate_kitti(KITTI, options, log=lambda _line: None)
    assert report["n_queries"] == 2 and len(report["queries"]) == 2
    assert all(0.0 <= v <= 1.0 for v in report["recall_at_k"].values())
    assert report["settings"]["map_database"]["n_panoramas"] >= 2
    # A second run reuses the cached map database.
    again = evaluate_kitti(KITTI, options, log=lambda _line: None)
    assert again["settings"]["map_database"]["cached"] is True
    assert again["recall_at_k"] == report["recall_at_k"]


@pytest.mark.skipif(not KITTI.is_dir(), reason="../shared/data/kitti-odom04 is not available")
def test_streamed_frames_join_each_query_with_the_earlier_queries_matches(kitti_cache):
    """--frames-per-query 2 --stream-frames: the first query is a single frame (the same answer as
    without frames); each later one is solved with the query before it, from that query's own matches."""
    base = {"map_frames": "0:7:2", "query_frames": "1:6:2", "cache_dir": kitti_cache, "prior_radius_m": 10.0}
    single = evaluate_kitti(KITTI, EvaluationOptions(**base), log=lambda _line: None)
    streamed = evaluate_kitti(
        KITTI, EvaluationOptions(**base, frames_per_query=2, stream_frames=True), log=lambda _line: None
    )
    # The report counts the map windows each query's matching found extracted by an earlier query.
    cache = single["map_feature_cache"]
    assert cache["capacity"] == 128 and cache["misses"] >= 1
    first, *later = streamed["queries"]
    keys = ("status", "reason", "inliers", "n_correspondences")
    assert [first[k] for k in keys] == [single["queries"][0][k] for k in keys]
    assert [q["frames"] for q in later] == [[3, 1], [5, 3]]
    for joint, alone in zip(later, single["queries"][1:], strict=True):
        # The joint solve holds this frame's own correspondences and the earlier frame's.
        assert joint["n_correspondences"] > alone["n_correspondences"] > 0
    # Later queries' retrieval was fused with the earlier frame's ranking, and scored on its own.
    assert "sequence_rank" not in first and all("sequence_rank" in q for q in later)
    fused = streamed["sequence_recall_at_k"]
    assert fused["n_queries"] == 2
    assert fused["1"] == sum(q["sequence_rank"] == 1 for q in later) / 2
    unfused = evaluate_kitti(
        KITTI,
        EvaluationOptions(
            **base, frames_per_query=2, stream_frames=True, overrides=("retrieval.sequence_support_m=null",)
        ),
        log=lambda _line: None,
    )
    assert "sequence_recall_at_k" not in unfused


@pytest.mark.skipif(not KITTI.is_dir(), reason="../shared/data/kitti-odom04 is not available")
def test_a_runs_preset_and_overrides_reach_the_fine_stage_and_the_report(kitti_cache):
    """--preset full-matching --set ...: the relocalizer is made with the resolved configs, and the report
    records the preset, the overrides and those configs."""
    from app.retrieval.retriever import Retriever
    from app.types import Reason, RelocalizationResult, Status

    seen = {}

    class Unlocalized:
        def __init__(self, db, backend, localization, retrieval):
            seen.update(backend=backend.name, localization=localization, retrieval=retrieval)
            self.retriever = Retriever(db, backend, retrieval)

        def relocalize(self, image, camera, prior):  # noqa: ARG002 (the Relocalizer interface)
            return RelocalizationResult(Status.not_localized, Reason.too_few_inliers)

    overrides = ("map.backend=sift", "retrieval.top_k_prime=3", "localization.min_inliers=30")
    options = EvaluationOptions(
        map_frames="0:5:2",
        query_frames="1:4:2",
        preset="full-matching",
        overrides=overrides,
        cache_dir=kitti_cache,
        prior_radius_m=10.0,
    )
    report = evaluate_kitti(KITTI, options, log=lambda _line: None, make_relocalizer=Unlocalized)
    assert seen["backend"] == "sift" and report["settings"]["backend"] == "sift"
    assert seen["localization"].early_exit_inliers is None and seen["localization"].min_inliers == 30
    assert (
        seen["retrieval"].top_k_prime == 3 and seen["retrieval"].window_hfov_deg != 80.0
    )  # sized for the camera
    settings = report["settings"]
    assert settings["options"]["preset"] == "full-matching" and list(settings["options"]["overrides"]) == [
        *overrides
    ]
    assert (
        settings["localization"]["early_exit_inliers"] is None and settings["retrieval"]["top_k_prime"] == 3
    )
    assert report["n_localized"] == 0 and [q["status"] for q in report["queries"]] == ["not_localized"] * 2
    assert "preset full-matching" in format_table(report)


def test_odometry_noise_is_one_percent_and_half_a_degree_per_ten_metres():
    from scipy.spatial.transform import Rotation

    from app.evaluation import ODOMETRY_NOISE, odometry_with_noise
    from app.geometry import invert_pose, make_pose, rotation_angle_deg

    rng = np.random.default_rng(0)
    ref = make_pose(Rotation.from_rotvec([0, 0, 0.3]).as_matrix(), [1.0, 2.0, 0.0])
    later = make_pose(Rotation.from_rotvec([0, 0, 0.5]).as_matrix(), [9.0, 8.0, 0.2])
    truth = invert_pose(ref) @ later
    distance = float(np.linalg.norm(truth[:3, 3]))
    for _ in range(5):
        noisy = odometry_with_noise(ref, later, rng)
        assert np.linalg.norm(noisy[:3, 3] - truth[:3, 3]) == pytest.approx(ODOMETRY_NOISE[0] * distance)
        assert rotation_angle_deg(noisy[:3, :3], truth[:3, :3]) == pytest.approx(ODOMETRY_NOISE[1] * distance)
    assert np.allclose(odometry_with_noise(ref, ref, rng), np.eye(4))


def test_tracking_guess_is_the_last_answer_moved_by_the_odometry():
    """--track: no guess before a localized answer; then the answer's pose times the noisy relative motion
    (1 % of the 10 m driven: 0.1 m from answer @ true motion), or the answer itself without odometry."""
    from scipy.spatial.transform import Rotation

    from app.evaluation import TRACK_HEADING_TOLERANCE_DEG, TRACK_RADIUS_M, tracking_guess
    from app.geometry import invert_pose, make_pose

    rng = np.random.default_rng(0)
    answer_truth = make_pose(np.eye(3), [0.0, 0.0, 0.0])
    answer = make_pose(Rotation.from_rotvec([0, 0, 0.02]).as_matrix(), [0.3, -0.2, 0.0])  # the answer's error
    truth = make_pose(np.eye(3), [10.0, 0.0, 0.0])
    options = EvaluationOptions(track=True)
    assert tracking_guess(None, truth, options, rng) is None
    assert tracking_guess((answer, answer_truth), truth, EvaluationOptions(), rng) is None
    prior = tracking_guess((answer, answer_truth), truth, options, rng)
    expected = answer @ invert_pose(answer_truth) @ truth
    assert np.linalg.norm(prior.pose[:3, 3] - expected[:3, 3]) == pytest.approx(0.1, abs=1e-6)
    assert np.allclose(prior.position, prior.pose[:3, 3]) and prior.heading_deg is None
    assert (prior.radius_m, prior.heading_tolerance_deg) == (TRACK_RADIUS_M, TRACK_HEADING_TOLERANCE_DEG)
    still = tracking_guess(
        (answer, answer_truth), truth, EvaluationOptions(track=True, track_odometry=False), rng
    )
    assert np.allclose(still.pose, answer)


def test_track_summary_counts_tracked_and_lost_queries():
    from app.evaluation import track_summary

    modes = ["global", "tracking", "tracking", "global", "tracking"]
    records = [
        record(
            r.frame,
            r.first_correct_rank,
            r.answer.t_err_m,
            r.answer.r_err_deg,
            r.answer.status,
            r.latency_ms,
            mode,
        )
        for r, mode in zip(RECORDS, modes, strict=True)
    ]
    summary = track_summary(records)
    tracked = [r for r in records if r.answer.mode == "tracking"]
    localized = sum(r.answer.status == "localized" for r in tracked)
    assert (summary["n_tracked"], summary["n_lost"]) == (localized, len(tracked) - localized)
    assert summary["latency_ms"]["p50"] == float(np.median([r.latency_ms for r in tracked]))
    inside = sum(
        1 for r in tracked if r.answer.t_err_m is not None and r.answer.t_err_m < 1 and r.answer.r_err_deg < 3
    )
    assert summary["rr"]["1m_3deg"] == inside / len(tracked)
    assert track_summary(RECORDS)["n_tracked"] == 0 and track_summary(RECORDS)["latency_ms"]["p50"] is None


def test_cache_line_names_the_folder_and_its_size(tmp_path):
    from app.evaluation import cache_line

    (tmp_path / "mapdb-x").mkdir()
    (tmp_path / "mapdb-x" / "a.npy").write_bytes(b"\0" * (3 << 20))
    (tmp_path / "cloud-y.npz").write_bytes(b"\0" * (1 << 20))
    line = cache_line(tmp_path)
    assert str(tmp_path) in line and "holds 4 MiB" in line
    assert "holds 0 MiB" in cache_line(tmp_path / "absent")


def test_a_track_from_truth_starts_at_the_first_querys_true_pose():
    from types import SimpleNamespace

    from app.evaluation import initial_track, tracking_guess
    from app.geometry import make_pose

    poses = {5: make_pose(np.eye(3), [1.0, 2.0, 3.0]), 7: make_pose(np.eye(3), [3.0, 2.0, 3.0])}
    sequence = SimpleNamespace(T_world_camera=lambda frame, _camera: poses[frame])
    assert initial_track(sequence, [5, 7], EvaluationOptions(track=True)) is None
    assert initial_track(sequence, [5, 7], EvaluationOptions(track_from_truth=True)) is None  # needs --track
    start = initial_track(sequence, [5, 7], EvaluationOptions(track=True, track_from_truth=True))
    assert np.allclose(start[0], poses[5]) and np.allclose(start[1], poses[5])
    # The first query's guess is then its true pose exactly (no motion between a frame and itself).
    guess = tracking_guess(start, poses[5], EvaluationOptions(track=True), np.random.default_rng(0))
    assert np.allclose(guess.pose, poses[5])


def test_a_scored_answer_carries_the_estimated_pose_in_full():
    """est_position + est_orientation_xyzw give back the answer's T_map_camera (what a re-use of the
    answers, such as self-training on them, needs); the errors are against the truth."""
    from app.evaluation.records import score_result
    from app.geometry import make_pose, pose_from_quaternion
    from app.types import RelocalizationResult, Status

    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    estimate = make_pose(rotation, np.array([4.0, -2.0, 1.5]))
    truth = make_pose(np.eye(3), np.array([4.0, -2.0, 2.5]))
    scored = score_result(RelocalizationResult(Status.localized, T_map_camera=estimate), truth)
    back = pose_from_quaternion(np.array(scored.est_position), np.array(scored.est_orientation_xyzw))
    np.testing.assert_allclose(back, estimate, atol=1e-5)
    assert scored.t_err_m == pytest.approx(1.0) and scored.r_err_deg == pytest.approx(90.0)
    missed = score_result(RelocalizationResult(Status.not_localized), truth)
    assert missed.est_position is None and missed.est_orientation_xyzw is None
