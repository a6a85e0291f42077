"""End to end through HTTP against a real server: the ingested map, relocalization against ground truth,
priors and options, 16 concurrent requests under back-pressure, metrics."""

from __future__ import annotations

import json
import threading

import cv2
import httpx
import numpy as np
import pytest
from conftest import MAX_ROTATION_ERROR_DEG, MAX_TRANSLATION_ERROR_M, STREET_PARAMS
from prometheus_client.parser import text_string_to_metric_families
from service_server import ROBOT_KEY
from service_street import QUERY_CAMERA

from app.api.models import CameraIn
from app.client import LidarRelocClient, ServiceError
from app.geometry import pose_error, pose_from_quaternion


def test_ingest_job_reported_progress_and_the_map_holds_what_was_built(seed_map, operator):
    job, info = seed_map.job, seed_map.info
    assert (job.state, job.progress, job.message) == ("succeeded", 1.0, None)
    assert job.started_at is not None and job.finished_at >= job.started_at
    progress = [p for state, _stage, p in seed_map.progress_seen if state == "running"]
    assert progress == sorted(progress)  # never goes backwards
    assert info.status == "ready" and info.backend == "sift" and info.params["interval_m"] == 2.0
    assert info.n_panoramas == 15  # 28 m every 2 m
    assert info.n_points > 100_000
    assert info.extent.min[2] == pytest.approx(0.0, abs=0.05) and info.extent.max[2] > 4.5
    assert info.job_id == job.id
    png = operator.panorama_png(seed_map.map_id, 3)
    panorama = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert panorama.shape == (320, 4 * 320) and panorama.std() > 10
    assert [m.id for m in operator.list_maps()] == [seed_map.map_id]
    # The ingest loaded the map: its first relocalization paid no loading.
    assert "map_load" not in seed_map.first_answer_timings_ms and "total" in seed_map.first_answer_timings_ms


def test_a_map_that_renders_its_panoramas_answers_as_the_one_that_stores_them(
    served, operator, robot, queries, street_files
):
    server, seed = served
    params = {**STREET_PARAMS, "store_panoramas": False}
    created = operator.create_map(*street_files, name="street-rendered", params=params)
    job = operator.wait_for_job(created.job_id, timeout_s=300)
    assert job.state == "succeeded", job.message
    try:
        rendered = operator.get_map(created.map_id)
        assert rendered.params["store_panoramas"] is False and rendered.n_panoramas == seed.info.n_panoramas
        maps = server.data_dir / "maps"
        assert not list((maps / created.map_id / "db" / "panoramas").glob("0*.npz.zst"))
        stored = list((maps / seed.map_id / "db" / "panoramas").glob("0*.npz.zst"))
        assert len(stored) == seed.info.n_panoramas
        assert operator.panorama_png(created.map_id, 3) == operator.panorama_png(seed.map_id, 3)
        for png, _truth in queries:
            stored = robot.relocalize(seed.map_id, png, QUERY_CAMERA)
            answer = robot.relocalize(created.map_id, png, QUERY_CAMERA)
            assert answer.status == stored.status == "localized"
            assert answer.inliers == stored.inliers
            np.testing.assert_allclose(answer.T_map_camera(), stored.T_map_camera(), atol=1e-9)
    finally:
        operator.delete_map(created.map_id)


