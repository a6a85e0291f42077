"""Fixtures shared by every test package: the service database on SQLite and, where PostgreSQL's server
binaries are installed (Debian: postgresql), on a throwaway PostgreSQL server as well; an S3-compatible
map store where Debian's Swift servers and memcached are installed."""

from __future__ import annotations

import os
import uuid

import pytest
from postgres_server import ENV_URL, PostgresServer, drop_database, find_bindir, new_database
from s3_server import SwiftS3Server, missing_binaries


@pytest.fixture(scope="session")
def postgres_base_url():
    """URL (without database) of a PostgreSQL server: $LIDAR_RELOC_TEST_POSTGRES_URL, or one started here."""
    if os.environ.get(ENV_URL):
        yield os.environ[ENV_URL].rstrip("/")
        return
    bindir = find_bindir()
    if bindir is None:
        pytest.skip(
            "PostgreSQL server binaries not found (apt-get install postgresql, or set " + ENV_URL + ")"
        )
    server = PostgresServer(bindir).start()
    try:
        yield server.base_url
    finally:
        server.stop()


@pytest.fixture()
def postgres_url(postgres_base_url):
    """A fresh, empty database on the PostgreSQL server, dropped after the test."""
    name = new_database(postgres_base_url)
    yield f"{postgres_base_url}/{name}"
    drop_database(postgres_base_url, name)


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path):
    """The service database URL, once per engine: an SQLite file, then an empty PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'service.sqlite3'}"
    return request.getfixturevalue("postgres_url")


@pytest.fixture(scope="session")
def s3_server():
    """A throwaway Swift server with the s3api middleware (tests/s3_server.py), for the session."""
    missing = missing_binaries()
    if missing:
        pytest.skip(
            f"S3 map store tests need {', '.join(missing)} (Debian: apt-get install swift-proxy "
            "swift-object swift-container swift-account memcached; .ci/run installs them)"
        )
    server = SwiftS3Server().start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture()
def s3_store_env(s3_server):
    """The LIDAR_RELOC_MAP_STORE* and AWS_* variables of a map store in a fresh bucket of that server."""
    return s3_server.environment(f"maps-{uuid.uuid4().hex[:12]}")
