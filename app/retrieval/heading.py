"""Heading voting: which way the query looks from a candidate panorama (docs/decisions.md)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.io.types import PinholeCamera
from app.projection.hec import panorama_pixels_to_directions


@dataclass(frozen=True)
class HeadingVote:
    votes: int  # matches in the histogram's peak (three adjacent bins)
    heading_deg: float  # the optical axis' azimuth in the panorama frame (from +x towards +y)
    n_matches: int  # mutual nearest-neighbour matches allowed to vote


def column_azimuths_deg(columns: np.ndarray, face_px: int, hec: bool) -> np.ndarray:
    """Azimuth (deg, 0 = +x forward, 90 = +y left) of panorama columns (the same on every row)."""
    columns = np.asarray(columns, np.float64)
    rows = np.full(columns.shape, 0.5 * face_px - 0.5)
    directions = panorama_pixels_to_directions(columns, rows, face_px, hec)
    return np.degrees(np.arctan2(directions[:, 1], directions[:, 0]))


def query_azimuth_offsets_deg(keypoints: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Horizontal angle (deg) of each query keypoint from the optical axis, positive to the right."""
    return np.degrees(np.arctan((np.asarray(keypoints, np.float64)[:, 0] - camera.cx) / camera.fx))


def mutual_nearest_neighbours(query: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(query rows, reference rows) of mutual nearest neighbours by inner product (unit descriptors)."""
    if len(query) == 0 or len(reference) == 0:
        return np.zeros((0,), np.int64), np.zeros((0,), np.int64)
    similarity = query @ reference.T
    forward = np.argmax(similarity, axis=1)
    # A mutual pair holds its column's maximum; only those columns get the (slow, strided) column argmax.
    column_best = similarity.max(axis=0)
    rows = np.flatnonzero(similarity[np.arange(len(query)), forward] == column_best[forward])
    cols = forward[rows]
    backward = np.argmax(similarity[:, cols], axis=0)  # argmax's first-row rule, as over every column
    mutual = backward == rows
    return rows[mutual], cols[mutual]


def vote_heading(
    query_descriptors: np.ndarray,
    query_offsets_deg: np.ndarray,
    query_elevations_deg: np.ndarray,
    map_descriptors: np.ndarray,
    map_azimuths_deg: np.ndarray,
    map_elevations_deg: np.ndarray,
    bin_deg: float,
    elevation_tolerance_deg: float,
) -> HeadingVote:
    """The heading most mutual-NN matches of similar elevation agree on: map azimuth + query offset, peak
    of three adjacent ``bin_deg`` bins (a heading on a bin edge is not split)."""
    rows, cols = mutual_nearest_neighbours(query_descriptors, map_descriptors)
    same_height = np.abs(query_elevations_deg[rows] - map_elevations_deg[cols]) <= elevation_tolerance_deg
    rows, cols = rows[same_height], cols[same_height]
    n_bins = max(3, round(360.0 / bin_deg))
    if len(rows) == 0:
        return HeadingVote(0, 0.0, 0)
    headings = np.mod(map_azimuths_deg[cols] + query_offsets_deg[rows], 360.0)
    bins = np.minimum((headings * n_bins / 360.0).astype(np.int64), n_bins - 1)
    histogram = np.bincount(bins, minlength=n_bins)
    peaks = histogram + np.roll(histogram, 1) + np.roll(histogram, -1)
    peak = int(np.argmax(peaks))
    # The heading: circular mean of the votes in the peak's three bins.
    near = np.abs(np.mod(bins - peak + 1, n_bins)) <= 2
    angles = np.radians(headings[near])
    heading = float(np.degrees(np.arctan2(np.sin(angles).sum(), np.cos(angles).sum())))
    return HeadingVote(int(peaks[peak]), heading, len(rows))


def nearest_window(
    window_azimuths_deg: np.ndarray, heading_deg: float, allowed: np.ndarray | None = None
) -> int:
    """The window whose centre azimuth is closest to heading_deg (among the allowed ones)."""
    difference = np.abs(np.mod(np.asarray(window_azimuths_deg) - heading_deg + 180.0, 360.0) - 180.0)
    if allowed is not None and np.any(allowed):
        difference = np.where(allowed, difference, np.inf)
    return int(np.argmin(difference))