def test_relocalize_matches_ground_truth(served, robot, queries):
    _server, seed = served
    for png, truth in queries:
        result = robot.relocalize(seed.map_id, png, QUERY_CAMERA)
        assert result.status == "localized", result
        assert result.reason is None and result.pose.frame_id == seed.map_id
        estimate = result.T_map_camera()
        t_err, r_err = pose_error(estimate, truth)
        assert t_err < MAX_TRANSLATION_ERROR_M and r_err < MAX_ROTATION_ERROR_DEG, (t_err, r_err)
        # position + quaternion say the same as the matrix
        np.testing.assert_allclose(
            pose_from_quaternion(result.pose.position, result.pose.orientation_xyzw), estimate, atol=1e-9
        )
        assert (
            result.inliers >= 20
            and 0 < result.inlier_ratio <= 1
            and result.n_correspondences >= result.inliers
        )
        assert result.reprojection_error_px is not None and result.reprojection_error_px < 3.0
        assert result.candidates and all(
            0 <= c.panorama_id < seed.info.n_panoramas for c in result.candidates
        )
        # Retrieval's heading vote is part of the evidence: every candidate carries the heading it faces.
        assert all(c.heading_deg is not None and -180.0 <= c.heading_deg <= 180.0 for c in result.candidates)
        if result.covariance is not None:
            covariance = np.asarray(result.covariance)
            assert covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(covariance) > -1e-12)
        for stage in ("decode", "queue", "request_total"):
            assert result.timings_ms[stage] >= 0


def test_jpeg_and_colour_queries_are_accepted(served, robot, queries):
    _server, seed = served
    png, truth = queries[1]
    gray = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])[
        1
    ].tobytes()
    result = robot.relocalize(seed.map_id, jpeg, QUERY_CAMERA)
    assert result.status == "localized"
    t_err, r_err = pose_error(result.T_map_camera(), truth)
    assert t_err < MAX_TRANSLATION_ERROR_M and r_err < MAX_ROTATION_ERROR_DEG


def test_prior_restricts_retrieval(served, robot, queries):
    _server, seed = served
    png, truth = queries[1]
    near = robot.relocalize(
        seed.map_id, png, QUERY_CAMERA, prior={"position": truth[:3, 3].tolist(), "radius_m": 6.0}
    )
    assert near.status == "localized"
    assert all(np.linalg.norm(np.asarray(c.position) - truth[:3, 3]) <= 6.0 + 1e-6 for c in near.candidates)
    far = robot.relocalize(
        seed.map_id, png, QUERY_CAMERA, prior={"position": [500.0, 500.0, 0.0], "radius_m": 5.0}
    )
    assert (far.status, far.reason, far.pose) == ("not_localized", "no_candidate", None)
    few = robot.relocalize(seed.map_id, png, QUERY_CAMERA, top_k=3, top_k_prime=1)
    assert len(few.candidates) <= 3


def test_a_pose_guess_tracks_and_the_tracker_falls_back_to_global(served, robot, queries):
    """prior.pose: tracking (mode tracking, candidates = the panoramas nearest the guess, no retrieval). The
    Tracker: the first image is global, the next ones are tracked from the last answer moved by the (true)
    odometry; a guess on the wrong side of the map loses the track and the same image is answered globally."""
    from app.client import Tracker
    from app.geometry import invert_pose

    _server, seed = served
    png, truth = queries[1]
    guess = truth.copy()
    guess[:3, 3] += [0.6, -0.3, 0.0]
    tracked = robot.relocalize(
        seed.map_id,
        png,
        QUERY_CAMERA,
        prior={"pose": guess.tolist(), "radius_m": 3.0, "heading_tolerance_deg": 15.0},
    )
    assert (tracked.status, tracked.mode) == ("localized", "tracking"), tracked.reason
    dt, dr = pose_error(tracked.T_map_camera(), truth)
    assert dt < MAX_TRANSLATION_ERROR_M and dr < MAX_ROTATION_ERROR_DEG, (dt, dr)
    assert "retrieval" not in tracked.timings_ms and "tracking_views" in tracked.timings_ms
    assert 1 <= len(tracked.candidates) <= 2
    assert all(np.linalg.norm(np.asarray(c.position) - guess[:3, 3]) <= 3.0 for c in tracked.candidates)
    assert robot.relocalize(seed.map_id, png, QUERY_CAMERA).mode == "global"

    tracker = Tracker(robot, seed.map_id, QUERY_CAMERA)
    previous = None
    for png, truth in queries:
        motion = None if previous is None else invert_pose(previous) @ truth
        answer = tracker.localize(png, motion)
        assert answer.status == "localized", answer.reason
        assert pose_error(answer.T_map_camera(), truth)[0] < MAX_TRANSLATION_ERROR_M
        previous = truth
    assert (tracker.n_global, tracker.n_tracked, tracker.n_lost) == (1, len(queries) - 1, 0)
    tracker.pose = invert_pose(queries[0][1]) @ queries[0][1]  # identity: a guess far from queries[0]
    tracker.pose[:3, 3] = [500.0, 0.0, 0.0]
    answer = tracker.localize(queries[0][0])
    assert answer.status == "localized" and answer.mode == "global"
    assert (tracker.n_global, tracker.n_lost) == (2, 1)


