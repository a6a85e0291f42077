"""Two-stage matching on constructed images with a known pixel mapping; DBSCAN selection; crop mapping."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from app.config import LocalizationConfig
from app.features.classical import OpenCVBackend
from app.localization.matching import (
    Box,
    Matches,
    MatchImage,
    bounding_box,
    deduplicate,
    largest_cluster,
    make_crop,
    two_stage_match,
)

ZOOM = 3  # the map image has 1/3 of the hi-res texture's resolution; the query is a hi-res crop
QUERY_ORIGIN = np.array([420, 150])  # hi-res pixel of the query's top-left pixel


def texture(width: int, height: int, seed: int) -> np.ndarray:
    """Blobs at several scales with strong contrast: plenty of SIFT keypoints at any zoom."""
    rng = np.random.default_rng(seed)
    image = np.zeros((height, width), np.float32)
    for sigma in (2.0, 5.0, 12.0):
        image += cv2.GaussianBlur(rng.normal(0, 1, (height, width)).astype(np.float32), (0, 0), sigma) * sigma
    image = (image - image.min()) / (image.max() - image.min())
    return cv2.equalizeHist((image * 255).astype(np.uint8))


@pytest.fixture(scope="module")
def pair() -> tuple[MatchImage, MatchImage]:
    hires = texture(1440, 720, seed=0)
    map_full = cv2.resize(hires, (1440 // ZOOM, 720 // ZOOM), interpolation=cv2.INTER_AREA)
    query_full = hires[QUERY_ORIGIN[1] : QUERY_ORIGIN[1] + 450, QUERY_ORIGIN[0] : QUERY_ORIGIN[0] + 900]
    return MatchImage.at_scale(query_full, 1.0 / ZOOM), MatchImage.at_scale(map_full, 1.0)


def query_to_map(query_xy: np.ndarray) -> np.ndarray:
    """Ground truth: where a query full-resolution pixel lies in the map image."""
    return (query_xy + QUERY_ORIGIN + 0.5) / ZOOM - 0.5


def test_two_stage_matches_land_where_the_truth_says(pair):
    query, view = pair
    # A small keypoint budget: stage 1 spends it on the whole map image, stage 2 on the overlap.
    config = LocalizationConfig(max_keypoints=300)
    matches = two_stage_match(OpenCVBackend("sift"), query, view, config)
    errors = np.linalg.norm(query_to_map(matches.query_xy) - matches.map_xy, axis=1)
    for stage in (1, 2):
        assert (matches.stage == stage).sum() >= 30
        assert np.median(errors[matches.stage == stage]) < 0.5  # map pixels
    # Stage 2 spends the budget on the overlap at the query's full resolution: it adds matches that stage 1
    # (deduplicated the same way) does not have.
    single = two_stage_match(OpenCVBackend("sift"), query, view, replace(config, two_stage=False))
    assert (single.stage == 1).all()
    assert len(matches) > 1.3 * len(single)


def test_unrelated_images_are_discarded(pair):
    query, _ = pair
    other = MatchImage.at_scale(texture(480, 240, seed=5), 1.0)
    config = LocalizationConfig()
    assert len(two_stage_match(OpenCVBackend("sift"), query, other, config)) == 0
    # The same images with a tiny minimum cluster are kept: the discard is what made it empty.
    kept = two_stage_match(
        OpenCVBackend("sift"), query, other, replace(config, min_cluster_matches=1, cluster_min_samples=1)
    )
    assert len(kept) > 0


def test_largest_cluster_picks_the_dense_group():
    rng = np.random.default_rng(0)
    dense = rng.normal([100, 100, 300, 50], 5.0, (40, 4))
    small = rng.normal([400, 50, 20, 200], 5.0, (12, 4))
    scattered = rng.uniform(0, 500, (30, 4))
    positions = np.vstack([small, scattered, dense])
    mask = largest_cluster(positions, eps=20.0, min_samples=4)
    assert mask[-40:].mean() > 0.95
    assert not mask[:12].any()
    assert mask[12:42].mean() < 0.1


def test_largest_cluster_of_noise_is_empty():
    positions = np.random.default_rng(1).uniform(0, 5000, (30, 4))
    assert not largest_cluster(positions, eps=20.0, min_samples=4).any()
    assert not largest_cluster(np.zeros((2, 4)), eps=20.0, min_samples=4).any()


def test_bounding_box_margin_and_clipping():
    box = bounding_box(
        np.array([[10.0, 20.0], [50.0, 60.0]]), width=55, height=100, margin_frac=0.25, margin_px=2.0
    )
    assert box == Box(0, 8, 55, 73)  # x: 10-12 -> clipped to 0, 50+12 -> clipped to 55; y: 20-12, 60+12+1


@pytest.mark.parametrize("zoom", [0.37, 1.0, 2.5])
def test_crop_coordinates_round_trip_and_hit_the_same_content(zoom):
    image = np.zeros((300, 400), np.uint8)
    spot = np.array([231.0, 117.0])
    image[int(spot[1]) - 3 : int(spot[1]) + 4, int(spot[0]) - 3 : int(spot[0]) + 4] = 255
    crop = make_crop(image, Box(150, 60, 331, 241), zoom)
    xy = np.random.default_rng(2).uniform(0, 300, (20, 2))
    assert np.allclose(crop.to_full(crop.from_full(xy)), xy)
    # The bright square's centroid in the crop maps back onto its centre in the full image.
    ys, xs = np.nonzero(crop.image > 0)
    weights = crop.image[ys, xs].astype(np.float64)
    centroid = np.array([(xs * weights).sum(), (ys * weights).sum()]) / weights.sum()
    assert np.linalg.norm(crop.to_full(centroid) - spot) < 0.1 + 0.5 / zoom


def test_deduplicate_keeps_the_better_of_close_matches():
    matches = Matches(
        query_xy=np.array([[10.0, 10.0], [10.5, 10.3], [200.0, 10.0], [10.2, 10.1]]),
        map_xy=np.array([[5.0, 5.0], [5.2, 5.1], [90.0, 5.0], [50.0, 50.0]]),
        scores=np.array([0.5, 0.9, 0.7, 0.8], np.float32),
        stage=np.array([1, 2, 1, 2], np.int8),
    )
    kept = deduplicate(matches, np.ones(2), np.ones(2), radius_px=2.0)
    # 0 and 1 agree on both sides (1 scores higher); 3 shares the query pixel but not the map pixel.
    assert sorted(kept.scores.tolist()) == pytest.approx([0.7, 0.8, 0.9])


def test_min_match_score_drops_the_low_scored_matches_of_both_stages(pair):
    query, view = pair
    config = LocalizationConfig(max_keypoints=300)
    every = two_stage_match(OpenCVBackend("sift"), query, view, config)
    cut = float(np.median(every.scores))
    kept = two_stage_match(OpenCVBackend("sift"), query, view, replace(config, min_match_score=cut))
    assert len(kept) > 0 and kept.scores.min() >= cut
    assert len(kept) < len(every)
    for stage in (1, 2):  # the filter applies to both stages, and what it keeps is still right
        assert (kept.stage == stage).any()
        errors = np.linalg.norm(
            query_to_map(kept.query_xy[kept.stage == stage]) - kept.map_xy[kept.stage == stage], axis=1
        )
        assert np.median(errors) < 0.5


class _SideRecordingSift(OpenCVBackend):
    """SIFT that records the shape of every image each side describes."""

    def __init__(self) -> None:
        super().__init__("sift")
        self.sides: dict[str, list[tuple[int, int]]] = {"query": [], "map": []}

    def extract(self, image_gray_u8, max_keypoints=2048):
        self.sides["query"].append(image_gray_u8.shape)
        return super().extract(image_gray_u8, max_keypoints)

    def extract_map(self, image_gray_u8, max_keypoints=2048):
        self.sides["map"].append(image_gray_u8.shape)
        return super().extract(image_gray_u8, max_keypoints)


def test_map_images_and_their_crops_are_described_by_the_map_side(pair):
    """Both stages describe the map image (and its crop) with extract_map, the query with extract: an
    asymmetric model's map extractor never sees a camera image."""
    query, view = pair
    backend = _SideRecordingSift()
    matches = two_stage_match(backend, query, view, LocalizationConfig(max_keypoints=300))
    assert (matches.stage == 2).any()
    assert backend.sides["map"][0] == view.working.shape and len(backend.sides["map"]) == 2
    assert backend.sides["query"][0] == query.working.shape and len(backend.sides["query"]) == 2
