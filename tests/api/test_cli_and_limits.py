"""CLI commands of the service (db upgrade, ingest-kitti) and the relocalization gate's back-pressure."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from app.api.limits import Overloaded, RelocalizationGate
from app.cli import app as cli
from app.storage.db import make_engine, schema_is_current

KITTI = Path(__file__).resolve().parents[3] / "shared" / "data" / "kitti-odom04"


def test_db_upgrade_creates_the_schema(tmp_path):
    result = CliRunner().invoke(cli, ["db", "upgrade", "--data-dir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "upgraded to head" in result.output
    engine = make_engine(f"sqlite:///{tmp_path / 'lidar_reloc.sqlite3'}")
    assert schema_is_current(engine)
    engine.dispose()


@pytest.mark.skipif(
    not (KITTI / "poses.txt").is_file(), reason="KITTI sample absent (../shared/data/kitti-odom04)"
)
def test_ingest_kitti_writes_files_the_service_accepts(tmp_path):
    from app.io.kitti import KittiSequence
    from app.io.pointcloud import read_point_cloud
    from app.io.trajectory import read_trajectory

    result = CliRunner().invoke(cli, ["ingest-kitti", str(KITTI), "--frames", "0:3", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    cloud = read_point_cloud(tmp_path / "cloud.pcd")
    trajectory = read_trajectory(tmp_path / "trajectory.tum")
    sequence = KittiSequence(KITTI)
    np.testing.assert_allclose(trajectory.poses, sequence.lidar_trajectory([0, 1, 2]).poses, atol=1e-6)
    assert len(cloud) > 100_000 and np.all(np.isfinite(cloud.intensity))
    camera = json.loads((tmp_path / "camera.json").read_text())
    expected = sequence.camera_intrinsics(2)
    assert (camera["width"], camera["height"], camera["fx"], camera["cx"]) == (
        expected.width,
        expected.height,
        expected.fx,
        expected.cx,
    )


def test_ingest_kitti_names_a_missing_directory(tmp_path):
    result = CliRunner().invoke(cli, ["ingest-kitti", str(tmp_path / "nope"), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert "nope" in result.output and not (tmp_path / "out").exists()


def test_gate_runs_n_queues_q_and_refuses_the_rest():
    async def scenario() -> tuple[list[str], int]:
        gate = RelocalizationGate(max_running=2, max_queued=1, queue_timeout_s=5.0, retry_after_s=3)
        release = asyncio.Event()
        outcomes: list[str] = []
        peak = 0

        async def request(i: int) -> None:
            nonlocal peak
            try:
                async with gate.slot():
                    peak = max(peak, gate.running)
                    await release.wait()
                    outcomes.append(f"done {i}")
            except Overloaded as refused:
                assert refused.headers == {"Retry-After": "3"} and refused.status == 503
                outcomes.append(f"refused {i}")

        tasks = [asyncio.create_task(request(i)) for i in range(5)]
        await asyncio.sleep(0.05)
        assert (gate.running, gate.waiting) == (2, 1)
        release.set()
        await asyncio.gather(*tasks)
        assert (gate.running, gate.waiting) == (0, 0)
        return outcomes, peak

    outcomes, peak = asyncio.run(scenario())
    assert peak == 2
    assert sorted(outcomes) == ["done 0", "done 1", "done 2", "refused 3", "refused 4"]


def test_gate_refuses_after_the_queue_timeout():
    async def scenario() -> str:
        gate = RelocalizationGate(max_running=1, max_queued=4, queue_timeout_s=0.05, retry_after_s=1)
        hold = asyncio.Event()

        async def holder() -> None:
            async with gate.slot():
                await hold.wait()

        task = asyncio.create_task(holder())
        await asyncio.sleep(0.01)
        try:
            async with gate.slot():
                return "served"
        except Overloaded as refused:
            return refused.message
        finally:
            hold.set()
            await task

    assert "within 0.05 s" in asyncio.run(scenario())


@pytest.mark.parametrize("keys", [True, False], ids=["with-keys", "no-keys"])
def test_serve_on_a_busy_port_exits_at_once_with_one_line(tmp_path, keys):
    import socket
    import subprocess
    import sys
    import time

    from service_server import REPO_ROOT, service_env

    env = service_env()
    if not keys:
        env.pop("LIDAR_RELOC_API_KEYS")
    data_dir = tmp_path / "data"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        command = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--data-dir", str(data_dir)]
        started = time.monotonic()
        result = subprocess.run(
            command, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60, check=False
        )
        elapsed = time.monotonic() - started
    assert result.returncode == 1, result.stderr
    assert elapsed < 15, elapsed  # the import of the CLI, nothing else (no migrations, no start-up)
    lines = (result.stdout + result.stderr).splitlines()
    assert lines == [f"error: cannot listen on 127.0.0.1:{port}: address already in use"]
    assert not (data_dir / "lidar_reloc.sqlite3").exists() and not data_dir.exists()


def test_listen_error_is_none_for_a_free_port():
    from service_server import free_port

    from app.api.commands import listen_error

    assert listen_error("127.0.0.1", free_port()) is None
    assert listen_error("192.0.2.1", free_port()) == "cannot assign requested address"  # TEST-NET-1: not ours
