"""A real service process for the tests: ``python -m app.cli serve`` (uvicorn) in a subprocess."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

REPO_ROOT = Path(__file__).resolve().parents[2]
OPERATOR_KEY = "operator-key-for-tests-0001"
ROBOT_KEY = "robot-key-for-tests-0001"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def service_env(**overrides: object) -> dict[str, str]:
    """Environment of a test server: both roles' keys, SIFT (no model files), small thread counts."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("LIDAR_RELOC_")}
    env.update(
        {
            "LIDAR_RELOC_API_KEYS": f"operator:{OPERATOR_KEY},robot:{ROBOT_KEY}",
            "LIDAR_RELOC_BACKEND": "sift",
            "LIDAR_RELOC_THREADS": "1",
            "LIDAR_RELOC_MAX_CONCURRENT_RELOCALIZATIONS": "2",
            "LIDAR_RELOC_MAX_QUEUED_RELOCALIZATIONS": "4",
            "PYTHONUNBUFFERED": "1",
        }
    )
    env.update({f"LIDAR_RELOC_{k.upper()}": str(v) for k, v in overrides.items()})
    return env


class ServerProcess:
    def __init__(
        self,
        data_dir: Path,
        env: dict[str, str] | None = None,
        script: Path | None = None,
        extra_args: tuple[str, ...] = (),
    ) -> None:
        """script: a server script taking --port and --data-dir (default: ``python -m app.cli serve``)."""
        self.data_dir = Path(data_dir)
        self.script = script
        self.extra_args = extra_args
        self.env = env or service_env()
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = self.data_dir.parent / f"server-{self.data_dir.name}-{self.port}.log"
        self.process: subprocess.Popen | None = None

    def start(self, timeout_s: float = 60.0) -> ServerProcess:
        log = self.log_path.open("ab")
        command = [
            sys.executable,
            *(
                ["-m", "app.cli", "serve", "--host", "127.0.0.1"]
                if self.script is None
                else [str(self.script)]
            ),
            "--port",
            str(self.port),
            "--data-dir",
            str(self.data_dir),
            "--log-level",
            "warning",
            *self.extra_args,
        ]
        self.process = subprocess.Popen(
            command, cwd=REPO_ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT
        )
        log.close()
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"server exited with {self.process.returncode}:\n{self.log()}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.kill()
        raise RuntimeError(f"server did not answer within {timeout_s} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:] if self.log_path.exists() else ""

    def stop(self, timeout_s: float = 30.0) -> int:
        """Graceful stop (SIGTERM, as a process manager does); returns the exit code."""
        if self.process is None or self.process.poll() is not None:
            return self.process.returncode if self.process else 0
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        """SIGKILL: no shutdown code runs, as in a crash or an OOM kill."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(10)


class WorkerProcess:
    """``python -m app.cli worker``: map jobs from the PostgreSQL job queue, no HTTP."""

    def __init__(self, data_dir: Path, env: dict[str, str], name: str, script: Path | None = None) -> None:
        """script: a worker script taking --data-dir (default: ``python -m app.cli worker``)."""
        self.data_dir, self.env, self.name, self.script = Path(data_dir), env, name, script
        self.log_path = self.data_dir.parent / f"worker-{name}.log"
        self.process: subprocess.Popen | None = None

    def start(self) -> WorkerProcess:
        log = self.log_path.open("ab")
        entry = ["-m", "app.cli", "worker"] if self.script is None else [str(self.script)]
        command = [sys.executable, *entry, "--data-dir", str(self.data_dir)]
        self.process = subprocess.Popen(
            command, cwd=REPO_ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT
        )
        log.close()
        return self

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:] if self.log_path.exists() else ""

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(10)

    def stop(self, timeout_s: float = 30.0) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
