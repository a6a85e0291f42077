"""Failed maps are not kept forever: with a 1 s retention, a map whose ingest failed disappears (its row, its
job, its files) while the ready map beside it stays and answers."""

from __future__ import annotations

import time

import numpy as np
import pytest
from conftest import copy_data_dir
from service_server import OPERATOR_KEY, ServerProcess, service_env

from app.client import LidarRelocClient, ServiceError


def test_a_failed_map_is_purged_after_its_retention_and_a_ready_one_is_not(seed_map, tmp_path):
    data_dir = copy_data_dir(seed_map, tmp_path)
    server = ServerProcess(data_dir, service_env(failed_map_retention_s=1)).start()
    try:
        cloud = tmp_path / "nan-intensity.npy"  # passes the upload's extent check, fails the job's full read
        points = (
            np.random.default_rng(0).uniform([-5, -10, 0, 0], [35, 10, 5, 1], (500, 4)).astype(np.float32)
        )
        points[:, 3] = np.nan
        np.save(cloud, points)
        with LidarRelocClient(server.url, OPERATOR_KEY) as client:
            created = client.create_map(cloud, seed_map.trajectory_path, name="doomed")
            with pytest.raises(ServiceError):
                client.wait_for_job(created.job_id, timeout_s=60)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline and any(m.id == created.map_id for m in client.list_maps()):
                time.sleep(0.2)
            assert [m.id for m in client.list_maps()] == [seed_map.map_id]
            with pytest.raises(ServiceError) as gone:
                client.get_job(created.job_id)
            assert gone.value.status == 404
            assert client.get_map(seed_map.map_id).status == "ready"
        assert not (data_dir / "maps" / created.map_id).exists()
    finally:
        server.stop()
