"""Two-stage 2D-2D matching of a query image against one map image (design: docs/decisions.md).

Positions are in full-resolution pixels of their image (pixel centres at integers); ``scale`` converts
full to working pixels (working = (full + 0.5) * scale - 0.5 per axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree
from sklearn.cluster import DBSCAN

from app.config import LocalizationConfig
from app.features.base import FeatureBackend, Features


@dataclass(frozen=True)
class MatchImage:
    """One side of a pair: full-resolution gray image, stage-1 working image, optional working features."""

    full: np.ndarray
    working: np.ndarray
    features: Features | None = None

    @property
    def scale_xy(self) -> np.ndarray:
        """(sx, sy) working / full size ratios."""
        return np.array(
            [self.working.shape[1] / self.full.shape[1], self.working.shape[0] / self.full.shape[0]]
        )

    @staticmethod
    def at_scale(full: np.ndarray, scale: float, features: Features | None = None) -> MatchImage:
        if abs(scale - 1.0) < 1e-9:
            return MatchImage(full, full, features)
        size = (max(1, round(full.shape[1] * scale)), max(1, round(full.shape[0] * scale)))
        return MatchImage(full, resize(full, size), features)


@dataclass(frozen=True)
class Matches:
    """Matches in full-resolution pixels: query_xy (M, 2), map_xy (M, 2), scores (M,), stage 1 or 2."""

    query_xy: np.ndarray
    map_xy: np.ndarray
    scores: np.ndarray
    stage: np.ndarray

    def __len__(self) -> int:
        return len(self.scores)

    def subset(self, index: np.ndarray) -> Matches:
        return Matches(self.query_xy[index], self.map_xy[index], self.scores[index], self.stage[index])

    @staticmethod
    def empty() -> Matches:
        return Matches(
            np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0,), np.float32), np.zeros((0,), np.int8)
        )

    @staticmethod
    def concatenate(parts: list[Matches]) -> Matches:
        if not parts:
            return Matches.empty()
        return Matches(
            *(
                np.concatenate([getattr(p, f) for p in parts])
                for f in ("query_xy", "map_xy", "scores", "stage")
            )
        )


@dataclass(frozen=True)
class Box:
    """Integer pixel box [x0, x1) x [y0, y1) in full-resolution pixels."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def width(self) -> int:
        return self.x1 - self.x0

    @property
    def height(self) -> int:
        return self.y1 - self.y0


@dataclass(frozen=True)
class Crop:
    """A crop of a full-resolution image, resized by ``zoom_xy`` (crop px per full px, per axis)."""

    image: np.ndarray
    box: Box
    zoom_xy: np.ndarray

    def to_full(self, xy: np.ndarray) -> np.ndarray:
        return (np.asarray(xy, np.float64) + 0.5) / self.zoom_xy - 0.5 + np.array([self.box.x0, self.box.y0])

    def from_full(self, xy: np.ndarray) -> np.ndarray:
        return (np.asarray(xy, np.float64) - np.array([self.box.x0, self.box.y0]) + 0.5) * self.zoom_xy - 0.5


def resize(image: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    shrinking = size_wh[0] * size_wh[1] < image.shape[0] * image.shape[1]
    return cv2.resize(image, size_wh, interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)


def working_to_full(xy: np.ndarray, scale_xy: np.ndarray) -> np.ndarray:
    return (np.asarray(xy, np.float64) + 0.5) / scale_xy - 0.5


def full_to_working(xy: np.ndarray, scale_xy: np.ndarray) -> np.ndarray:
    return (np.asarray(xy, np.float64) + 0.5) * scale_xy - 0.5


def bounding_box(points_xy: np.ndarray, width: int, height: int, margin_frac: float, margin_px: float) -> Box:
    low, high = points_xy.min(axis=0), points_xy.max(axis=0)
    margin = margin_frac * (high - low) + margin_px
    x0, y0 = np.floor(low - margin).astype(int)
    x1, y1 = np.ceil(high + margin).astype(int) + 1
    return Box(max(0, x0), max(0, y0), min(width, x1), min(height, y1))


def make_crop(full: np.ndarray, box: Box, zoom: float) -> Crop:
    size = (max(1, round(box.width * zoom)), max(1, round(box.height * zoom)))
    image = resize(full[box.y0 : box.y1, box.x0 : box.x1], size)
    return Crop(image, box, np.array([size[0] / box.width, size[1] / box.height]))


def largest_cluster(positions: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
    if len(positions) < max(min_samples, 1):
        return np.zeros(len(positions), bool)
    labels = DBSCAN(eps=eps, min_samples=min_samples).fit_predict(positions)
    clustered = labels[labels >= 0]
    if len(clustered) == 0:
        return np.zeros(len(positions), bool)
    return labels == np.bincount(clustered).argmax()


def match_features(
    backend: FeatureBackend,
    features_a: Features,
    image_a: np.ndarray,
    features_b: Features,
    image_b: np.ndarray,
    min_score: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xy_a (M, 2), xy_b (M, 2), scores (M,)) of the backend's matches scored >= ``min_score``."""
    pairs, scores = backend.match(
        features_a, (image_a.shape[1], image_a.shape[0]), features_b, (image_b.shape[1], image_b.shape[0])
    )
    if min_score is not None and len(pairs):
        keep = np.asarray(scores) >= min_score
        pairs, scores = pairs[keep], np.asarray(scores)[keep]
    if len(pairs) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0,), np.float32)
    return (
        features_a.keypoints[pairs[:, 0]].astype(np.float64),
        features_b.keypoints[pairs[:, 1]].astype(np.float64),
        np.asarray(scores, np.float32),
    )


