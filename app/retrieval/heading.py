"""Window choice by heading voting: which way the query looks from a candidate panorama.

A window's global descriptor says little about direction: a street looks alike forwards and backwards, and
on kitti-odom04 the best-scoring VLAD window of a nearby panorama faced the wrong way for most queries.
Local matches say more. Every mutual nearest-neighbour descriptor match between a query keypoint and a
keypoint of the panorama implies a camera heading in the panorama's frame: the map keypoint's azimuth plus
the query keypoint's horizontal angle from the optical axis (camera level, as retrieval assumes). Correct
matches agree on one heading; wrong ones scatter over the circle. The peak of a circular histogram of
these headings gives the heading and, as its vote count, a score of the panorama that is geometric, not
only an appearance similarity. Matches whose elevations differ by more than a tolerance cannot be the same
point seen from nearby and do not vote.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.io.types import PinholeCamera
from app.projection.hec import panorama_pixels_to_directions


@dataclass(frozen=True)
class HeadingVote:
    """votes: matches in the histogram's peak (three adjacent bins); heading_deg: the camera's heading in
    the panorama frame (deg from +x towards +y, i.e. azimuth of the optical axis); n_matches: mutual
    nearest-neighbour matches that were allowed to vote."""

    votes: int
    heading_deg: float
    n_matches: int


def column_azimuths_deg(columns: np.ndarray, face_px: int, hec: bool) -> np.ndarray:
    """Azimuth (deg, panorama frame: 0 = +x forward, 90 = +y left) of panorama columns. A side-face column
    is one azimuth on every row (cube and HEC faces warp u and v separately), so the horizon row stands
    for all."""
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
    backward = np.argmax(similarity, axis=0)
    rows = np.flatnonzero(backward[forward] == np.arange(len(query)))
    return rows, forward[rows]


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
    """The heading most mutual nearest-neighbour matches agree on (see the module docstring).

    Query arrays are per query keypoint (unit descriptors, offsets from query_azimuth_offsets_deg,
    elevations), map arrays per panorama keypoint. Headings are binned in bin_deg bins around the circle;
    the peak is the best sum of three adjacent bins, so a heading on a bin edge is not split."""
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
    """The window whose centre azimuth is closest to heading_deg (among the allowed ones, when given)."""
    difference = np.abs(np.mod(np.asarray(window_azimuths_deg) - heading_deg + 180.0, 360.0) - 180.0)
    if allowed is not None and np.any(allowed):
        difference = np.where(allowed, difference, np.inf)
    return int(np.argmin(difference))
