"""Settings of the research paths (dense NMI refinement, render-to-query, invariant camera input)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class InvariantInputConfig:
    """The camera image as the dense refiner sees it, with the illumination-invariant modes.

    See research/invariant.py."""

    # "gray", "gray_clahe" (the pipeline's default), "invariant", "invariant_clahe" or "blend".
    mode: str = "gray_clahe"
    # Illumination-invariant transform 0.5 + log G - alpha log B - (1 - alpha) log R; alpha from the sensor's
    # spectral peaks (alpha_from_peaks), ~0.48 for the Point Grey sensors of KITTI.
    alpha: float = 0.48
    stretch_percentiles: tuple[float, float] = (1.0, 99.0)
    blend_weight: float = 0.5  # "blend": share of the invariant, the rest is luminance
    clahe_clip: float = 2.5
    clahe_tiles: int = 8


@dataclass(frozen=True)
class DenseRefineConfig:
    """Dense NMI refinement of a PnP pose against map renders. See research/dense.py."""

    # Coarse-to-fine pyramid: render/query scales (of the query's full resolution), coarse first.
    scales: tuple[float, ...] = (0.125, 0.25)
    bins: int = 24  # joint-histogram bins per image for the mutual information
    min_valid_pixels: int = 500  # fewer valid render pixels than this at a level: that level is skipped
    # Hypotheses: the PnP pose plus shifts along the camera's forward direction on the ground plane (m),
    # the axis PnP (and NMI) constrain worst on a straight road.
    along_track_hypotheses_m: tuple[float, ...] = (0.0, -1.0, 1.0)
    # Pattern search steps per level (first level; each later level halves them) and how far they shrink.
    step_m: float = 0.4
    step_deg: float = 1.0
    min_step_m: float = 0.02
    min_step_deg: float = 0.05
    # Height above the local ground plane, roll and pitch relative to it are held at the PnP pose's (the
    # camera rides on the vehicle); False: all six degrees of freedom are searched.
    ground_constrained: bool = True
    ground_radius_m: float = 8.0  # map points within this horizontal distance of the camera fit the plane
    # Accept the refined pose only when the image-to-image NMI over a fresh render improves by this much
    # (relative to the PnP pose's NMI - 1), and the pose moved less than max_shift_m / max_rotation_deg.
    min_relative_gain: float = 0.02
    max_shift_m: float = 3.0
    max_rotation_deg: float = 10.0
    time_budget_s: float = 1.0
    camera_input: InvariantInputConfig = InvariantInputConfig()


@dataclass(frozen=True)
class RenderToQueryConfig:
    """Render-to-query after the panorama stage's PnP. See research/render_to_query.py."""

    rounds: int = 3  # render -> match -> PnP rounds (stops earlier once the pose moves < 1 cm / 0.05 deg)
    # The render has the query's geometry, so both can be matched at a finer scale than the 480 px panorama
    # faces allow (0.43 of KITTI's full resolution); 0.7 keeps the lane markings' detail.
    working_scale: float = 0.7
    render_scale: float = 1.0
    max_keypoints: int = 2048
    two_stage: bool = True
    # Cross-modal keypoints sit ~6 px (median, full resolution) from where their map point projects at the
    # true pose (bench_levers): an inlier threshold of 0.5 deg (6 px at fx 707) rejects half of the good ones.
    ransac_threshold_deg: float = 1.0
    # A pose is accepted only when the last two successful rounds agree within this: PnP against a render made
    # at a wrong pose does not reproduce that pose, while at the right one it does (rounds >= 2).
    converged_m: float = 0.3
    converged_deg: float = 1.0
    # Withdraw a panorama-stage pose when render-to-query from it does not localize (too little to match at
    # that pose, or no convergence): a right pose's render matches the camera image.
    verify_panorama_pose: bool = True
    max_starts: int = (
        3  # when the panorama stage fails: NMI-chosen candidate starts, then its sub-threshold PnP pose
    )
    # Start poses from candidates: the camera at the panorama, turned to the best of heading_sweep headings
    # (all around, from the mapping vehicle's heading) by dense NMI against renders, then NMI-aligned for
    # align_budget_s; for the first sweep_candidates candidates. 0: the retrieved window's heading as it is.
    heading_sweep: int = 24
    sweep_candidates: int = 2
    align_budget_s: float = 0.5
    # Polish (make_relocalizer's polish_matcher): render-to-query once more from the accepted pose with
    # another backend; its pose replaces the accepted one only when it localizes, converges and moves it less
    # than this (a refinement, not a relocalization). kitti-odom04, adapted XFeat: its right poses were within
    # 1.8 m / 3.2 deg of the truth; the bundled polish moved one by 1.2 m onto the truth and turned another by
    # 4.5 deg away from it.
    polish_max_move_m: float = 2.0
    polish_max_move_deg: float = 3.0