def test_streamed_frames_join_the_matches_kept_from_earlier_requests(served, robot, queries):
    """stream: each request names its frame; a later one joins the earlier frames' kept matches with their
    odometry and solves one generalized camera (its own camera's pose); frames the service does not hold
    are reported missing; streams do not mix; too many frames or a non-rigid odometry: 422."""
    from app.client import FrameStream
    from app.geometry import invert_pose

    _server, seed = served
    singles = [robot.relocalize(seed.map_id, png, QUERY_CAMERA) for png, _ in queries]
    stream = FrameStream(robot, seed.map_id, QUERY_CAMERA, "robot-a", n_frames=3)
    answers = [stream.localize(png, truth) for png, truth in queries]  # odometry: the true poses
    names = [h[0] for h in stream.history]  # the last two frames' names
    assert [a.stream.used_frames for a in answers] == [
        ["00000000"],
        ["00000001", "00000000"],
        ["00000002", "00000001", "00000000"],
    ]
    assert all(a.stream.missing_frames == [] for a in answers)
    for answer, (_, truth) in zip(answers, queries, strict=True):
        assert answer.status == "localized", answer.reason
        dt, dr = pose_error(answer.T_map_camera(), truth)
        assert dt < MAX_TRANSLATION_ERROR_M and dr < MAX_ROTATION_ERROR_DEG, (dt, dr)
    # The joint solve holds every frame's correspondences, not only this image's.
    assert answers[0].n_correspondences == singles[0].n_correspondences
    assert answers[2].n_correspondences > max(s.n_correspondences for s in singles)
    assert "frames_pnp" in answers[2].timings_ms

    png, truth = queries[2]
    earlier = [
        {"frame": name, "T_ref_camera": (invert_pose(truth) @ queries[i][1]).tolist()}
        for name, i in zip(names + ["never-sent"], (1, 2, 0), strict=True)
    ]
    other = robot.relocalize(
        seed.map_id, png, QUERY_CAMERA, stream={"id": "robot-b", "frame": "x", "earlier": earlier}
    )
    assert other.stream.used_frames == ["x"]  # robot-a's frames are not robot-b's
    assert other.stream.missing_frames == [*names, "never-sent"]
    assert other.n_correspondences == singles[2].n_correspondences

    too_many = [{"frame": f"f{i}", "T_ref_camera": np.eye(4).tolist()} for i in range(8)]
    with pytest.raises(ServiceError) as error:
        robot.relocalize(
            seed.map_id, png, QUERY_CAMERA, stream={"id": "r", "frame": "y", "earlier": too_many}
        )
    assert error.value.status == 422 and "max_stream_frames" in str(error.value)
    scaled = (2.0 * np.eye(4)).tolist()
    with pytest.raises(ServiceError) as error:
        robot.relocalize(
            seed.map_id,
            png,
            QUERY_CAMERA,
            stream={"id": "r", "frame": "y", "earlier": [{"frame": "z", "T_ref_camera": scaled}]},
        )
    assert error.value.status == 422 and "T_ref_camera" in str(error.value)


