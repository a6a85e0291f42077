"""A map damaged on disk while it is loaded stops answering and says so: with a 0.5 s recheck, a changed
file is verified in full, the map turns damaged (GET says so, relocalize is 503 map_unavailable naming the
file relative to the map), and when the file is restored it is ready and answers again."""

from __future__ import annotations

import time

import pytest
from conftest import copy_data_dir, replace_file
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, service_env
from service_street import QUERY_CAMERA

from app.client import LidarRelocClient, ServiceError


def wait_for_status(client: LidarRelocClient, map_id: str, status: str, timeout_s: float = 30.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        current = client.get_map(map_id).status
        if current == status:
            return current
        time.sleep(0.1)
    return client.get_map(map_id).status


def test_a_map_damaged_while_loaded_is_reported_and_recovers_when_repaired(seed_map, queries, tmp_path):
    data_dir = copy_data_dir(seed_map, tmp_path)
    server = ServerProcess(data_dir, service_env(map_recheck_interval_s=0.5)).start()
    path = data_dir / "maps" / seed_map.map_id / "db" / "panoramas" / "poses.npy"
    original = path.read_bytes()
    png, _truth = queries[1]
    try:
        with LidarRelocClient(server.url, ROBOT_KEY) as robot:
            assert robot.relocalize(seed_map.map_id, png, QUERY_CAMERA).status == "localized"  # loaded now
            damaged = bytearray(original)
            damaged[-1] ^= 0xFF  # same size: only the checksum can tell
            replace_file(path, bytes(damaged))
            assert wait_for_status(robot, seed_map.map_id, "damaged") == "damaged"
            with pytest.raises(ServiceError) as refused:
                robot.relocalize(seed_map.map_id, png, QUERY_CAMERA)
            assert (refused.value.status, refused.value.code) == (503, "map_unavailable")
            assert "db/panoramas/poses.npy" in refused.value.message and "checksum" in refused.value.message
            assert str(data_dir) not in refused.value.message
            replace_file(path, original)
            assert wait_for_status(robot, seed_map.map_id, "ready") == "ready"
            assert robot.relocalize(seed_map.map_id, png, QUERY_CAMERA).status == "localized"
        with LidarRelocClient(server.url, OPERATOR_KEY) as operator:
            assert [m.status for m in operator.list_maps()] == ["ready"]
    finally:
        server.stop()
