"""Ray casting against analytic geometry: hits land where the primitives' equations say they must."""

from __future__ import annotations

import numpy as np
import pytest

from app.synthetic import Material, cast_from_point, cast_rays, surface_distance
from app.synthetic.raycast import Scene
from app.synthetic.world import MISS, PrimitiveBuilder


def _scene_of(builder: PrimitiveBuilder) -> tuple[Scene, object]:
    prims = builder.build()
    return Scene(prims, np.arange(prims.n_primitives), prims.ground_id), prims


@pytest.fixture(scope="module")
def one_of_each():
    b = PrimitiveBuilder()
    b.box((10.0, -2.0, 0.0), (12.0, 3.0, 4.0), Material.FACADE, 1)  # id 0
    b.cylinder(-8.0, 5.0, 0.5, 0.0, 3.0, Material.POLE, 2)  # id 1
    b.ellipsoid((0.0, -15.0, 4.0), (2.0, 3.0, 1.5), Material.FOLIAGE, 3)  # id 2
    return _scene_of(b)


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_box_face_hit_matches_the_plane_equation(one_of_each):
    scene, _prims = one_of_each
    rng = np.random.default_rng(0)
    # Targets on the box's -x face (x = 10), seen from the origin at 1.5 m height.
    targets = np.stack([np.full(200, 10.0), rng.uniform(-1.9, 2.9, 200), rng.uniform(0.1, 3.9, 200)], axis=1)
    origin = np.array([0.0, 0.0, 1.5])
    hits = cast_from_point(scene, origin, _unit(targets - origin))
    assert np.all(hits.prim == 0)
    np.testing.assert_allclose(hits.point, targets, atol=1e-3)
    np.testing.assert_allclose(hits.t, np.linalg.norm(targets - origin, axis=1), atol=1e-3)
    np.testing.assert_allclose(hits.normal, np.tile([-1.0, 0.0, 0.0], (200, 1)))


def test_cylinder_side_and_top_cap(one_of_each):
    scene, _ = one_of_each
    origin = np.array([0.0, 5.0, 1.0])
    # Straight at the axis: the side is hit at distance 8 - r.
    hits = cast_from_point(scene, origin, _unit([[-1.0, 0.0, 0.0]]))
    assert hits.prim[0] == 1
    assert hits.t[0] == pytest.approx(7.5, abs=1e-3)
    np.testing.assert_allclose(hits.normal[0], [1.0, 0.0, 0.0], atol=1e-6)
    # From above, straight down onto the cap at z = 3.
    hits = cast_rays(scene, np.array([[-8.1, 5.1, 10.0]]), _unit([[0.0, 0.0, -1.0]]))
    assert hits.prim[0] == 1
    assert hits.point[0, 2] == pytest.approx(3.0, abs=1e-4)
    np.testing.assert_allclose(hits.normal[0], [0.0, 0.0, 1.0])


def test_ellipsoid_hits_satisfy_its_equation(one_of_each):
    scene, prims = one_of_each
    rng = np.random.default_rng(1)
    origin = np.array([0.0, 0.0, 4.0])
    dirs = _unit(
        np.stack([rng.uniform(-0.08, 0.08, 300), -np.ones(300), rng.uniform(-0.05, 0.05, 300)], axis=1)
    )
    hits = cast_from_point(scene, origin, dirs)
    on = hits.prim == 2
    assert on.mean() > 0.5
    q = (hits.point[on] - prims.ell_center[0]) / prims.ell_radii[0]
    np.testing.assert_allclose(np.sum(q * q, axis=1), 1.0, atol=1e-4)
    # The nearest root: the hit faces the origin.
    assert np.all(np.sum(hits.normal[on] * dirs[on], axis=1) < 0)


def test_ground_plane_and_sky(one_of_each):
    scene, prims = one_of_each
    origin = np.array([0.0, 0.0, 2.0])
    dirs = _unit([[-1.0, -1.0, -0.5], [0.3, 1.0, 0.2]])  # away from every primitive
    hits = cast_from_point(scene, origin, dirs)
    assert hits.prim[0] == prims.ground_id
    np.testing.assert_allclose(
        hits.point[0], origin + dirs[0] * (2.0 / 0.5 * np.linalg.norm([-1, -1, -0.5])), atol=1e-6
    )
    assert hits.prim[1] == MISS and np.isinf(hits.t[1])


def test_nearer_primitive_occludes_the_farther_one():
    b = PrimitiveBuilder()
    b.box((20.0, -2.0, 0.0), (21.0, 2.0, 3.0), Material.FACADE, 1)
    b.box((10.0, -0.5, 0.0), (10.5, 0.5, 3.0), Material.CAR, 2)
    scene, _ = _scene_of(b)
    hits = cast_from_point(scene, np.array([0.0, 0.0, 1.0]), _unit([[1.0, 0.0, 0.0], [1.0, 0.08, 0.0]]))
    assert hits.prim.tolist() == [1, 0]
    assert hits.t[0] == pytest.approx(10.0, abs=1e-4)


def test_culled_casting_equals_brute_force_on_a_town(tiny_town):
    """Sector / range-band culling (one origin) and tile culling (many origins) must not change any hit."""
    scene = tiny_town.map_scene
    rng = np.random.default_rng(2)
    origin = np.array([tiny_town.route_xy[40, 0], tiny_town.route_xy[40, 1], 1.7])
    dirs = _unit(
        np.stack([rng.normal(size=4000), rng.normal(size=4000), rng.normal(size=4000) * 0.3], axis=1)
    )
    culled = cast_from_point(scene, origin, dirs, t_max=120.0)
    # One tile covering the whole town: every primitive is tested against every ray.
    brute = cast_rays(scene, np.tile(origin, (4000, 1)), dirs, t_max=120.0, tile_m=1e6)
    assert np.mean(culled.hit) > 0.5
    np.testing.assert_array_equal(culled.prim, brute.prim)
    np.testing.assert_allclose(culled.t[culled.hit], brute.t[brute.hit], atol=1e-4)
    # And every hit lies on the surface of the primitive it names.
    d = surface_distance(tiny_town.prims, culled.prim[culled.hit], culled.point[culled.hit])
    assert np.max(d) < 2e-3
