"""Heading voting: known headings recovered from constructed matches, and the retriever's window choice."""

from dataclasses import replace

import numpy as np
import pytest

from app.config import RetrievalConfig
from app.features.base import Features
from app.io.types import PinholeCamera
from app.projection.hec import panorama_pixels_to_directions
from app.retrieval.heading import (
    column_azimuths_deg,
    mutual_nearest_neighbours,
    nearest_window,
    query_azimuth_offsets_deg,
    vote_heading,
)
from app.retrieval.index import MapKeypoints
from app.retrieval.query import QueryImage
from app.retrieval.retriever import Retriever
from app.retrieval.windows import geometry_for_camera

FACE = 64


def unit_rows(rng, n, dim=32):
    d = rng.normal(size=(n, dim)).astype(np.float32)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("hec", [True, False])
def test_face_centres_have_the_faces_azimuths(hec):
    # Faces left to right: front (+x, 0 deg), right (-y, -90), back (180), left (+y, 90).
    centres = np.array([0.5, 1.5, 2.5, 3.5]) * FACE - 0.5
    azimuths = column_azimuths_deg(centres, FACE, hec)
    difference = np.mod(azimuths - np.array([0.0, -90.0, 180.0, 90.0]) + 180.0, 360.0) - 180.0
    np.testing.assert_allclose(difference, 0.0, atol=1e-6)
    # Any row of a column has the column's azimuth.
    columns = np.full(FACE, 37.0)
    directions = panorama_pixels_to_directions(columns, np.arange(FACE, dtype=float), FACE, hec)
    np.testing.assert_allclose(
        np.degrees(np.arctan2(directions[:, 1], directions[:, 0])),
        column_azimuths_deg(columns, FACE, hec),
        atol=1e-6,
    )


def test_mutual_nearest_neighbours_are_mutual():
    rng = np.random.default_rng(0)
    reference = unit_rows(rng, 50)
    query = np.concatenate([reference[[3, 7, 9]], reference[[3]]])  # row 3 twice: only one can be mutual
    rows, cols = mutual_nearest_neighbours(query, reference)
    assert set(zip(rows.tolist(), cols.tolist(), strict=True)) <= {(0, 3), (1, 7), (2, 9), (3, 3)}
    assert {1, 2} <= set(rows.tolist()) and len(rows) == 3


def test_mutual_nearest_neighbours_follow_argmax_both_ways_ties_included():
    rng = np.random.default_rng(1)
    for n_query, n_reference, levels in ((300, 700, None), (200, 400, 3), (64, 64, 1)):
        query, reference = unit_rows(rng, n_query), unit_rows(rng, n_reference)
        if levels is not None:  # coarse descriptors: many equal similarities, in rows and in columns
            query, reference = np.round(query * levels) / levels, np.round(reference * levels) / levels
        similarity = query @ reference.T
        forward, backward = np.argmax(similarity, axis=1), np.argmax(similarity, axis=0)
        expected = np.flatnonzero(backward[forward] == np.arange(n_query))
        rows, cols = mutual_nearest_neighbours(query, reference)
        np.testing.assert_array_equal(rows, expected)
        np.testing.assert_array_equal(cols, forward[expected])
        assert len(rows) > 0


def constructed_matches(rng, heading_deg, n_inliers, n_outliers, camera):
    """Map keypoints around the circle; the query sees the ones within its field of view from heading_deg
    (inliers, same descriptors plus noise), plus outliers: random descriptors at random positions."""
    azimuths = rng.uniform(-180, 180, 2000)
    elevations = rng.uniform(-10, 10, 2000)
    map_descriptors = unit_rows(rng, 2000)
    offset = np.mod(heading_deg - azimuths + 180, 360) - 180  # right of the optical axis: positive
    visible = np.flatnonzero(np.abs(offset) < 35)[:n_inliers]
    x = camera.cx + camera.fx * np.tan(np.radians(offset[visible]))
    seen = map_descriptors[visible] + 0.05 * rng.normal(size=(len(visible), 32)).astype(np.float32)
    query_x = np.r_[x, rng.uniform(0, camera.width - 1, n_outliers)]
    query_descriptors = np.concatenate([seen, unit_rows(rng, n_outliers)])
    query_descriptors /= np.linalg.norm(query_descriptors, axis=1, keepdims=True)
    query_elevations = np.r_[
        elevations[visible] + rng.normal(0, 1, len(visible)), rng.uniform(-10, 10, n_outliers)
    ]
    keypoints = np.column_stack([query_x, np.zeros(len(query_x))])
    return (
        query_descriptors,
        query_azimuth_offsets_deg(keypoints, camera),
        query_elevations,
        map_descriptors,
        azimuths,
        elevations,
        len(visible),
    )


