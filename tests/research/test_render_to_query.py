"""Render-to-query from a perturbed start on a render-vs-render pair (the method's assumption holds exactly):
the iteration must converge to the true pose and stop once the pose no longer moves."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from pose_scenes import street_cloud
from scipy.spatial.transform import Rotation

from app.config import LocalizationConfig
from app.errors import LidarRelocError
from app.features.classical import OpenCVBackend
from app.geometry import make_pose, pose_error
from app.io.types import PinholeCamera
from app.localization.matching import MatchImage
from app.localization.pipeline import FineTrace
from app.projection.panorama import MapProjector
from research.config import RenderToQueryConfig
from research.render_to_query import (
    ChainedRefiner,
    PolishRefiner,
    QueryRenderView,
    RenderToQueryRefiner,
    converged,
    make_refiner,
    make_relocalizer,
    render_to_query,
)

CAMERA = PinholeCamera(width=640, height=240, fx=320.0, fy=320.0, cx=319.5, cy=119.5)
R_MAP_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # level, looking along +x


@dataclass
class _Points:
    """Every map point visible everywhere: the covisibility filter keeps all of them."""

    points_xyz: np.ndarray
    covisibility: np.ndarray
    n_panoramas: int = 1


@pytest.fixture(scope="module")
def street():
    cloud = street_cloud(length_m=40.0, half_width_m=6.0)
    projector = MapProjector(cloud)
    truth = make_pose(R_MAP_CAMERA, np.array([-10.0, 0.5, 1.65]))
    query = projector.render_perspective(truth, CAMERA).image
    points = _Points(cloud.xyz, np.ones(len(cloud), np.int32))
    return projector, points, truth, query


def _start(truth: np.ndarray, shift_m: tuple[float, float, float], yaw_deg: float) -> np.ndarray:
    start = truth.copy()
    start[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ truth[:3, :3]
    start[:3, 3] += shift_m
    return start


def test_render_to_query_converges_from_a_perturbed_start(street):
    projector, points, truth, query = street
    start = _start(truth, (1.0, -0.4, 0.1), 5.0)
    trace = FineTrace()
    result = render_to_query(
        MatchImage.at_scale(query, 1.0),
        CAMERA,
        start,
        projector,
        points,
        OpenCVBackend("sift"),
        LocalizationConfig(),
        rounds=4,
        trace=trace,
    )
    assert result.localized, result.reason
    error_m, error_deg = pose_error(result.T_map_camera, truth)
    assert error_m < 0.05 and error_deg < 0.2, (error_m, error_deg)
    # It iterated (more than one render), and stopped either at the round limit or because it converged.
    assert 2 <= len(trace.rounds) <= 4
    poses = [p.T_map_camera for p in trace.pnp if p.success]
    if len(trace.rounds) < 4:
        moved_m, moved_deg = pose_error(poses[-1], poses[-2])
        assert moved_m < 0.01 and moved_deg < 0.05


def test_a_render_at_half_resolution_keeps_pixels_and_points_consistent(street):
    projector, points, truth, _ = street
    view = QueryRenderView(projector, CAMERA, working_scale=0.5, start_pose=truth, render_scale=0.5)
    image = view.for_candidate(None)
    assert image.image.shape == (120, 320) and image.point_index.shape == (120, 320)
    assert image.working_scale == pytest.approx(1.0)
    # A valid pixel's map point projects (with the half-resolution intrinsics) onto that pixel.
    ys, xs = np.nonzero(image.point_index >= 0)
    pick = np.linspace(0, len(xs) - 1, 200).astype(int)
    xyz = points.points_xyz[image.point_index[ys[pick], xs[pick]]]
    cam = view.render_camera
    in_camera = (xyz - truth[:3, 3]) @ truth[:3, :3]
    u = in_camera[:, 0] / in_camera[:, 2] * cam.fx + cam.cx
    v = in_camera[:, 1] / in_camera[:, 2] * cam.fy + cam.cy
    # Within the largest splat radius (ProjectionConfig.splat_max_px = 4) of the pixel.
    assert np.all(np.hypot(u - xs[pick], v - ys[pick]) <= 4.5)


def test_without_a_start_pose_there_is_nothing_to_match(street):
    projector = street[0]
    assert QueryRenderView(projector, CAMERA, working_scale=1.0).for_candidate(None) is None


def test_render_to_query_refiner_improves_a_rough_pose_and_chains_with_others(street):
    projector, points, truth, query = street
    rough = _start(truth, (0.6, 0.3, 0.0), -4.0)
    config = RenderToQueryConfig(rounds=3, working_scale=1.0, max_keypoints=1024)
    refiner = RenderToQueryRefiner(projector, points, OpenCVBackend("sift"), config)
    refined = refiner.refine(rough, query, CAMERA)
    assert refined is not None and refiner.last_result.localized
    error_m, error_deg = pose_error(refined, truth)
    assert error_m < 0.05 and error_deg < 0.2, (error_m, error_deg)

    class Keep:  # a refiner that never finds anything better
        name = "keep"

        def refine(self, T_map_camera, query_gray, camera, view=None):  # noqa: ARG002 (Refiner protocol)
            return None

    assert ChainedRefiner([Keep(), Keep()]).refine(rough, query, CAMERA) is None
    chained = ChainedRefiner([Keep(), refiner, Keep()])
    assert chained.name == "keep+render_to_query+keep"
    np.testing.assert_allclose(chained.refine(rough, query, CAMERA), refined, atol=1e-6)


def test_polish_keeps_only_a_pose_that_stays_close(street):
    """A polish that converges within its move bounds replaces the pose; the same polish with bounds it
    exceeds, or one that cannot localize (a blank query), keeps the input (None)."""
    projector, points, truth, query = street
    rough = _start(truth, (0.4, 0.2, 0.0), -2.0)
    start_m = pose_error(rough, truth)[0]
    config = RenderToQueryConfig(rounds=3, working_scale=1.0, max_keypoints=1024)
    polished = PolishRefiner(projector, points, OpenCVBackend("sift"), config).refine(rough, query, CAMERA)
    assert polished is not None
    error_m, error_deg = pose_error(polished, truth)
    assert error_m < 0.05 and error_deg < 0.2 and error_m < start_m, (error_m, error_deg)
    tight = PolishRefiner(
        projector,
        points,
        OpenCVBackend("sift"),
        RenderToQueryConfig(rounds=3, working_scale=1.0, max_keypoints=1024, polish_max_move_m=0.5 * start_m),
    )
    assert tight.refine(rough, query, CAMERA) is None
    assert tight.last_result.localized  # it did localize; the bound refused the move
    blank = np.full_like(query, 128)
    assert (
        PolishRefiner(projector, points, OpenCVBackend("sift"), config).refine(rough, blank, CAMERA) is None
    )


def test_make_refiner_names():
    with pytest.raises(LidarRelocError, match="unknown refiner"):
        make_refiner("magic", None, OpenCVBackend("sift"))
    assert make_refiner("none", None, OpenCVBackend("sift")) is None


@pytest.fixture(scope="module")
def street_db(tmp_path_factory):
    """Three panoramas 3 m apart along the textured street, SIFT features (no model file needed)."""
    from app.config import MapDatabaseConfig, ProjectionConfig
    from app.io.types import Trajectory
    from app.mapdb import build_map_database

    cloud = street_cloud(length_m=40.0, half_width_m=6.0)
    poses = np.stack([make_pose(np.eye(3), [x, 0.0, 1.7]) for x in (-3.0, 0.0, 3.0)])
    config = MapDatabaseConfig(projection=ProjectionConfig(interval_m=3.0), backend="sift")
    return build_map_database(
        cloud,
        Trajectory(poses, source="street"),
        tmp_path_factory.mktemp("db") / "street",
        config,
        backend=OpenCVBackend("sift"),
    )


def test_relocalizer_falls_back_to_render_to_query_from_the_candidates(street_db):
    truth = make_pose(R_MAP_CAMERA, np.array([1.0, 0.6, 1.6]))
    truth[:3, :3] = Rotation.from_euler("z", 6.0, degrees=True).as_matrix() @ truth[:3, :3]
    image = street_db.projector().render_perspective(truth, CAMERA).image
    # A panorama stage that can never localize (every stage-1 cluster is "too small"); render-to-query
    # matches single-stage, so it does not cluster, and starts from the retrieved candidates' poses.
    config = LocalizationConfig(min_cluster_matches=10**6)
    render = RenderToQueryConfig(rounds=3, working_scale=1.0, max_keypoints=1024, two_stage=False)
    plain = make_relocalizer("none", street_db, OpenCVBackend("sift"), config)
    assert not plain.relocalize(image, CAMERA).localized
    relocalizer = make_relocalizer("render", street_db, OpenCVBackend("sift"), config, render_config=render)
    result = relocalizer.relocalize(image, CAMERA)
    assert result.localized, result.reason
    error_m, error_deg = pose_error(result.T_map_camera, truth)
    assert error_m < 0.1 and error_deg < 0.5, (error_m, error_deg)
    assert result.candidates and "render_to_query" in result.timings_ms
    assert result.timings_ms["total"] >= result.timings_ms["render_to_query"]


class _CountingBackend:
    """A real backend that counts the images it extracts features from (which stage used which matcher)."""

    def __init__(self, backend) -> None:
        self.backend, self.extracted = backend, 0

    def extract(self, *args, **kwargs):
        self.extracted += 1
        return self.backend.extract(*args, **kwargs)

    def extract_map(self, *args, **kwargs):
        self.extracted += 1
        return self.backend.extract_map(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.backend, name)


def test_render_to_query_can_match_with_its_own_backend(street_db):
    """render_matcher: the renders are matched with the given backend, the panorama stage with the other."""
    truth = make_pose(R_MAP_CAMERA, np.array([1.0, 0.6, 1.6]))
    image = street_db.projector().render_perspective(truth, CAMERA).image
    render = RenderToQueryConfig(rounds=2, working_scale=1.0, max_keypoints=1024, two_stage=False)
    panorama_matcher, render_matcher = (
        _CountingBackend(OpenCVBackend("sift")),
        _CountingBackend(OpenCVBackend("sift")),
    )
    relocalizer = make_relocalizer(
        "render", street_db, OpenCVBackend("sift"), render_config=render, render_matcher=render_matcher
    )
    relocalizer.matcher = panorama_matcher
    result = relocalizer.relocalize(image, CAMERA)
    assert result.localized, result.reason
    assert pose_error(result.T_map_camera, truth)[0] < 0.1
    # Render-to-query extracts the query once and each round's render: at least 2 images.
    assert render_matcher.extracted >= 2 and panorama_matcher.extracted >= 2
    assert relocalizer.render_refiner.matcher is render_matcher


def test_polish_follows_the_panorama_stage_too(street_db):
    """make_relocalizer("none", polish_matcher=...): the plain Relocalizer with the polish as its refiner; on
    a render of the map the polished pose is as good as the panorama stage's."""
    truth = make_pose(R_MAP_CAMERA, np.array([1.0, 0.6, 1.6]))
    image = street_db.projector().render_perspective(truth, CAMERA).image
    render = RenderToQueryConfig(rounds=2, working_scale=1.0, max_keypoints=1024, two_stage=False)
    relocalizer = make_relocalizer(
        "none", street_db, OpenCVBackend("sift"), render_config=render, polish_matcher=OpenCVBackend("sift")
    )
    assert isinstance(relocalizer.refiner, PolishRefiner)
    result = relocalizer.relocalize(image, CAMERA)
    assert result.localized and "refine" in result.timings_ms
    assert pose_error(result.T_map_camera, truth)[0] < 0.1


def test_convergence_needs_two_passing_rounds_that_agree():
    from app.localization.pnp import PnPResult

    def round_at(x: float, inliers: int = 50) -> PnPResult:
        mask = np.arange(100) < inliers
        return PnPResult(True, make_pose(R_MAP_CAMERA, np.array([x, 0.0, 1.6])), mask, np.zeros(100))

    config, localization = RenderToQueryConfig(converged_m=0.3, converged_deg=1.0), LocalizationConfig()
    assert converged(FineTrace(pnp=[round_at(0.0), round_at(0.1)]), localization, config)
    assert not converged(FineTrace(pnp=[round_at(0.0), round_at(0.8)]), localization, config)
    assert not converged(FineTrace(pnp=[round_at(0.0)]), localization, config)
    # A round below the inlier threshold does not count: the two passing ones are 0.8 m apart.
    assert not converged(
        FineTrace(pnp=[round_at(0.0), round_at(0.8), round_at(0.75, inliers=5)]), localization, config
    )
