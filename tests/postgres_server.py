"""A throwaway PostgreSQL server for the tests: Debian's (or any) server binaries, a cluster in a temporary
directory, listening on a free loopback port; gone when stopped. Root runs it as the ``postgres`` user."""

from __future__ import annotations

import getpass
import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from pathlib import Path

ENV_URL = "LIDAR_RELOC_TEST_POSTGRES_URL"  # an existing server's URL (database created and dropped per test)


def find_bindir() -> Path | None:
    """The directory of initdb / pg_ctl: pg_config's, else the newest /usr/lib/postgresql/*/bin."""
    pg_config = shutil.which("pg_config")
    candidates = []
    if pg_config:
        out = subprocess.run([pg_config, "--bindir"], capture_output=True, text=True, check=False)
        candidates.append(Path(out.stdout.strip()))
    candidates += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    for directory in candidates:
        if (directory / "initdb").is_file() and (directory / "pg_ctl").is_file():
            return directory
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class PostgresServer:
    def __init__(self, bindir: Path) -> None:
        # Its own directory under /tmp: pytest's are private to the user, and the server may run as postgres.
        self.root, self.bindir = Path(tempfile.mkdtemp(prefix="lidar-reloc-pg-")), Path(bindir)
        self.data = self.root / "cluster"
        self.port = _free_port()
        self._as_user: list[str] = []
        self.user = getpass.getuser()
        if os.geteuid() == 0:  # initdb refuses root: run the server as the postgres account
            account = pwd.getpwnam("postgres")
            self.user = "postgres"
            self._as_user = ["runuser", "-u", "postgres", "--"]
            os.chown(self.root, account.pw_uid, account.pw_gid)

    def _run(self, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [*self._as_user, *args], capture_output=True, text=True, check=True, timeout=120
        )

    def start(self) -> PostgresServer:
        self._run(
            str(self.bindir / "initdb"), "-D", str(self.data), "-A", "trust", "-U", self.user, "-E", "UTF8"
        )
        options = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c fsync=off"
        self._run(
            str(self.bindir / "pg_ctl"),
            "-D",
            str(self.data),
            "-o",
            options,
            "-w",
            "-t",
            "60",
            "-l",
            str(self.root / "server.log"),
            "start",
        )
        return self

    def stop(self) -> None:
        if self.data.exists():
            subprocess.run(
                [
                    *self._as_user,
                    str(self.bindir / "pg_ctl"),
                    "-D",
                    str(self.data),
                    "-m",
                    "immediate",
                    "stop",
                ],
                capture_output=True,
                check=False,
                timeout=60,
            )
        shutil.rmtree(self.root, ignore_errors=True)

    @property
    def base_url(self) -> str:
        return f"postgresql+psycopg://{self.user}@127.0.0.1:{self.port}"


def admin_execute(base_url: str, statement: str) -> None:
    """One statement outside a transaction (CREATE / DROP DATABASE) on the server's postgres database."""
    import sqlalchemy as sa

    engine = sa.create_engine(f"{base_url}/postgres", isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as connection:
            connection.execute(sa.text(statement))
    finally:
        engine.dispose()


def new_database(base_url: str) -> str:
    name = f"t_{uuid.uuid4().hex[:12]}"
    admin_execute(base_url, f'CREATE DATABASE "{name}"')
    return name


def drop_database(base_url: str, name: str) -> None:
    for _ in range(20):  # a just-stopped service may still hold a connection for a moment
        try:
            admin_execute(base_url, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
            return
        except Exception:  # noqa: BLE001
            time.sleep(0.25)
