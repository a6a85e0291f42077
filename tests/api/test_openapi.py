"""openapi/openapi.json is what the app generates (regenerate with `lidar-reloc openapi`)."""

from __future__ import annotations

import json

from app.api.commands import DEFAULT_OPENAPI_PATH, render_openapi


def test_openapi_file_is_up_to_date():
    assert DEFAULT_OPENAPI_PATH.is_file(), "openapi/openapi.json missing: run `lidar-reloc openapi`"
    assert DEFAULT_OPENAPI_PATH.read_text() == render_openapi(), (
        "openapi/openapi.json is stale: run `lidar-reloc openapi`"
    )


def test_openapi_documents_every_route_with_its_errors():
    document = json.loads(DEFAULT_OPENAPI_PATH.read_text())
    paths = document["paths"]
    assert set(paths) == {
        "/v1/maps",
        "/v1/maps/{map_id}",
        "/v1/maps/{map_id}/panoramas",
        "/v1/maps/{map_id}/panoramas/{index}.png",
        "/v1/jobs/{job_id}",
        "/v1/maps/{map_id}/relocalize",
        "/v1/maps/{map_id}/adaptation",
        "/healthz",
        "/readyz",
        "/metrics",
    }
    relocalize = paths["/v1/maps/{map_id}/relocalize"]["post"]
    assert {"200", "401", "403", "404", "409", "413", "422", "503"} <= set(relocalize["responses"])
    assert "multipart/form-data" in relocalize["requestBody"]["content"]
    assert paths["/v1/maps"]["post"]["responses"].keys() >= {"202", "413", "422"}
    adaptation = paths["/v1/maps/{map_id}/adaptation"]["post"]
    assert adaptation["responses"].keys() >= {"202", "404", "409", "413", "422", "501"}
    assert "multipart/form-data" in adaptation["requestBody"]["content"]
    assert paths["/v1/maps/{map_id}"]["patch"]["responses"].keys() >= {"200", "404", "409", "422"}
    assert "HTTPBearer" in document["components"]["securitySchemes"]
    assert document["components"]["schemas"]["ErrorBody"]["required"] == ["code", "message"]


def test_openapi_states_the_frame_of_each_heading():
    """prior.heading_deg is in the map frame (counter-clockwise about its up axis from +x); a candidate's
    heading_deg is in its panorama's frame: the committed document says which is which (issue 17)."""
    schemas = json.loads(DEFAULT_OPENAPI_PATH.read_text())["components"]["schemas"]
    prior = schemas["Body_relocalize_v1_maps__map_id__relocalize_post"]["properties"]["prior"]["description"]
    for field in ("heading_deg:", "heading_tolerance_deg:"):
        text = prior.split(field, 1)[1]
        assert "counter-clockwise" in text and "map's up axis" in text, (field, prior)
    heading = prior.split("heading_deg:", 1)[1].split("; heading_tolerance_deg:")[0]
    assert "+x" in heading and "map frame" in heading, heading
    candidate = schemas["CandidateOut"]["properties"]["heading_deg"]["description"]
    assert "panorama's own frame" in candidate and "+x towards its +y" in candidate, candidate
    assert "counter-clockwise" not in candidate
