"""Sequence-consistent retrieval for streamed queries: earlier frames' candidates, placed by the robot's
odometry, support the hypotheses of this frame (docs/decisions.md, multi-frame queries).

A candidate of this frame puts the camera at its panorama, facing its window (or voted heading), level. The
odometry then says where each earlier frame's camera was; that frame supports the hypothesis with its best
normalized score among its own candidates within ``support_m`` of that place. Why: a look-alike place
rarely has look-alikes of the frames before it at the right distances and direction as well."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from app.types import Candidate


@dataclass(frozen=True)
class EarlierRanking:
    """An earlier frame's own retrieval ranking and its camera pose in this frame's camera (odometry)."""

    ranked: list[Candidate]
    T_ref_camera: np.ndarray


def level_camera_rotation(forward_map: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R_map_camera of a level camera (x right, y down, z forward) facing ``forward_map`` horizontally."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    forward = np.asarray(forward_map, np.float64)
    forward = forward - (forward @ up) * up
    norm = np.linalg.norm(forward)
    if norm < 1e-9:
        raise ValueError("a candidate's viewing direction is vertical: no level camera faces it")
    forward /= norm
    return np.column_stack([np.cross(forward, up), -up, forward])


def normalized_scores(ranked: Sequence[Candidate]) -> np.ndarray:
    """Scores divided by the best one (frames' score scales differ); zeros when none is positive."""
    scores = np.array([float(c.score) for c in ranked], np.float64)
    top = scores.max(initial=0.0)
    return scores / top if top > 0 else np.zeros_like(scores)


def fuse_with_earlier_frames(
    ranked: Sequence[Candidate],
    directions_map: np.ndarray,
    earlier: Sequence[EarlierRanking],
    up: np.ndarray,
    support_m: float,
) -> list[Candidate]:
    """``ranked`` re-scored by the mean of its normalized score and each earlier frame's support, best first
    (ties keep the old order); ``directions_map`` (len(ranked), 3): each candidate's viewing direction."""
    if not ranked or not earlier:
        return list(ranked)
    own = normalized_scores(ranked)
    positions = np.array([np.asarray(c.position, np.float64) for c in ranked])
    frames = [
        (
            np.array([np.asarray(c.position, np.float64) for c in e.ranked]).reshape(-1, 3),
            normalized_scores(e.ranked),
            np.asarray(e.T_ref_camera, np.float64)[:3, 3],
        )
        for e in earlier
    ]
    fused = own.copy()
    for i, direction in enumerate(directions_map):
        rotation = level_camera_rotation(direction, up)
        for earlier_positions, earlier_scores, offset in frames:
            if len(earlier_scores) == 0:
                continue
            expected = positions[i] + rotation @ offset
            near = np.linalg.norm(earlier_positions - expected, axis=1) <= support_m
            if near.any():
                fused[i] += earlier_scores[near].max()
    fused /= 1 + len(earlier)
    order = np.argsort(-fused, kind="stable")
    return [replace(ranked[i], score=float(fused[i])) for i in order]