def deduplicate(
    matches: Matches, query_scale_xy: np.ndarray, map_scale_xy: np.ndarray, radius_px: float
) -> Matches:
    """Drop matches within radius_px (working px, both sides jointly) of a better one; stage 1 wins ties."""
    if len(matches) < 2:
        return matches
    order = np.lexsort((matches.stage, -matches.scores))
    ordered = matches.subset(order)
    joint = np.hstack(
        [full_to_working(ordered.query_xy, query_scale_xy), full_to_working(ordered.map_xy, map_scale_xy)]
    )
    pairs = cKDTree(joint, balanced_tree=False).query_pairs(radius_px * np.sqrt(2.0), output_type="ndarray")
    drop = np.zeros(len(ordered), bool)
    drop[np.maximum(pairs[:, 0], pairs[:, 1])] = True  # the later (worse) of each close pair
    return ordered.subset(~drop)


def match_crops(
    backend: FeatureBackend, query_crop: Crop, view_crop: Crop, config: LocalizationConfig
) -> Matches:
    """Stage-2 matches of a query crop and a map crop (features extracted on each), in full pixels."""
    q_crop, m_crop, scores = match_features(
        backend,
        backend.extract(query_crop.image, config.crop_max_keypoints),
        query_crop.image,
        backend.extract_map(view_crop.image, config.crop_max_keypoints),
        view_crop.image,
        config.min_match_score,
    )
    return Matches(
        query_crop.to_full(q_crop), view_crop.to_full(m_crop), scores, np.full(len(scores), 2, np.int8)
    )


def two_stage_match(
    backend: FeatureBackend, query: MatchImage, view: MatchImage, config: LocalizationConfig
) -> Matches:
    """Stage-1 matches, then the largest cluster's crops matched again; empty when that cluster is small."""
    query_features = query.features
    if query_features is None:
        query_features = backend.extract(query.working, config.max_keypoints)
    view_features = view.features
    if view_features is None:
        view_features = backend.extract_map(view.working, config.max_keypoints)
    q_work, m_work, scores = match_features(
        backend, query_features, query.working, view_features, view.working, config.min_match_score
    )
    q_scale, m_scale = query.scale_xy, view.scale_xy
    stage1 = Matches(
        working_to_full(q_work, q_scale),
        working_to_full(m_work, m_scale),
        scores,
        np.ones(len(scores), np.int8),
    )
    upsample = config.stage1_upsample or 1.0  # None (the backend's default) is resolved by the Relocalizer
    if not config.two_stage:
        return deduplicate(stage1, q_scale, m_scale, config.dedup_px * upsample)
    cluster = largest_cluster(
        np.hstack([q_work, m_work]), config.cluster_eps_px * upsample, config.cluster_min_samples
    )
    if cluster.sum() < config.min_cluster_matches:
        return Matches.empty()
    query_box = bounding_box(
        stage1.query_xy[cluster],
        query.full.shape[1],
        query.full.shape[0],
        config.crop_margin_frac,
        config.crop_margin_px / q_scale.mean(),
    )
    view_box = bounding_box(
        stage1.map_xy[cluster],
        view.full.shape[1],
        view.full.shape[0],
        config.crop_margin_frac,
        config.crop_margin_px / m_scale.mean(),
    )
    # One zoom for both crops (the query back at full resolution), capped by crop_max_side_px.
    largest_side_working = max(
        query_box.width * q_scale[0],
        query_box.height * q_scale[1],
        view_box.width * m_scale[0],
        view_box.height * m_scale[1],
    )
    zoom = min(1.0 / q_scale.mean(), config.crop_max_side_px / max(largest_side_working, 1.0))
    query_crop = make_crop(query.full, query_box, zoom * q_scale.mean())
    view_crop = make_crop(view.full, view_box, zoom * m_scale.mean())
    stage2 = match_crops(backend, query_crop, view_crop, config)
    return deduplicate(Matches.concatenate([stage1, stage2]), q_scale, m_scale, config.dedup_px * upsample)
