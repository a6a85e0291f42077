"""Evaluation metrics on constructed records, the prior perturbation, the report files, a KITTI smoke run."""

import json
from pathlib import Path

import numpy as np
import pytest

from app.evaluation import (
    EvaluationOptions,
    evaluate_kitti,
    first_correct_rank,
    format_table,
    perturbed_prior,
    summarize,
    up_direction,
    write_report,
)
from app.types import Candidate

KITTI = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "kitti-odom04"


def record(frame, rank, t, r, status="localized", latency=100.0):
    return {
        "frame": frame,
        "first_correct_rank": rank,
        "t_err_m": t,
        "r_err_deg": r,
        "status": status,
        "reason": None if status == "localized" else "too_few_inliers",
        "latency_ms": latency,
        "inliers": 30,
        "n_correspondences": 60,
        "gt_position": [float(frame), 0.0, 0.0],
        "est_position": None if t is None else [float(frame) + t, 0.0, 0.0],
    }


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
    report["queries"] = RECORDS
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
    retrieval["queries"] = [{**r, "top1_position": r["gt_position"]} for r in RECORDS]
    assert "RR" not in format_table(retrieval)
    _, png = write_report(retrieval, tmp_path / "retrieval.json")
    assert png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.skipif(not KITTI.is_dir(), reason="../shared/data/kitti-odom04 is not available")
def test_kitti_retrieval_only_smoke(tmp_path):
    options = EvaluationOptions(
        map_frames="0:5:2", query_frames="1:4:2", backend="sift", retrieval_only=True, cache_dir=tmp_path
    )
    report = evaluate_kitti(KITTI, options, log=lambda line: None)
    assert report["n_queries"] == 2 and len(report["queries"]) == 2
    assert all(0.0 <= v <= 1.0 for v in report["recall_at_k"].values())
    assert report["settings"]["map_database"]["n_panoramas"] >= 2
    # A second run reuses the cached map database.
    again = evaluate_kitti(KITTI, options, log=lambda line: None)
    assert again["settings"]["map_database"]["cached"] is True
    assert again["recall_at_k"] == report["recall_at_k"]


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
    still = tracking_guess((answer, answer_truth), truth, EvaluationOptions(track=True, track_odometry=False), rng)
    assert np.allclose(still.pose, answer)


def test_track_summary_counts_tracked_and_lost_queries():
    from app.evaluation import track_summary

    records = [{**r, "mode": mode} for r, mode in zip(RECORDS, ["global", "tracking", "tracking", "global",
                                                                 "tracking"], strict=False)]
    summary = track_summary(records)
    tracked = [r for r in records if r["mode"] == "tracking"]
    localized = sum(r["status"] == "localized" for r in tracked)
    assert (summary["n_tracked"], summary["n_lost"]) == (localized, len(tracked) - localized)
    assert summary["latency_ms"]["p50"] == float(np.median([r["latency_ms"] for r in tracked]))
    inside = sum(1 for r in tracked if r["t_err_m"] is not None and r["t_err_m"] < 1 and r["r_err_deg"] < 3)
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
    sequence = SimpleNamespace(T_world_camera=lambda frame, camera: poses[frame])
    assert initial_track(sequence, [5, 7], EvaluationOptions(track=True)) is None
    assert initial_track(sequence, [5, 7], EvaluationOptions(track_from_truth=True)) is None  # needs --track
    start = initial_track(sequence, [5, 7], EvaluationOptions(track=True, track_from_truth=True))
    assert np.allclose(start[0], poses[5]) and np.allclose(start[1], poses[5])
    # The first query's guess is then its true pose exactly (no motion between a frame and itself).
    guess = tracking_guess(start, poses[5], EvaluationOptions(track=True), np.random.default_rng(0))
    assert np.allclose(guess.pose, poses[5])
