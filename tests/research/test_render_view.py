"""Render -> match -> PnP rounds (research/render_view.py) on renders of a textured street at known poses."""

from __future__ import annotations

import numpy as np
import pytest
from pose_scenes import street_database
from test_fine_stage import CAMERA, FACE_PX, query_at, street  # noqa: F401 (street is a fixture)

from app.config import LocalizationConfig
from app.features.classical import OpenCVBackend
from app.geometry import make_pose, pose_error
from app.localization.matching import MatchImage
from app.localization.pipeline import FineTrace, Relocalizer
from app.localization.views import level_camera_pose
from app.retrieval.query import preprocess_query
from research.render_view import PerspectiveRenderView, localize_in_rounds


def test_render_rounds_recover_the_pose(street):  # noqa: F811
    T_true, query, geometry, candidate = query_at(street, [1.5, -0.8, 1.6], (1.0, -0.15, 0.0))
    view = PerspectiveRenderView(
        street.projector, CAMERA, query.scale, street.panorama_pose[None], geometry.columns, FACE_PX
    )
    trace = FineTrace()
    result = localize_in_rounds(
        MatchImage(query.original_gray, query.gray),
        CAMERA,
        [candidate],
        view,
        street,
        OpenCVBackend("sift"),
        LocalizationConfig(),
        3,
        trace=trace,
    )
    assert result.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    # The first render is from the panorama's origin (1.8 m away); later rounds render at the estimate.
    assert len(trace.rounds) >= 2 and len(trace.pnp) == len(trace.rounds)
    assert trace.rounds[1][0].view.label == "render at estimate"
    assert result.candidates == [candidate]


@pytest.fixture(scope="module")
def street_db(tmp_path_factory):
    return street_database(tmp_path_factory.mktemp("db") / "street")


def test_render_rounds_from_retrieved_candidates_of_a_map_database(street_db):
    T_true = level_camera_pose(make_pose(np.eye(3), [1.0, 0.5, 1.6]), np.array([1.0, 0.1, 0.0]))
    image = street_db.projector().render_perspective(T_true, CAMERA).image
    relocalizer = Relocalizer(street_db, OpenCVBackend("sift"))
    query = preprocess_query(image, CAMERA, face_px=street_db.face_px, hec=street_db.hec)
    retrieval = relocalizer.retriever.retrieve(query)
    view = PerspectiveRenderView(
        street_db.projector(),
        CAMERA,
        query.scale,
        street_db.panorama_poses,
        retrieval.window_columns,
        street_db.face_px,
        street_db.hec,
    )
    trace = FineTrace()
    result = localize_in_rounds(
        MatchImage(query.original_gray, query.gray),
        CAMERA,
        retrieval.selected,
        view,
        street_db,
        relocalizer.matcher,
        relocalizer.config,
        2,
        trace=trace,
    )
    assert result.localized, result.reason
    dt, dr = pose_error(result.T_map_camera, T_true)
    assert dt < 0.1 and dr < 0.5, (dt, dr)
    assert len(trace.rounds) == 2 and len(trace.rounds[1]) == 1  # round 2: one render at the estimate


def test_research_evaluate_refuses_an_unknown_render_model_before_any_work():
    import typer

    from research.evaluate import research_relocalizer

    with pytest.raises(typer.BadParameter, match="render-model"):
        research_relocalizer("render", "adapted-ish", None, False, "xfeat")