def test_sixteen_concurrent_requests_answer_correctly_or_503(served, queries):
    server, seed = served
    answers: list[tuple[int, dict, dict]] = []
    lock = threading.Lock()
    start = threading.Barrier(16)

    def one(i: int) -> None:
        png, truth = queries[i % len(queries)]
        start.wait()
        response = httpx.post(
            f"{server.url}/v1/maps/{seed.map_id}/relocalize",
            headers={"Authorization": f"Bearer {ROBOT_KEY}"},
            files={"image": ("q.png", png)},
            data={"camera": '{"width": 640, "height": 360, "fx": 420, "fy": 420, "cx": 320, "cy": 180}'},
            timeout=120,
        )
        with lock:
            answers.append(
                (response.status_code, dict(response.headers), {"body": response.json(), "truth": truth})
            )

    rejected_before = _sample(
        httpx.get(f"{server.url}/metrics").text, "lidar_reloc_relocalizations_rejected_total"
    )
    threads = [threading.Thread(target=one, args=(i,)) for i in range(16)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(180)
    assert len(answers) == 16
    statuses = sorted(status for status, _h, _b in answers)
    assert set(statuses) <= {200, 503}, statuses
    assert statuses.count(200) >= 2  # at least the slots that were free got served
    rejected_after = _sample(
        httpx.get(f"{server.url}/metrics").text, "lidar_reloc_relocalizations_rejected_total"
    )
    assert rejected_after - rejected_before == statuses.count(503)
    for status, headers, payload in answers:
        if status == 503:
            assert payload["body"]["code"] == "overloaded" and int(headers["retry-after"]) >= 1
            continue
        body = payload["body"]
        assert body["status"] == "localized"
        t_err, r_err = pose_error(np.asarray(body["pose"]["T_map_camera"]), payload["truth"])
        assert t_err < MAX_TRANSLATION_ERROR_M and r_err < MAX_ROTATION_ERROR_DEG


def _sample(metrics_text: str, name: str) -> float:
    for family in text_string_to_metric_families(metrics_text):
        for sample in family.samples:
            if sample.name == name:
                return sample.value
    raise AssertionError(f"{name} not in /metrics")


def test_metrics_count_requests_outcomes_and_maps(served, robot, queries):
    _server, seed = served
    png, _truth = queries[0]
    assert robot.relocalize(seed.map_id, png, QUERY_CAMERA).status == "localized"
    far = {"position": [500.0, 500.0, 0.0], "radius_m": 5.0}
    assert robot.relocalize(seed.map_id, png, QUERY_CAMERA, prior=far).reason == "no_candidate"
    text = robot.metrics()
    assert (
        'lidar_reloc_http_requests_total{method="POST",route="/v1/maps/{map_id}/relocalize",status="200"}'
        in text
    )
    assert 'lidar_reloc_relocalizations_total{mode="global",reason="",status="localized"}' in text
    assert (
        'lidar_reloc_relocalizations_total{mode="global",reason="no_candidate",status="not_localized"}'
        in text
    )
    assert 'lidar_reloc_relocalization_stage_seconds_bucket{le="+Inf",stage="decode"}' in text
    assert 'lidar_reloc_relocalization_seconds_bucket{le="+Inf",mode="global"}' in text
    assert 'lidar_reloc_ready{check="all"} 1.0' in text and 'lidar_reloc_ready{check="database"} 1.0' in text
    # The stage histogram's stages do not overlap: no total, no retrieval sub-stage beside retrieval.
    for nested in ("total", "retrieval_search", "retrieval_index", "retrieval_features"):
        assert f'stage="{nested}"' not in text
    assert 'lidar_reloc_ingest_jobs{state="succeeded"} 1.0' in text
    assert 'lidar_reloc_maps{status="ready"} 1.0' in text
    assert "lidar_reloc_maps_loaded 1.0" in text
    assert "lidar_reloc_relocalizations_rejected_total" in text


def test_readiness_reports_database_and_backend(robot):
    readiness = robot.readiness()
    assert readiness.ready and readiness.checks == {"database": "ok", "feature_backend": "ok"}


def test_client_raises_service_error_with_code(served):
    server, _seed = served
    with LidarRelocClient(server.url, "wrong-key-wrong-key") as client, pytest.raises(ServiceError) as error:
        client.list_maps()
    assert (error.value.status, error.value.code) == (401, "unauthorized")


def test_fine_stage_settings_change_the_next_answers(served, operator, robot, queries):
    _server, seed = served
    png, truth = queries[1]
    try:
        info = operator.update_map(seed.map_id, {"min_inliers": 100_000})
        assert info.params["localization"] == {"min_inliers": 100_000}
        refused = robot.relocalize(seed.map_id, png, QUERY_CAMERA)
        assert (refused.status, refused.reason) == ("not_localized", "too_few_matches")  # fewer than 100000
        for bad, word in (
            ({"no_such_setting": 1}, "no_such_setting"),
            ({"min_inliers": "many"}, "min_inliers"),
        ):
            with pytest.raises(ServiceError) as caught:
                operator.update_map(seed.map_id, bad)
            assert (caught.value.status, caught.value.code) == (
                422,
                "invalid_params",
            ) and word in caught.value.message
        with pytest.raises(ServiceError) as caught:
            robot.update_map(seed.map_id, {})
        assert caught.value.status == 403
    finally:
        assert operator.update_map(seed.map_id, {}).params["localization"] == {}
    result = robot.relocalize(seed.map_id, png, QUERY_CAMERA)
    assert result.status == "localized"
    assert pose_error(result.T_map_camera(), truth)[0] < MAX_TRANSLATION_ERROR_M


def test_a_joint_inlier_floor_refuses_joined_answers_only(served, operator, robot, queries):
    """min_joint_inliers above what three frames hold together: the stream's first answer (one frame) is
    still localized, the joined ones are refused too_few_inliers and name the floor; 0 takes them back."""
    from app.client import FrameStream

    _server, seed = served
    floor = 10**6
    try:
        operator.update_map(seed.map_id, {"min_joint_inliers": floor})
        stream = FrameStream(robot, seed.map_id, QUERY_CAMERA, "robot-floor", n_frames=3)
        answers = [stream.localize(png, truth) for png, truth in queries]
        assert [len(a.stream.used_frames) for a in answers] == [1, 2, 3]
        assert answers[0].status == "localized", answers[0].reason
        for joined in answers[1:]:
            assert (joined.status, joined.reason) == ("not_localized", "too_few_inliers")
            assert joined.thresholds.min_joint_inliers == floor and 0 < joined.inliers < floor
    finally:
        operator.update_map(seed.map_id, {})
    stream = FrameStream(robot, seed.map_id, QUERY_CAMERA, "robot-floor-off", n_frames=3)
    assert all(stream.localize(png, truth).status == "localized" for png, truth in queries)


def test_answers_carry_the_thresholds_that_applied_and_patch_changes_them(served, operator, robot, queries):
    from app.config import LocalizationConfig

    _server, seed = served
    png, _truth = queries[1]
    defaults = LocalizationConfig()
    localized = robot.relocalize(seed.map_id, png, QUERY_CAMERA)
    assert localized.status == "localized"
    assert localized.thresholds.model_dump() == {  # a SIFT map: no calibrated gate, the inlier thresholds
        "decided_by": "inlier_thresholds",
        "gate": "auto",
        "min_inliers": defaults.min_inliers,
        "min_inlier_ratio": defaults.min_inlier_ratio,
        "min_joint_inliers": defaults.min_joint_inliers,
        "min_confidence": None,
    }
    assert localized.inliers >= defaults.min_inliers and localized.inlier_ratio >= defaults.min_inlier_ratio
    assert localized.inlier_ratio < 1.0
    try:
        # Enough correspondences, one inlier too few: too_few_inliers, and the answer names what it missed.
        needed = localized.inliers + 1
        assert needed <= localized.n_correspondences
        operator.update_map(seed.map_id, {"min_inliers": needed, "gate": "thresholds", "min_confidence": 0.9})
        refused = robot.relocalize(seed.map_id, png, QUERY_CAMERA)
        assert (refused.status, refused.reason) == ("not_localized", "too_few_inliers")
        assert refused.thresholds.min_inliers == needed and refused.inliers < needed
        assert (
            refused.thresholds.gate == "thresholds" and refused.thresholds.decided_by == "inlier_thresholds"
        )
        assert refused.thresholds.min_confidence is None  # set, but not applied without a calibrated gate
        operator.update_map(seed.map_id, {"min_inlier_ratio": 1.0})
        refused = robot.relocalize(seed.map_id, png, QUERY_CAMERA)
        assert (refused.status, refused.reason) == ("not_localized", "too_few_inliers")
        assert refused.thresholds.min_inlier_ratio == 1.0 and refused.inlier_ratio < 1.0
        assert (
            refused.thresholds.min_inliers == defaults.min_inliers
        )  # a PATCH replaces the previous settings
        # The raw body carries them too (what a non-Python client reads).
        body = httpx.post(
            f"{_server.url}/v1/maps/{seed.map_id}/relocalize",
            headers={"Authorization": f"Bearer {ROBOT_KEY}"},
            files={"image": ("q.png", png, "image/png")},
            data={"camera": CameraIn.from_camera(QUERY_CAMERA).model_dump_json()},
            timeout=60,
        ).json()
        assert body["thresholds"]["min_inlier_ratio"] == 1.0 and body["reason"] == "too_few_inliers"
    finally:
        assert operator.update_map(seed.map_id, {}).params["localization"] == {}
    assert (
        robot.relocalize(seed.map_id, png, QUERY_CAMERA).thresholds.min_inlier_ratio
        == defaults.min_inlier_ratio
    )


def test_thresholds_of_a_calibrated_gate_are_those_gate_decision_applies():
    from app.api.models import Thresholds
    from app.config import LocalizationConfig
    from app.localization.gate import GateModel
    from app.localization.pipeline import gate_decision
    from app.types import Reason

    gate = GateModel(coefficients=(1.0, 2.0, 0.0), intercept=-5.0, threshold=0.8)
    auto = LocalizationConfig()
    thresholds = Thresholds.of(auto, gate)
    assert (thresholds.decided_by, thresholds.min_confidence) == ("calibrated_gate", 0.8)
    # Evidence between the two: refused by the gate exactly when its confidence is below min_confidence.
    decisions = []
    for inliers in (20, 60, 200, 2000):
        refused, confidence = gate_decision(inliers, 0.3, 3 * inliers, auto, gate)
        assert (refused is Reason.low_confidence) == (confidence < thresholds.min_confidence)
        decisions.append(refused)
    assert Reason.low_confidence in decisions and None in decisions  # both sides of the threshold seen
    own = Thresholds.of(LocalizationConfig(min_confidence=0.5), gate)
    assert own.min_confidence == 0.5
    off = Thresholds.of(LocalizationConfig(gate="thresholds", min_confidence=0.5), gate)
    assert (off.decided_by, off.gate, off.min_confidence) == ("inlier_thresholds", "thresholds", None)


def test_batch_relocalize_through_the_service(served, queries, tmp_path):
    """`lidar-reloc relocalize http://.../v1/maps/<id> IMAGES --track`: the same answers through HTTP,
    the first global, the others tracked; the TUM poses match the truth."""
    from typer.testing import CliRunner

    from app.cli import app

    server, seed = served
    paths = []
    for k, (png, _truth) in enumerate(queries):
        paths.append(tmp_path / f"{k:06d}.png")
        paths[-1].write_bytes(png)
    camera = CameraIn.from_camera(QUERY_CAMERA).model_dump_json()
    out = tmp_path / "poses.tum"
    result = CliRunner().invoke(
        app,
        [
            "relocalize",
            f"{server.url}/v1/maps/{seed.map_id}",
            *map(str, paths),
            "--camera",
            camera,
            "--out",
            str(out),
            "--track",
            "--api-key",
            ROBOT_KEY,
        ],
    )
    assert result.exit_code == 0, result.output
    rows = [np.array(line.split(), np.float64) for line in out.read_text().splitlines()]
    assert [row[0] for row in rows] == [0.0, 1.0, 2.0]
    for row, (_png, truth) in zip(rows, queries, strict=True):
        dt, dr = pose_error(pose_from_quaternion(row[1:4], row[4:]), truth)
        assert dt < MAX_TRANSLATION_ERROR_M and dr < MAX_ROTATION_ERROR_DEG, (dt, dr)
    modes = [json.loads(line)["mode"] for line in out.with_suffix(".jsonl").read_text().splitlines()]
    assert modes[0] == "global" and len(modes) == 3


def test_panorama_list_gives_positions_and_the_top_view(served):
    """GET /v1/maps/{id}/panoramas (the console's trajectory): every panorama in index order, the street's
    1.7 m-high trajectory along +x every 2 m, z up, and top_view = the basis applied to the position."""
    server, seed = served
    listed = httpx.get(
        f"{server.url}/v1/maps/{seed.map_id}/panoramas", headers={"Authorization": f"Bearer {ROBOT_KEY}"}
    ).json()
    panoramas = listed["panoramas"]
    assert [p["index"] for p in panoramas] == list(range(15))
    positions = np.array([p["position"] for p in panoramas])
    assert np.allclose(np.diff(positions[:, 0]), 2.0, atol=0.05) and np.allclose(
        positions[:, 2], 1.7, atol=0.3
    )
    assert np.allclose(listed["up"], [0.0, 0.0, 1.0], atol=1e-6)
    basis = np.array(listed["top_view_basis"])
    assert np.allclose(basis @ basis.T, np.eye(2)) and np.allclose(basis @ np.array(listed["up"]), 0.0)
    assert np.allclose([p["top_view"] for p in panoramas], positions @ basis.T)
    missing = httpx.get(
        f"{server.url}/v1/maps/nope/panoramas", headers={"Authorization": f"Bearer {ROBOT_KEY}"}
    )
    assert missing.status_code == 404


def test_return_matches_gives_the_lifted_matches_with_the_pnp_inliers(served, robot, queries):
    """options.return_matches: per matched window, the query and panorama pixels of the lifted matches; the
    marked inliers number the answer's inliers (a correspondence seen through two windows may count twice),
    and an inlier's panorama pixel shows a map point that projects onto its query pixel at the true pose."""
    from app.geometry import invert_pose, transform_points
    from app.mapdb import MapDatabase

    _server, seed = served
    png, truth = queries[1]
    answer = robot.relocalize(seed.map_id, png, QUERY_CAMERA, return_matches=True)
    assert answer.status == "localized" and answer.matches
    marked = sum(sum(view.inlier) for view in answer.matches)
    assert answer.inliers <= marked <= 2 * answer.inliers
    database = MapDatabase.load(seed.data_dir / "maps" / seed.map_id / "db")
    view = max(answer.matches, key=lambda v: sum(v.inlier))
    assert view.panorama_id in [c.panorama_id for c in answer.candidates] and len(view.window) == 4
    index = database.panorama_point_index(view.panorama_id)
    inliers = np.flatnonzero(view.inlier)
    pixels = np.rint(np.asarray(view.panorama_xy)[inliers]).astype(int)
    ids = index[pixels[:, 1], pixels[:, 0] % index.shape[1]]
    local = transform_points(invert_pose(truth), database.points_xyz[ids[ids >= 0]])
    projected = local[:, :2] / local[:, 2:3] * [QUERY_CAMERA.fx, QUERY_CAMERA.fy] + [
        QUERY_CAMERA.cx,
        QUERY_CAMERA.cy,
    ]
    errors = np.linalg.norm(projected - np.asarray(view.query_xy)[inliers][ids >= 0], axis=1)
    assert np.median(errors) < 3.0, np.median(errors)
    assert robot.relocalize(seed.map_id, png, QUERY_CAMERA).matches is None
