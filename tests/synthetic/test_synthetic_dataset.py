"""The dataset on disk goes back in through the project's real readers unchanged."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import tiny_config

from app.io.pointcloud import read_point_cloud
from app.io.trajectory import read_tum
from app.synthetic import (
    generate_town,
    read_synthetic_queries,
    simulate_mapping_drive,
    simulate_queries,
    write_synthetic_dataset,
)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    config = tiny_config(map_length_m=20.0, drive_speed_mps=10.0, query_count=2)
    paths = write_synthetic_dataset(tmp_path_factory.mktemp("town"), config)
    return config, paths


def test_map_and_trajectory_round_trip_through_app_io(written):
    config, paths = written
    town = generate_town(config)
    cloud, trajectory = simulate_mapping_drive(town, config)
    back = read_point_cloud(paths.map_pcd)
    np.testing.assert_allclose(back.xyz, cloud.xyz, atol=1e-9)
    np.testing.assert_allclose(back.intensity, cloud.intensity, atol=1e-7)
    np.testing.assert_array_equal(back.ring, cloud.ring)
    np.testing.assert_array_equal(back.scan_id, cloud.scan_id)
    traj = read_tum(paths.trajectory_tum)
    np.testing.assert_allclose(traj.poses, trajectory.poses, atol=1e-8)
    np.testing.assert_allclose(traj.timestamps, trajectory.timestamps, atol=1e-8)


def test_queries_round_trip_with_intrinsics_and_ground_truth(written):
    config, paths = written
    queries = simulate_queries(generate_town(config), config)
    back = read_synthetic_queries(paths.queries_json)
    assert len(back) == len(queries) == config.query_count == len(paths.query_images)
    for q, b in zip(queries, back, strict=True):
        np.testing.assert_array_equal(b.image_bgr, q.image_bgr)  # PNG is lossless
        np.testing.assert_allclose(b.T_world_camera, q.T_world_camera, atol=1e-12)
        assert b.camera == q.camera
    document = json.loads(paths.queries_json.read_text())
    assert document["config"]["seed"] == config.seed
    record = document["queries"][0]
    np.testing.assert_allclose(record["position"], queries[0].T_world_camera[:3, 3])
