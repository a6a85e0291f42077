"""HEC / cube face geometry against the 360Lib formulas and directions with known pixels."""

import numpy as np
import pytest

from app.projection.hec import (
    FACE_NAMES,
    directions_to_face_uv,
    directions_to_panorama_pixels,
    face_rotation,
    hec_forward,
    hec_inverse,
    panorama_pixels_to_directions,
)

W = 480


def literal_360lib_forward(u, v, eps=1e-6):
    """THybridEquiAngularCubeMap forward exactly as written in the spec (with its eps branch)."""
    u_ = 4.0 / np.pi * np.arctan(u)
    t = 0.4 * v * (u_**2 - 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        v_ = (1.0 - np.sqrt(1.0 - 4.0 * t * (v - t))) / (2.0 * t)
    return u_, np.where(np.abs(t) < eps, v, v_)


def test_forward_matches_the_360lib_formula_and_inverse_inverts_it():
    u, v = np.meshgrid(np.linspace(-1, 1, 101), np.linspace(-1, 1, 101))
    u_, v_ = hec_forward(u, v)
    ref_u, ref_v = literal_360lib_forward(u, v)
    np.testing.assert_allclose(u_, ref_u, atol=1e-12)
    np.testing.assert_allclose(v_, ref_v, atol=1e-9)
    assert np.all(np.abs(u_) <= 1 + 1e-12) and np.all(np.abs(v_) <= 1 + 1e-12)
    back_u, back_v = hec_inverse(u_, v_)
    np.testing.assert_allclose(back_u, u, atol=1e-12)
    np.testing.assert_allclose(back_v, v, atol=1e-12)
    # and the other way round, from a grid in HEC coordinates
    fu, fv = hec_forward(*hec_inverse(u, v))
    np.testing.assert_allclose(fu, u, atol=1e-12)
    np.testing.assert_allclose(fv, v, atol=1e-12)


def test_hec_is_not_the_identity():
    # The warp moves interior points (otherwise the cube ablation would test nothing).
    u_, v_ = hec_forward(np.array([0.5]), np.array([0.5]))
    assert abs(u_[0] - 0.5) > 0.09 and abs(v_[0] - 0.5) > 0.01


@pytest.mark.parametrize("hec", [True, False])
def test_known_directions_land_on_expected_face_and_pixel(hec):
    centre = W / 2 - 0.5
    dirs = np.array(
        [
            [1, 0, 0],  # +x: centre of the front face (0)
            [0, -1, 0],  # -y: centre of the right face (1)
            [-1, 0, 0],  # -x: centre of the back face (2)
            [0, 1, 0],  # +y: centre of the left face (3)
            [1, -1, 0],  # 45 deg between front and right: their shared boundary column
            [3, 0, -3],  # 45 deg down in front: the bottom edge of the front face
        ],
        dtype=float,
    )
    x, y, valid = directions_to_panorama_pixels(dirs, W, hec=hec)
    assert valid.all()
    np.testing.assert_allclose(
        x, [centre, W + centre, 2 * W + centre, 3 * W + centre, W - 0.5, centre], atol=1e-9
    )
    np.testing.assert_allclose(y, [centre] * 5 + [W - 0.5], atol=1e-9)


def test_left_face_right_edge_wraps_to_the_front_face_left_edge():
    eps = 1e-6
    left_of_seam = np.array([[1.0, 1.0 + eps, 0.0]])  # just inside the left face
    right_of_seam = np.array([[1.0 + eps, 1.0, 0.0]])  # just inside the front face
    xl, _, _ = directions_to_panorama_pixels(left_of_seam, W)
    xr, _, _ = directions_to_panorama_pixels(right_of_seam, W)
    assert 4 * W - 0.5 - 1e-3 < xl[0] < 4 * W - 0.5
    assert -0.5 <= xr[0] < -0.5 + 1e-3


def test_columns_are_continuous_across_every_face_boundary():
    azimuth = np.linspace(-np.pi, np.pi, 3601)
    dirs = np.stack([np.cos(azimuth), -np.sin(azimuth), np.full_like(azimuth, 0.3)], axis=1)  # clockwise
    x, _, valid = directions_to_panorama_pixels(dirs, W)
    assert valid.all()
    steps = np.diff(x)
    steps = np.where(steps < -2 * W, steps + 4 * W, steps)  # the single wrap-around
    # HEC columns are equi-angular: constant step 4W / 3600 everywhere, faces included.
    np.testing.assert_allclose(steps, 4 * W / 3600, rtol=1e-6)


def test_top_and_bottom_directions_are_invalid():
    dirs = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 1.01], [1, 0, -1.01], [0, 0, 0]], dtype=float)
    _, _, valid = directions_to_panorama_pixels(dirs, W)
    assert not valid.any()


