"""Fixtures shared by every test package: the service database on SQLite and, where PostgreSQL's server
binaries are installed (Debian: postgresql), on a throwaway PostgreSQL server as well."""

from __future__ import annotations

import os

import pytest
from postgres_server import ENV_URL, PostgresServer, drop_database, find_bindir, new_database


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
