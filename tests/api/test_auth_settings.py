"""API keys (hashed, roles, file and environment forms), the access policy, settings from the environment,
and the serve command's refusal to expose an unauthenticated service."""

from __future__ import annotations

import hashlib
import subprocess
import sys

import httpx
import pytest
from service_server import REPO_ROOT, ServerProcess, service_env

from app.api.auth import KeyConfigError, KeyStore, Role, hash_key, required_role
from app.api.commands import is_loopback
from app.settings import Settings


def test_keys_from_environment_and_file_are_kept_hashed(tmp_path):
    keys_file = tmp_path / "keys.txt"
    keys_file.write_text(
        f"# operators\noperator:sha256:{hash_key('file-operator-key')}  # hashed on disk\n"
        "robot:file-robot-key\n\n"
    )
    store = KeyStore.from_config("operator:env-operator-key, robot:env-robot-key", keys_file)
    assert store.enabled
    assert store.role_of("env-operator-key") is Role.operator
    assert store.role_of("env-robot-key") is Role.robot
    assert store.role_of("file-operator-key") is Role.operator
    assert store.role_of("file-robot-key") is Role.robot
    assert (
        store.role_of("env-robot-key ") is None
        and store.role_of("") is None
        and store.role_of("nope") is None
    )
    stored = store._keys
    assert "env-robot-key" not in repr(stored)  # only digests are kept
    assert hashlib.sha256(b"env-robot-key").digest() in [key.digest for key in stored]


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("operator", "role:key"),
        ("admin:abcdefghij", "unknown role 'admin'"),
        ("robot:short", "shorter than 8"),
        ("robot:sha256:abcd", "64 hex digits"),
    ],
)
def test_malformed_key_entries_are_refused_without_echoing_the_key(value, words):
    with pytest.raises(KeyConfigError) as error:
        KeyStore.from_config(value, None)
    assert words in str(error.value) and "LIDAR_RELOC_API_KEYS entry 1" in str(error.value)
    assert "abcdefghij" not in str(error.value)


def test_missing_keys_file_names_the_file(tmp_path):
    with pytest.raises(KeyConfigError, match="keys.txt: cannot read keys file"):
        KeyStore.from_config("", tmp_path / "keys.txt")


def test_access_policy_and_roles():
    assert required_role("POST", "/v1/maps") is Role.operator
    assert required_role("DELETE", "/v1/maps/abc") is Role.operator
    assert required_role("POST", "/v1/maps/abc/relocalize") is Role.robot
    assert required_role("GET", "/v1/jobs/abc") is Role.robot
    assert required_role("GET", "/v1/maps/abc/panoramas/0.png") is Role.robot
    for open_path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
        assert required_role("GET", open_path) is None
    assert Role.operator.allows(Role.robot) and Role.operator.allows(Role.operator)
    assert Role.robot.allows(Role.robot) and not Role.robot.allows(Role.operator)


def test_settings_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("LIDAR_RELOC_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("LIDAR_RELOC_MAX_IMAGE_BYTES", "1234")
    monkeypatch.setenv("LIDAR_RELOC_MAX_CONCURRENT_RELOCALIZATIONS", "3")
    monkeypatch.setenv("LIDAR_RELOC_BACKEND", "orb")
    settings = Settings()
    assert (settings.max_image_bytes, settings.max_concurrent_relocalizations, settings.backend) == (
        1234,
        3,
        "orb",
    )
    assert settings.resolved_database_url == f"sqlite:///{tmp_path.resolve()}/lidar_reloc.sqlite3"
    monkeypatch.setenv("LIDAR_RELOC_BACKEND", "magic")
    with pytest.raises(ValueError, match="unknown feature backend"):
        Settings()


def test_feature_model_of_new_maps(monkeypatch, tmp_path):
    from app.features import GENERAL_MODEL_DIR

    assert Settings().feature_model == "general"
    assert Settings().new_map_model_dir("xfeat") == GENERAL_MODEL_DIR
    assert Settings().new_map_model_dir("sift") is None  # no model folder for the other backends
    monkeypatch.setenv("LIDAR_RELOC_FEATURE_MODEL", "bundled")
    assert Settings().new_map_model_dir("xfeat") is None
    monkeypatch.setenv("LIDAR_RELOC_FEATURE_MODEL", str(tmp_path))
    with pytest.raises(ValueError, match="no model folder with a manifest.json"):
        Settings()


def test_loopback_detection():
    assert (
        is_loopback("127.0.0.1")
        and is_loopback("::1")
        and is_loopback("localhost")
        and is_loopback("127.3.4.5")
    )
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4") and not is_loopback("example.org")


def test_serve_refuses_a_public_address_without_keys(tmp_path):
    env = service_env()
    env.pop("LIDAR_RELOC_API_KEYS")
    command = [
        sys.executable,
        "-m",
        "app.cli",
        "serve",
        "--host",
        "0.0.0.0",
        "--port",
        "1",
        "--data-dir",
        str(tmp_path),
    ]
    result = subprocess.run(
        command, cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=120, check=False
    )
    assert result.returncode == 2
    assert "refusing to listen on 0.0.0.0 without API keys" in result.stderr
    assert not (tmp_path / "lidar_reloc.sqlite3").exists()  # refused before touching the data dir


def test_loopback_without_keys_warns_and_serves_unauthenticated(tmp_path):
    env = service_env()
    env.pop("LIDAR_RELOC_API_KEYS")
    server = ServerProcess(tmp_path / "data", env).start()
    try:
        response = httpx.get(f"{server.url}/v1/maps")
        assert response.status_code == 200 and response.json() == {"maps": []}
    finally:
        server.stop()
    assert "no API keys configured: authentication is off" in server.log()