@pytest.mark.parametrize("hec", [True, False])
def test_fast_azimuth_path_equals_the_face_by_face_definition(hec):
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(20000, 3))
    x, y, valid = directions_to_panorama_pixels(dirs, W, hec=hec)
    face, u, v, forward = directions_to_face_uv(dirs)
    ref_valid = (forward > 0) & (np.abs(v) <= 1)
    np.testing.assert_array_equal(valid, ref_valid)
    u, v, face = u[valid], v[valid], face[valid]
    if hec:
        u, v = hec_forward(u, v)
    ref_x = face * W + (u + 1) * W / 2 - 0.5
    ref_x = np.mod(ref_x + 0.5, 4 * W) - 0.5
    np.testing.assert_allclose(x[valid], ref_x, atol=1e-7)
    np.testing.assert_allclose(y[valid], (v + 1) * W / 2 - 0.5, atol=1e-7)


@pytest.mark.parametrize("hec", [True, False])
def test_pixel_centres_round_trip_through_directions(hec):
    ys, xs = np.mgrid[0:W:7, 0 : 4 * W : 7].astype(float)
    dirs = panorama_pixels_to_directions(xs.ravel(), ys.ravel(), W, hec=hec)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    x, y, valid = directions_to_panorama_pixels(dirs, W, hec=hec)
    assert valid.all()
    np.testing.assert_allclose(x, xs.ravel(), atol=1e-6)
    np.testing.assert_allclose(y, ys.ravel(), atol=1e-6)


def test_face_rotations_match_the_face_table():
    expected_forward = {"front": [1, 0, 0], "right": [0, -1, 0], "back": [-1, 0, 0], "left": [0, 1, 0]}
    expected_right = {"front": [0, -1, 0], "right": [-1, 0, 0], "back": [0, 1, 0], "left": [1, 0, 0]}
    for index, name in enumerate(FACE_NAMES):
        rotation = face_rotation(name)
        np.testing.assert_allclose(rotation.T @ rotation, np.eye(3))
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        np.testing.assert_allclose(rotation[:, 2], expected_forward[name])
        np.testing.assert_allclose(rotation[:, 0], expected_right[name])
        np.testing.assert_allclose(rotation[:, 1], [0, 0, -1])
        np.testing.assert_array_equal(face_rotation(index), rotation)


def test_face_rotation_maps_a_face_pixel_ray_to_its_panorama_pixel():
    # A pinhole ray (u, v, 1) of face k, rotated into the local frame, lands on face k at (u, v) (cube model).
    u, v = 0.3, -0.6
    for k in range(4):
        ray = face_rotation(k) @ np.array([u, v, 1.0])
        x, y, _ = directions_to_panorama_pixels(ray[None], W, hec=False)
        assert x[0] == pytest.approx(k * W + (u + 1) * W / 2 - 0.5)
        assert y[0] == pytest.approx((v + 1) * W / 2 - 0.5)


def test_bad_face_name_is_rejected():
    with pytest.raises(ValueError):
        face_rotation("top")
