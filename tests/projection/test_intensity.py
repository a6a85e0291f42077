"""Whole-map rank equalization and CLAHE."""

import numpy as np
import pytest

from app.errors import PointCloudError
from app.projection.intensity import apply_clahe, equalize_map_intensity, rescale_map_intensity


def test_equalization_is_monotone_uniform_and_in_unit_range():
    rng = np.random.default_rng(0)
    raw = rng.gamma(0.5, 0.1, 100_000).astype(np.float32)  # a skewed, reflectance-like distribution
    eq = equalize_map_intensity(raw)
    assert eq.dtype == np.float32 and eq.min() == 0.0 and eq.max() == 1.0
    order = np.argsort(raw)
    assert np.all(np.diff(eq[order]) >= 0)
    # Uniform: every decile holds a tenth of the points.
    np.testing.assert_allclose(np.histogram(eq, bins=10, range=(0, 1))[0] / raw.size, 0.1, atol=0.002)


def test_ties_share_one_value():
    eq = equalize_map_intensity(np.array([0.0, 0.0, 0.0, 0.5, 1.0], np.float32))
    assert eq[0] == eq[1] == eq[2] == pytest.approx(0.25)
    assert eq[4] == 1.0


def test_rescale_is_linear():
    np.testing.assert_allclose(rescale_map_intensity(np.array([10.0, 20.0, 30.0])), [0, 0.5, 1])
    np.testing.assert_array_equal(rescale_map_intensity(np.array([3.0, 3.0])), [0, 0])


def test_bad_intensities_are_typed_errors():
    with pytest.raises(PointCloudError, match="NaN"):
        equalize_map_intensity(np.array([0.1, np.nan]), source="m.pcd")
    with pytest.raises(PointCloudError):
        equalize_map_intensity(np.zeros(0))


def test_clahe_stretches_low_local_contrast():
    rng = np.random.default_rng(1)
    image = (120 + rng.integers(0, 8, (96, 384))).astype(np.uint8)  # contrast of 8 grey levels
    out = apply_clahe(image, clip=2.5, tiles=4)
    assert out.shape == image.shape and out.dtype == np.uint8
    assert out.std() > 2 * image.std()
    with pytest.raises(ValueError):
        apply_clahe(image.astype(np.float32), 2.5, 4)


def test_voxel_smoothing_averages_a_surface_and_keeps_separate_surfaces_apart():
    from app.projection.intensity import smooth_intensity_in_voxels

    rng = np.random.default_rng(0)
    # Two patches 1 m apart, one dark and one bright, each with speckle on every return.
    dark = np.column_stack([rng.uniform(0.0, 0.1, 500), rng.uniform(0.0, 0.1, 500), np.zeros(500)])
    bright = dark + np.array([1.0, 0.0, 0.0])
    xyz = np.vstack([dark, bright])
    intensity = np.concatenate([0.2 + rng.normal(0, 0.1, 500), 0.8 + rng.normal(0, 0.1, 500)])
    smoothed = smooth_intensity_in_voxels(xyz, intensity, 0.5)
    np.testing.assert_allclose(smoothed[:500], intensity[:500].mean(), rtol=1e-5)
    np.testing.assert_allclose(smoothed[500:], intensity[500:].mean(), rtol=1e-5)
    assert np.std(smoothed[:500]) < 1e-6 < np.std(intensity[:500])
    assert smooth_intensity_in_voxels(xyz, intensity, 0.0) is intensity
