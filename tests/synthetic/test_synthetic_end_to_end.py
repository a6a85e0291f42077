"""End to end on a small synthetic town: write the dataset, ingest it as a real map, relocalize the queries.

The same code path as a user's map (PCD + TUM through app.io, build_map_database, Relocalizer), with
ground truth to score against. The town is small and the appearance change mild, so this checks that the
pipeline's pieces fit together (frames, intrinsics, lifting, PnP), not the method's limits.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import tiny_config

from app.config import LocalizationConfig
from app.evaluation import EvaluationOptions, method_config, perturbed_prior, retrieval_config, up_direction
from app.geometry import invert_pose, pose_error, transform_points
from app.synthetic import read_synthetic_queries, write_synthetic_dataset
from app.synthetic.demo import ingest_dataset

N_QUERIES = 6


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    config = tiny_config(
        map_length_m=70.0,
        drive_speed_mps=10.0,
        lidar_beams=32,
        lidar_azimuth_steps=1024,
        camera_width=613,
        camera_height=185,
        camera_fx=353.5,
        camera_fy=353.5,
        camera_cx=306.0,
        camera_cy=91.5,
        query_count=N_QUERIES,
        query_lateral_offset_m=1.0,
        query_heading_change_deg=5.0,
        appearance_change=0.2,
    )
    paths = write_synthetic_dataset(root / "dataset", config)
    return root, paths, read_synthetic_queries(paths.queries_json)


def test_camera_matches_the_map_render_at_the_true_pose(dataset):
    """The synthetic appearance gap is bridgeable: XFeat matches between a query and the map rendered at its
    true pose mostly agree with the ground truth (a 3D point projects within 4 px of its query keypoint)."""
    from app.features import get_backend
    from app.io.pointcloud import read_point_cloud
    from app.projection import MapProjector

    _, paths, queries = dataset
    cloud = read_point_cloud(paths.map_pcd)
    projector = MapProjector(cloud)
    backend = get_backend("xfeat")
    matched = correct = 0
    for query in queries[:3]:
        render = projector.render_perspective(query.T_world_camera, query.camera)
        gray = cv2.createCLAHE(2.5, (8, 8)).apply(cv2.cvtColor(query.image_bgr, cv2.COLOR_BGR2GRAY))
        fq, fr = backend.extract(gray, 2048), backend.extract(render.image, 2048)
        size = (gray.shape[1], gray.shape[0])
        pairs, _ = backend.match(fq, size, fr, (render.image.shape[1], render.image.shape[0]))
        kr = np.round(fr.keypoints[pairs[:, 1]]).astype(np.int64)
        index = render.point_index[kr[:, 1], kr[:, 0]]
        lifted = index >= 0
        local = transform_points(invert_pose(query.T_world_camera), cloud.xyz[index[lifted]])
        cam = query.camera
        uv = local[:, :2] / local[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
        matched += len(pairs)
        correct += int(np.sum(np.linalg.norm(uv - fq.keypoints[pairs[lifted, 0]], axis=1) < 4.0))
    assert matched > 300
    assert correct / matched > 0.3  # measured 70 % at appearance_change 0.2; KITTI gives 0-7 % (issue 5)


@pytest.fixture(scope="module")
def ingested(dataset):
    root, paths, queries = dataset
    options = EvaluationOptions(overrides=("map.backend=xfeat",))
    db, db_config, _ = ingest_dataset(
        paths.map_pcd,
        paths.trajectory_tum,
        root / "db",
        method_config(options),
        queries[0].camera,
        interval_m=2.0,
        log=lambda _line: None,
    )
    return db, db_config, options


@pytest.fixture(scope="module")
def relocalized(dataset, ingested):
    from app.localization.pipeline import Relocalizer

    _root, _paths, queries = dataset
    db, db_config, options = ingested
    relocalizer = Relocalizer(
        db, db_config.backend, LocalizationConfig(), retrieval_config(method_config(options), db_config)
    )
    rng = np.random.default_rng(0)
    up = up_direction(np.asarray(db.panorama_poses))
    results = []
    for query in queries:
        prior = perturbed_prior(query.T_world_camera[:3, 3], 10.0, up, rng)  # a GPS-like 10 m prior
        results.append(relocalizer.relocalize(query.image_bgr, query.camera, prior))
    return queries, results


def test_most_queries_are_recovered_within_1m_3deg(relocalized):
    """Measured 5 of 6 within 0.14 m / 0.94 deg (2 of 6 before heading voting chose the windows: the best
    window by descriptor alone faced away from the query for most queries)."""
    queries, results = relocalized
    errors = [
        pose_error(r.T_map_camera, q.T_world_camera) if r.localized else (np.inf, np.inf)
        for q, r in zip(queries, results, strict=True)
    ]
    good = [t < 1.0 and r < 3.0 for t, r in errors]
    assert sum(good) > len(queries) / 2, f"errors (m, deg): {errors}"


def test_localized_poses_are_camera_to_map_in_the_generators_frame(relocalized):
    queries, results = relocalized
    for query, result in zip(queries, results, strict=True):
        if result.localized and pose_error(result.T_map_camera, query.T_world_camera)[0] < 1.0:
            R = result.T_map_camera[:3, :3]
            assert R[:, 1] @ [0, 0, -1] > 0.95  # camera y points down in the map: same convention
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-6)


def test_demo_outputs_say_which_query_and_show_the_pnp_inliers(dataset, ingested, tmp_path):
    """The demo's drawings: named after the query and its status, a caption on a dark band (readable over
    sky) that counts the PnP inliers, which are exactly the final PnP's; its records count redrawn priors;
    its trajectory plot labels the frames and has a legend entry for queries that were not localized."""
    from dataclasses import replace

    from app.evaluation import summarize, trajectory_figure
    from app.localization.pipeline import gather, view_inliers
    from app.synthetic.demo import draw_matches, matches_file_name, relocalize_queries

    _root, _paths, queries = dataset
    db, db_config, options = ingested
    records, traces = relocalize_queries(
        db, db_config, queries, replace(options, prior_radius_m=10.0), lambda _line: None
    )
    assert all(r.prior_draws >= 1 for r in records)
    k = next(i for i, r in enumerate(records) if r.localized)
    trace = traces[k]
    views = [v for v in trace.rounds[-1] if v.kept.any()]
    marked = sum(int(view_inliers(trace.rounds[-1], v, trace.pnp[-1]).sum()) for v in views)
    # Every PnP inlier is marked on the view(s) it came from (a correspondence seen through two views twice).
    assert trace.pnp[-1].n_inliers <= marked <= 2 * trace.pnp[-1].n_inliers
    assert len(gather(trace.rounds[-1])) == len(trace.pnp[-1].inlier_mask)
    path = draw_matches(queries[k], trace, tmp_path / matches_file_name(records[k]), records[k])
    assert path.name == f"matches_q{k:03d}_localized.png"
    image = cv2.imread(str(path))
    band = image[:34]
    assert (band.max(axis=2) < 40).mean() > 0.8 and (band > 200).any()  # dark band, white caption text

    report = summarize(records, retrieval_only=False)
    queries = [r.to_dict() for r in records]
    report.update(
        settings={"sequence": "town"},
        map_positions=np.asarray(db.panorama_poses[:, :3, 3]).tolist(),
        up=[0.0, 0.0, 1.0],
        queries=[
            *queries,
            {**queries[0], "frame": 99, "est_position": None, "status": "not_localized", "t_err_m": None},
        ],
    )
    figure = trajectory_figure(report)
    labels = figure.axes[0].get_legend_handles_labels()[1]
    assert "not localized" in labels and "ground truth" in labels
    texts = {t.get_text() for t in figure.axes[0].texts}
    assert {"0", "99"} <= texts


def test_demo_priors_hold_a_panorama():
    """A prior drawn off the map is drawn again (and counted): here the only panorama lies 9 m east of the
    truth, so draws whose centre falls west of it miss it with a 10 m radius."""
    from app.synthetic.demo import MAX_PRIOR_DRAWS, prior_holding_panoramas

    rng = np.random.default_rng(3)
    panoramas = np.array([[9.0, 0.0, 0.0]])
    draws = []
    for _ in range(40):
        prior, n = prior_holding_panoramas(np.zeros(3), 10.0, np.array([0.0, 0.0, 1.0]), rng, panoramas)
        assert np.linalg.norm(panoramas[0] - prior.position) <= 10.0
        draws.append(n)
    assert max(draws) > 1 and min(draws) == 1
    far = np.array([[500.0, 0.0, 0.0]])
    _, n = prior_holding_panoramas(np.zeros(3), 10.0, np.array([0.0, 0.0, 1.0]), rng, far)
    assert n == MAX_PRIOR_DRAWS
