"""The monitoring kit in docker/: every metric and label value the Prometheus alert rules and the Grafana
dashboard query exists in a running service's /metrics, the rules and panels are well-formed, and the compose
file mounts exactly these files."""

from __future__ import annotations

import json
import re
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families
from service_server import ROBOT_KEY
from service_street import QUERY_CAMERA, query_pose

from app.client import LidarRelocClient, encode_png
from app.mapdb import MapDatabase

DOCKER = Path(__file__).resolve().parents[2] / "docker"
METRIC = re.compile(r"\b(lidar_reloc_[a-z_]+)(\{[^}]*\})?")
MATCHER = re.compile(r'(\w+)\s*(=~|!=|=)\s*"([^"]*)"')


def alert_rules() -> list[dict]:
    groups = yaml.safe_load((DOCKER / "prometheus" / "alerts.yml").read_text())["groups"]
    return [rule for group in groups for rule in group["rules"]]


def dashboard_exprs() -> list[str]:
    dashboard = json.loads((DOCKER / "grafana" / "lidar-reloc.json").read_text())
    return [target["expr"] for panel in dashboard["panels"] for target in panel["targets"]]


@pytest.fixture(scope="module")
def samples(served) -> list:
    """Every sample of /metrics after a global and a tracked relocalization (so every series exists)."""
    server, seed = served
    database = MapDatabase.load(seed.data_dir / "maps" / seed.map_id / "db")
    truth = query_pose(12.6)
    png = encode_png(database.projector().render_perspective(truth, QUERY_CAMERA).image_u8)
    with LidarRelocClient(server.url, ROBOT_KEY) as robot:
        assert robot.relocalize(seed.map_id, png, QUERY_CAMERA).status == "localized"
        guess = {"pose": np.asarray(truth).tolist(), "radius_m": 3.0}
        assert robot.relocalize(seed.map_id, png, QUERY_CAMERA, prior=guess).mode == "tracking"
    text = httpx.get(f"{server.url}/metrics").text
    return [sample for family in text_string_to_metric_families(text) for sample in family.samples]


def selectors(expressions: list[str]) -> list[tuple[str, dict[str, tuple[str, str]]]]:
    found = []
    for expression in expressions:
        for name, labels in METRIC.findall(expression):
            found.append((name, {k: (op, v) for k, op, v in MATCHER.findall(labels)}))
    return found


def test_alert_rules_are_well_formed_and_cover_what_operators_page_on():
    rules = alert_rules()
    assert {r["alert"] for r in rules} >= {
        "LidarRelocDown",
        "LidarRelocNotReady",
        "LidarReloc5xxRate",
        "LidarRelocLatencyOverBudget",
        "LidarRelocJobFailed",
    }
    for rule in rules:
        assert rule["expr"].strip() and rule["labels"]["severity"] in ("critical", "warning")
        assert rule["annotations"]["summary"]
        assert rule["expr"].count("(") == rule["expr"].count(")"), rule["alert"]


@pytest.mark.parametrize("source", ["alerts", "dashboard"])
def test_every_queried_metric_and_label_value_exists_in_metrics(samples, source):
    expressions = [r["expr"] for r in alert_rules()] if source == "alerts" else dashboard_exprs()
    queried = selectors(expressions)
    assert len({name for name, _ in queried}) >= 5, queried
    for name, matchers in queried:
        series = [s for s in samples if s.name == name]
        assert series, f"{source}: {name} is not in /metrics"
        for label, (op, value) in matchers.items():
            values = {s.labels.get(label) for s in series}
            assert None not in values, f"{source}: {name} has no label {label}"
            if op == "=":
                assert value in values, f"{source}: {name}{{{label}={value!r}}} not in {values}"
            elif op == "=~":
                assert any(re.fullmatch(value, v) for v in values), f"{source}: {name}{{{label}=~{value!r}}}"


def test_compose_mounts_the_kit():
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    mounted = [
        volume.split(":")[0]
        for service in ("prometheus", "grafana")
        for volume in compose["services"][service]["volumes"]
    ]
    assert all((DOCKER / path).resolve().is_file() for path in mounted), mounted
    assert {"./prometheus/alerts.yml", "./grafana/lidar-reloc.json"} <= set(mounted)
    scrape = yaml.safe_load((DOCKER / "prometheus" / "prometheus.yml").read_text())
    assert scrape["scrape_configs"][0]["static_configs"][0]["targets"] == ["lidar-reloc:8000"]


def test_the_scaled_profile_runs_replicas_and_workers_on_postgresql_behind_the_balancer():
    compose = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    services = compose["services"]
    scaled = {name for name, service in services.items() if "scaled" in service.get("profiles", [])}
    assert scaled == {"postgres", "api", "worker", "balancer"}
    assert services["api"]["command"][:3] == ["lidar-reloc", "serve", "--no-worker"]
    assert services["worker"]["command"] == ["lidar-reloc", "worker"]
    for name in ("api", "worker"):
        url = services[name]["environment"]["LIDAR_RELOC_DATABASE_URL"]
        assert url.startswith("postgresql+psycopg://") and "@postgres:" in url
        assert services[name]["depends_on"]["postgres"]["condition"] == "service_healthy"
        assert services[name]["volumes"] == ["lidar-reloc-maps:/data"]  # one shared map store
    mounts = [volume.split(":")[0] for volume in services["balancer"]["volumes"]]
    assert all((DOCKER / path).resolve().is_file() for path in mounts), mounts
    config = (DOCKER / "nginx" / "scaled.conf").read_text()
    assert "server api:8000" in config and "proxy_pass http://lidar_reloc_api" in config


def test_the_s3_override_gives_replicas_and_workers_a_bucket_instead_of_the_shared_volume():
    base = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    override = yaml.safe_load((DOCKER / "compose.s3.yaml").read_text())["services"]
    assert override["s3"]["profiles"] == ["scaled"]
    for name in ("api", "worker"):
        environment = override[name]["environment"]
        assert environment["LIDAR_RELOC_MAP_STORE"].startswith("s3://")
        assert environment["LIDAR_RELOC_MAP_STORE_ENDPOINT_URL"] == "http://s3:8080"
        assert {"AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY"} <= set(environment)
        # compose merges volumes by target: /data becomes each container's own, not the shared one
        assert [v.split(":")[-1] for v in base[name]["volumes"]] == ["/data"]
        assert override[name]["volumes"] == ["/data"]
        assert override[name]["depends_on"]["s3"]["condition"] == "service_healthy"
