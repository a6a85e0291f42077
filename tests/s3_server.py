"""A throwaway S3-compatible server for the tests: OpenStack Swift (Debian's swift-proxy, swift-object,
swift-container, swift-account) with its s3api middleware and tempauth, plus memcached, all in a temporary
directory on free loopback ports; gone when stopped. One device, one replica: a real object store's S3 API
(signatures, multipart uploads, listings), not an emulation of it."""

from __future__ import annotations

import contextlib
import getpass
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

BINARIES = (
    "swift-proxy-server",
    "swift-object-server",
    "swift-container-server",
    "swift-account-server",
    "swift-ring-builder",
    "memcached",
)
ACCESS_KEY, SECRET_KEY = "test:tester", "testing"  # tempauth's user_test_tester


def missing_binaries() -> list[str]:
    return [name for name in BINARIES if shutil.which(name) is None]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _filters(*names: str) -> str:
    return "".join(f"[filter:{name}]\nuse = egg:swift#{name}\n" for name in names)


class SwiftS3Server:
    def __init__(self) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="lidar-reloc-swift-"))
        self.user = getpass.getuser()
        self.port = _free_port()
        self.ports = {name: _free_port() for name in ("object", "container", "account")}
        self.memcached_port = _free_port()
        self.processes: list[subprocess.Popen] = []

    @property
    def endpoint_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def _write_configs(self) -> None:
        etc, devices = self.root / "etc", self.root / "srv"
        (devices / "d1").mkdir(parents=True)
        etc.mkdir()
        (etc / "swift.conf").write_text(
            "[swift-hash]\nswift_hash_path_suffix = lidarreloc\nswift_hash_path_prefix = lidarreloc\n"
            "[storage-policy:0]\nname = gold\ndefault = yes\n"
        )
        for name, port in self.ports.items():
            builder = str(etc / f"{name}.builder")
            for args in (["create", "4", "1", "1"], ["add", f"r1z1-127.0.0.1:{port}/d1", "1"], ["rebalance"]):
                subprocess.run(
                    ["swift-ring-builder", builder, *args], capture_output=True, check=False, timeout=60
                )
            (etc / f"{name}-server.conf").write_text(
                f"[DEFAULT]\ndevices = {devices}\nmount_check = false\nbind_ip = 127.0.0.1\n"
                f"bind_port = {port}\nworkers = 1\nuser = {self.user}\nswift_dir = {etc}\n"
                f"[pipeline:main]\npipeline = {name}-server\n[app:{name}-server]\nuse = egg:swift#{name}\n"
                f"[{name}-replicator]\n[{name}-updater]\n[{name}-auditor]\n"
            )
        (etc / "proxy-server.conf").write_text(
            f"[DEFAULT]\nbind_ip = 127.0.0.1\nbind_port = {self.port}\nworkers = 1\nuser = {self.user}\n"
            f"swift_dir = {etc}\n[pipeline:main]\npipeline = catch_errors gatekeeper proxy-logging cache "
            "listing_formats s3api tempauth copy slo dlo versioned_writes proxy-logging proxy-server\n"
            "[app:proxy-server]\nuse = egg:swift#proxy\nallow_account_management = true\n"
            "account_autocreate = true\n"
            f"[filter:tempauth]\nuse = egg:swift#tempauth\nuser_test_tester = {SECRET_KEY} .admin\n"
            f"[filter:cache]\nuse = egg:swift#memcache\nmemcache_servers = 127.0.0.1:{self.memcached_port}\n"
            "[filter:s3api]\nuse = egg:swift#s3api\n"
            + _filters(
                "catch_errors",
                "gatekeeper",
                "proxy_logging",
                "listing_formats",
                "copy",
                "slo",
                "dlo",
                "versioned_writes",
            ).replace("[filter:proxy_logging]", "[filter:proxy-logging]")
        )

    def _spawn(self, name: str, *command: str) -> None:
        log = (self.root / f"{name}.log").open("ab")
        self.processes.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT))

    def start(self, timeout_s: float = 60.0) -> SwiftS3Server:
        self._write_configs()
        etc = self.root / "etc"
        self._spawn(
            "memcached",
            "memcached",
            "-l",
            "127.0.0.1",
            "-p",
            str(self.memcached_port),
            "-u",
            self.user,
            "-m",
            "32",
        )
        for name in self.ports:
            self._spawn(name, f"swift-{name}-server", str(etc / f"{name}-server.conf"), "-v")
        self._spawn("proxy", "swift-proxy-server", str(etc / "proxy-server.conf"), "-v")
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                client = self.client()
                client.create_bucket(Bucket="probe")
                client.delete_bucket(Bucket="probe")
                return self
            except Exception:  # noqa: BLE001 - not up yet
                if any(p.poll() is not None for p in self.processes):
                    break
                time.sleep(0.3)
        logs = "\n".join(f"{p.name}: {p.read_text()[-800:]}" for p in sorted(self.root.glob("*.log")))
        self.stop()
        raise RuntimeError(f"Swift did not come up on {self.endpoint_url}:\n{logs}")

    def client(self):
        import boto3
        from botocore.config import Config

        return boto3.client(
            "s3",
            endpoint_url=self.endpoint_url,
            aws_access_key_id=ACCESS_KEY,
            aws_secret_access_key=SECRET_KEY,
            region_name="us-east-1",
            config=Config(s3={"addressing_style": "path"}, retries={"max_attempts": 1}),
        )

    def environment(self, bucket: str) -> dict[str, str]:
        """A service's variables for a map store in ``bucket`` of this server."""
        return {
            "LIDAR_RELOC_MAP_STORE": f"s3://{bucket}/maps-test",
            "LIDAR_RELOC_MAP_STORE_ENDPOINT_URL": self.endpoint_url,
            "AWS_ACCESS_KEY_ID": ACCESS_KEY,
            "AWS_SECRET_ACCESS_KEY": SECRET_KEY,
            "AWS_DEFAULT_REGION": "us-east-1",
        }

    def stop(self) -> None:
        for process in self.processes:
            process.kill()
        for process in self.processes:
            with contextlib.suppress(subprocess.TimeoutExpired):
                process.wait(timeout=10)
        # Swift's servers fork a child each (workers = 1); the parent's SIGKILL leaves it: end them too.
        subprocess.run(["pkill", "-KILL", "-f", str(self.root / "etc")], capture_output=True, check=False)
        shutil.rmtree(self.root, ignore_errors=True)
