"""Sequence-consistent retrieval: earlier frames' candidates, placed by odometry, decide look-alikes."""

from __future__ import annotations

import numpy as np
import pytest

from app.geometry import make_pose
from app.retrieval.sequence import EarlierRanking, fuse_with_earlier_frames, level_camera_rotation
from app.types import Candidate

UP = np.array([0.0, 0.0, 1.0])
EAST = np.array([1.0, 0.0, 0.0])


def candidate(panorama: int, x: float, score: float) -> Candidate:
    return Candidate(panorama_id=panorama, score=score, position=np.array([x, 0.0, 1.7]))


def behind(metres: float) -> np.ndarray:
    """T_ref_camera of a frame ``metres`` behind this camera (camera z forward)."""
    return make_pose(np.eye(3), np.array([0.0, 0.0, -metres]))


def test_level_camera_rotation_faces_the_direction_level_and_right_handed():
    rotation = level_camera_rotation(np.array([1.0, 1.0, 0.3]), UP)
    np.testing.assert_allclose(rotation[:, 2], np.array([1.0, 1.0, 0.0]) / np.sqrt(2), atol=1e-12)
    np.testing.assert_allclose(rotation[:, 1], -UP)  # image y down
    np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="vertical"):
        level_camera_rotation(UP, UP)


def test_earlier_frames_lift_the_right_place_over_a_better_scored_look_alike():
    """Truth at x = 10 facing +x; a look-alike at x = 50 scores higher alone. The two frames before were 3 m
    and 6 m behind: their own candidates sit near x = 7 and x = 4 and nowhere near x = 47 / 44."""
    ranked = [candidate(50, 50.0, 1.0), candidate(10, 10.0, 0.8), candidate(30, 30.0, 0.5)]
    earlier = [
        EarlierRanking([candidate(7, 7.5, 0.9), candidate(33, 28.0, 1.0)], behind(3.0)),
        EarlierRanking([candidate(4, 4.0, 0.6), candidate(90, 90.0, 1.2)], behind(6.0)),
    ]
    directions = np.tile(EAST, (3, 1))
    fused = fuse_with_earlier_frames(ranked, directions, earlier, UP, support_m=4.0)
    assert [c.panorama_id for c in fused] == [10, 30, 50]
    # 10: (0.8 + 0.9 + 0.5) / 3; 30: its own 0.5 + frame 1's 33 (1 m from 27) -> (0.5 + 1.0) / 3;
    # 50: no support -> 1.0 / 3 (scores normalized by each frame's best).
    np.testing.assert_allclose([c.score for c in fused], [2.2 / 3, 1.5 / 3, 1.0 / 3])
    # Facing -x, the same frames would have been at x = 13 and 16: no support for 10 any more.
    facing_west = fuse_with_earlier_frames(ranked, -directions, earlier, UP, support_m=4.0)
    assert facing_west[0].panorama_id == 50


def test_without_earlier_frames_the_ranking_is_unchanged():
    ranked = [candidate(1, 0.0, 0.3), candidate(2, 5.0, 0.2)]
    assert fuse_with_earlier_frames(ranked, np.tile(EAST, (2, 1)), [], UP, 4.0) == ranked
