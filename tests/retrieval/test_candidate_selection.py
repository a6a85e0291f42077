"""Prior filtering and covisibility clustering (DBSCAN) of retrieval candidates."""

import numpy as np

from app.retrieval.selection import (
    covisibility_clusters,
    panoramas_in_prior,
    select_by_covisibility,
    tracking_candidates,
    window_headings_deg,
    windows_in_prior,
)
from app.types import Candidate, PosePrior


def candidate(pid, score, x, y=0.0):
    return Candidate(panorama_id=pid, score=score, position=np.array([x, y, 0.0]), window=0)


def test_largest_cluster_wins_over_a_better_scoring_outlier():
    ranked = sorted(
        [
            candidate(0, 0.90, 100.0),  # best score, alone
            candidate(1, 0.60, 0.0),
            candidate(2, 0.70, 1.0),
            candidate(3, 0.50, 2.0),
            candidate(4, 0.55, 3.0),
            candidate(5, 0.80, 50.0),
            candidate(6, 0.75, 51.0),
        ],
        key=lambda c: -c.score,
    )
    selected = select_by_covisibility(ranked, top_k_prime=3, eps_m=1.5, min_weight=1.0)
    assert [c.panorama_id for c in selected] == [2, 1, 4]  # cluster {1,2,3,4}, by similarity
    all_members = select_by_covisibility(ranked, top_k_prime=10, eps_m=1.5, min_weight=1.0)
    assert [c.panorama_id for c in all_members] == [2, 1, 4, 3]


def test_equal_sized_clusters_break_ties_by_total_similarity():
    ranked = [
        candidate(0, 0.9, 0.0),
        candidate(1, 0.8, 1.0),
        candidate(2, 0.7, 20.0),
        candidate(3, 0.6, 21.0),
    ]
    selected = select_by_covisibility(ranked, 5, eps_m=1.5, min_weight=1.0)
    assert [c.panorama_id for c in selected] == [0, 1]


def test_all_isolated_candidates_select_the_best_one():
    ranked = [candidate(i, 1.0 - 0.1 * i, 10.0 * i) for i in range(4)]
    assert [c.panorama_id for c in select_by_covisibility(ranked, 5, 1.0, 1.0)] == [0]
    assert select_by_covisibility([], 5, 1.0, 1.0) == []


def test_similarity_weights_decide_core_points():
    positions = np.array([[0.0, 0, 0], [1.0, 0, 0], [30.0, 0, 0], [31.0, 0, 0]])
    # Pair at 0-1 m has low similarity; with min_weight 1.0 only the best point can make a core alone.
    labels = covisibility_clusters(positions, np.array([0.2, 0.2, 1.0, 0.1]), eps_m=1.5, min_weight=1.0)
    assert labels[0] == labels[1] == -1
    assert labels[2] == labels[3] >= 0


def test_prior_keeps_panoramas_within_radius():
    positions = np.array([[0.0, 0, 0], [5.0, 0, 0], [9.9, 0, 0], [10.1, 0, 0], [0, 0, 20.0]])
    keep = panoramas_in_prior(positions, PosePrior(position=np.zeros(3), radius_m=10.0))
    np.testing.assert_array_equal(keep, [True, True, True, False, False])
    assert panoramas_in_prior(positions, None).all()


def test_heading_prior_selects_windows_around_the_seam_of_the_angle():
    # Panorama rotated by 90 deg about z: its local +x looks along map +y (heading 90).
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    local = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]])
    headings = window_headings_deg(pose[None], local)
    np.testing.assert_allclose(headings[0], [90.0, 180.0, -90.0, 0.0], atol=1e-9)
    keep = windows_in_prior(
        headings, PosePrior(np.zeros(3), 100.0, heading_deg=-170.0, heading_tolerance_deg=20.0)
    )
    np.testing.assert_array_equal(keep[0], [False, True, False, False])  # 180 is 10 deg from -170
    assert windows_in_prior(headings, PosePrior(np.zeros(3), 100.0)).all()


def test_headings_are_measured_about_the_maps_up_axis_on_a_y_down_map():
    """A KITTI-style map keeps the first camera's frame (x right, y down, z forward): the LiDAR's up is the
    map's -y. A heading prior must turn about that axis; in the xy plane these directions are degenerate."""
    # LiDAR pose in a y-down map: LiDAR x (forward) = map +z, LiDAR y (left) = map -x, LiDAR z (up) = map -y.
    T_map_lidar = np.eye(4)
    T_map_lidar[:3, :3] = np.column_stack([[0, 0, 1.0], [-1.0, 0, 0], [0, -1.0, 0]])
    poses = np.stack([T_map_lidar, T_map_lidar])
    local = np.array([[1.0, 0, 0], [0, 1.0, 0], [-1.0, 0, 0], [0, -1.0, 0]])  # forward, left, back, right
    headings = window_headings_deg(poses, local)
    np.testing.assert_allclose(headings[0], headings[1])
    steps = np.mod(np.diff(np.r_[headings[0], headings[0][0]]), 360.0)
    np.testing.assert_allclose(
        steps, 90.0, atol=1e-9
    )  # left is +90 from forward: counter-clockwise from above
    forward = headings[0][0]
    keep = windows_in_prior(
        headings, PosePrior(np.zeros(3), 100.0, heading_deg=forward + 10.0, heading_tolerance_deg=30.0)
    )
    np.testing.assert_array_equal(keep[0], [True, False, False, False])


def test_tracking_candidates_are_the_nearest_panoramas_facing_the_guess():
    """Panoramas every 1 m along x, four windows per panorama facing 0, 90, 180, -90 deg: a guess at x = 2.3
    facing 80 deg takes x = 2 then x = 3 (nearest first), each at its 90-deg window; beyond the radius
    nothing is taken, and a prior without a heading is refused."""
    import pytest

    positions = np.column_stack([np.arange(6.0), np.zeros(6), np.zeros(6)])
    headings = np.tile([0.0, 90.0, 180.0, -90.0], (6, 1))
    prior = PosePrior(np.array([2.3, 0.0, 0.0]), radius_m=3.0, heading_deg=80.0)
    chosen = tracking_candidates(positions, headings, prior, n_views=2)
    assert [c.panorama_id for c in chosen] == [2, 3] and [c.window for c in chosen] == [1, 1]
    assert abs(chosen[0].score - 1.0 / 1.3) < 1e-9 and chosen[0].score > chosen[1].score
    wrapped = tracking_candidates(positions, headings, PosePrior(prior.position, 3.0, heading_deg=-170.0), 1)
    assert wrapped[0].window == 2  # -170 is 10 deg from 180
    assert [
        c.panorama_id
        for c in tracking_candidates(
            positions,
            headings,
            PosePrior(np.array([2.3, 0.0, 0.0]), radius_m=0.5, heading_deg=80.0),
            n_views=3,
        )
    ] == [2]
    assert (
        tracking_candidates(positions, headings, PosePrior(np.array([50.0, 0, 0]), 3.0, heading_deg=0.0), 2)
        == []
    )
    with pytest.raises(ValueError, match="heading"):
        tracking_candidates(positions, headings, PosePrior(prior.position, 3.0), 2)