@pytest.mark.parametrize("heading", [-179.0, -90.0, 0.0, 41.0, 179.5])
def test_vote_recovers_a_known_heading_among_outliers(heading):
    rng = np.random.default_rng(int(heading * 10) % 1000)
    camera = PinholeCamera(200, 60, 140.0, 140.0, 99.5, 29.5)  # 71 deg wide
    *arrays, n_visible = constructed_matches(rng, heading, 60, 240, camera)
    vote = vote_heading(*arrays, bin_deg=4.0, elevation_tolerance_deg=6.0)
    assert abs(np.mod(vote.heading_deg - heading + 180, 360) - 180) < 1.0
    assert vote.votes >= 0.9 * n_visible  # nearly every inlier lands in the peak
    assert vote.votes < 0.5 * vote.n_matches + n_visible  # outliers scatter


def test_elevation_tolerance_keeps_other_heights_from_voting():
    rng = np.random.default_rng(3)
    camera = PinholeCamera(200, 60, 140.0, 140.0, 99.5, 29.5)
    q_desc, q_off, q_elev, m_desc, m_az, m_elev, n_visible = constructed_matches(rng, 30.0, 60, 0, camera)
    assert vote_heading(q_desc, q_off, q_elev, m_desc, m_az, m_elev, 4.0, 6.0).votes >= 0.9 * n_visible
    lifted = vote_heading(q_desc, q_off, q_elev + 20.0, m_desc, m_az, m_elev, 4.0, 6.0)
    assert lifted.votes == 0 and lifted.n_matches == 0


def test_nearest_window_wraps_and_respects_allowed():
    azimuths = np.array([0.0, -90.0, 180.0, 90.0])
    assert nearest_window(azimuths, -175.0) == 2
    assert nearest_window(azimuths, 100.0) == 3
    assert nearest_window(azimuths, 100.0, np.array([True, True, False, False])) == 0


def test_retriever_faces_the_window_the_query_sees():
    """A map of panoramas with keypoints all around; the query is a camera at panorama 2 looking at a known
    heading. Heading voting picks the window centred on that heading (within one window stride) and ranks
    the panorama the query stands at first."""
    rng = np.random.default_rng(11)
    n_panoramas, per_panorama, heading = 5, 400, 130.0
    columns = rng.uniform(0, 4 * FACE, n_panoramas * per_panorama)
    elevations = rng.uniform(-8, 8, n_panoramas * per_panorama)
    descriptors = unit_rows(rng, n_panoramas * per_panorama)
    offsets = np.arange(n_panoramas + 1) * per_panorama
    poses = np.tile(np.eye(4), (n_panoramas, 1, 1))
    poses[:, 0, 3] = 3.0 * np.arange(n_panoramas)
    camera = PinholeCamera(64, 48, 32.0, 32.0, 31.5, 23.5)  # 90 deg
    span = slice(offsets[2], offsets[3])
    azimuths = column_azimuths_deg(columns[span], FACE, True)
    offset = np.mod(heading - azimuths + 180, 360) - 180
    visible = np.abs(offset) < 40
    x = camera.cx + camera.fx * np.tan(np.radians(offset[visible]))
    y = camera.cy - camera.fy * np.tan(np.radians(elevations[span][visible]))
    seen = descriptors[span][visible] + 0.05 * rng.normal(size=(int(visible.sum()), 32)).astype(np.float32)
    features = Features(np.column_stack([x, y]).astype(np.float32), np.ones(len(x), np.float32), seen)

    class Source:
        panorama_poses = poses
        face_px = FACE
        hec = True
        retrieval_config = RetrievalConfig(vocabulary_size=8, kmeans_iterations=5, top_k_prime=3)
        elevation_coverage = (np.arange(-90.0, 91.0), np.ones(180))

        def map_keypoints(self):
            return MapKeypoints(columns, elevations, descriptors, offsets)

        def stored_window_index(self):
            return None

    class Fixed:
        name = "fixed"

        def extract(self, image, max_keypoints=2048):  # noqa: ARG002 (FeatureBackend protocol)
            return features

        extract_map = extract

    query = QueryImage(np.zeros((48, 64), np.uint8), camera, 1.0, camera, np.zeros((48, 64), np.uint8))
    config = Source.retrieval_config
    voted = Retriever(Source(), Fixed(), config).retrieve(query)
    geometry = geometry_for_camera(camera, FACE, True, config)
    best = voted.ranked[0]
    assert best.panorama_id == 2
    centre = column_azimuths_deg(np.array([geometry.centre_columns()[best.window]]), FACE, True)[0]
    assert (
        abs(np.mod(centre - heading + 180, 360) - 180) <= 360 * geometry.stride_px / geometry.panorama_width
    )
    assert best.score == pytest.approx(np.count_nonzero(visible) / len(x), abs=0.1)  # the vote fraction
    off = Retriever(Source(), Fixed(), replace(config, heading_vote=False)).retrieve(query)
    assert [c.score for c in off.ranked] != [c.score for c in voted.ranked]  # the switch switches
