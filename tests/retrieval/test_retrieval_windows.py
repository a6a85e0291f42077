"""Sliding windows: wrap-around membership, crops, widths from the field of view, elevation bands."""

import numpy as np
import pytest

from app.config import RetrievalConfig
from app.errors import CameraError
from app.io.types import PinholeCamera
from app.retrieval.query import preprocess_query, working_size
from app.retrieval.windows import (
    WindowGeometry,
    camera_elevation_band_deg,
    crop_window,
    geometry_for_camera,
    horizontal_width_px,
    pixel_elevations_deg,
    window_membership,
)

FACE = 480
GEOMETRY = WindowGeometry(face_px=FACE, width_px=200, stride_px=40, elevation_deg=(-10.0, 10.0))


def brute_force_membership(columns, elevations, geometry):
    """Reference: a keypoint is in window j when its pixel column is one of the window's columns."""
    out = np.zeros((geometry.n_windows, len(columns)), bool)
    for j in range(geometry.n_windows):
        x0, width = geometry.columns(j)
        window_cols = set(np.mod(np.arange(x0, x0 + width), geometry.panorama_width).tolist())
        for i, (c, e) in enumerate(zip(columns, elevations, strict=True)):
            out[j, i] = int(np.floor(c + 0.5)) in window_cols and -10.0 <= e <= 10.0
    return out


def test_window_membership_wraps_around_the_panorama_seam():
    columns = np.array([1900.0, 10.0, 239.4, 1919.4])
    elevations = np.zeros(4)
    membership = window_membership(columns, elevations, GEOMETRY).toarray() > 0
    last = GEOMETRY.n_windows - 1  # starts at column 1880, covers 1880..1919 and 0..159
    assert GEOMETRY.columns(last) == (1880, 200)
    assert membership[last, 0] and membership[last, 1] and membership[last, 3]
    assert not membership[last, 2]
    # Column 10 belongs to the windows starting at 1760, 1800, 1840, 1880 and 0 only.
    assert set(np.flatnonzero(membership[:, 1])) == {44, 45, 46, 47, 0}


def test_window_membership_matches_brute_force_on_random_keypoints():
    rng = np.random.default_rng(3)
    columns = rng.uniform(-0.5, 4 * FACE - 0.5, 300)
    elevations = rng.uniform(-20, 20, 300)
    membership = window_membership(columns, elevations, GEOMETRY).toarray() > 0
    np.testing.assert_array_equal(membership, brute_force_membership(columns, elevations, GEOMETRY))


def test_window_membership_when_windows_overlap_many_times():
    geometry = WindowGeometry(face_px=8, width_px=32, stride_px=3, elevation_deg=(-90.0, 90.0))
    columns = np.arange(32, dtype=np.float64)
    matrix = window_membership(columns, np.zeros(32), geometry)
    # A full-width window contains every keypoint exactly once.
    np.testing.assert_array_equal(matrix.toarray(), np.ones((geometry.n_windows, 32)))


def test_crop_window_wraps_columns():
    panorama = np.tile(np.arange(4 * FACE), (3, 1))
    crop = crop_window(panorama, 1880, 200)
    np.testing.assert_array_equal(crop[0], np.r_[np.arange(1880, 1920), np.arange(0, 160)])


def test_window_widths_from_field_of_view():
    assert horizontal_width_px(np.radians(90), FACE, hec=True) == FACE
    assert horizontal_width_px(np.radians(45), FACE, hec=True) == FACE // 2  # equi-angular columns
    assert horizontal_width_px(np.radians(60), FACE, hec=False) == round(FACE * np.tan(np.radians(30)))
    assert horizontal_width_px(np.radians(360), FACE, hec=True) == 4 * FACE


def test_geometry_for_a_camera_and_its_elevation_band():
    camera = PinholeCamera(1226, 370, 707.0912, 707.0912, 601.8873, 183.1104)
    low, high = camera_elevation_band_deg(camera)
    assert low == pytest.approx(-np.degrees(np.arctan((370 - 183.1104) / 707.0912)))
    assert high == pytest.approx(np.degrees(np.arctan(183.1104 / 707.0912)))
    geometry = geometry_for_camera(camera, FACE, True, RetrievalConfig())
    assert geometry.width_px == round(camera.horizontal_fov_rad / (2 * np.pi) * 4 * FACE)
    assert geometry.n_windows == 4 * FACE // 40


def test_bad_geometry_is_a_typed_error():
    with pytest.raises(CameraError):
        WindowGeometry(face_px=FACE, width_px=0, stride_px=40, elevation_deg=(-1.0, 1.0))
    with pytest.raises(CameraError):
        WindowGeometry(face_px=FACE, width_px=10, stride_px=0, elevation_deg=(-1.0, 1.0))
    with pytest.raises(CameraError):
        geometry_for_camera(PinholeCamera(10, 10, -5.0, 5.0, 5.0, 5.0), FACE, True, RetrievalConfig())


def test_pixel_elevations_of_the_horizon_and_face_centre():
    # Horizon row at any column; a row above the centre at the face centre column is at +atan(v).
    x = np.array([0.0, 239.5, 1000.0])
    y = np.full(3, FACE / 2 - 0.5)
    np.testing.assert_allclose(pixel_elevations_deg(x, y, FACE, True), 0.0, atol=1e-9)
    assert pixel_elevations_deg(np.array([239.5]), np.array([-0.5]), FACE, False)[0] == pytest.approx(45.0)


def test_preprocess_query_matches_face_angular_resolution():
    camera = PinholeCamera(400, 200, 300.0, 300.0, 199.5, 99.5)
    image = np.random.default_rng(0).integers(0, 255, (200, 400, 3), dtype=np.uint8)
    query = preprocess_query(image, camera, face_px=FACE)
    face_focal = 2 * FACE / np.pi  # HEC pixels per radian at a face centre
    assert query.camera_scaled.fy == pytest.approx(face_focal, rel=0.01)
    assert query.gray.shape == (round(200 * face_focal / 300), round(400 * face_focal / 300))
    assert query.gray.dtype == np.uint8
    with pytest.raises(CameraError):
        preprocess_query(image[:100], camera)


@pytest.mark.parametrize("fy", [1e-300, 1.0])
def test_preprocess_query_refuses_a_working_image_beyond_the_pixel_limit(fy):
    # The working image is the query resized by face focal / fy: fy = 1 asks for a 122k x 61k image, and
    # 1e-300 for more pixels than an int holds; refused before anything is allocated, naming fy and the size.
    camera = PinholeCamera(400, 200, fy, fy, 199.5, 99.5)
    image = np.zeros((200, 400), np.uint8)
    with pytest.raises(CameraError, match=rf"fy={fy:g} resizes the 400x200 image .* working image"):
        preprocess_query(image, camera, face_px=FACE)
    scale, width, height = working_size(PinholeCamera(400, 200, 300.0, 300.0, 199.5, 99.5), FACE)
    assert (width, height) == (round(400 * scale), round(200 * scale))
    with pytest.raises(CameraError, match=r"more than the limit of 1000 pixels"):
        working_size(PinholeCamera(400, 200, 300.0, 300.0, 199.5, 99.5), FACE, max_pixels=1000)
