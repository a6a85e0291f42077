"""Synthetic scenes with known geometry for the projection tests."""

import numpy as np
import pytest

from app.io.types import PointCloud


def grid_plane(origin, axis_a, axis_b, extent_a, extent_b, spacing, rng):
    """Points on the plane origin + s*a + t*b, s in [0, extent_a], t in [0, extent_b], random intensity."""
    s, t = np.meshgrid(np.arange(0, extent_a, spacing), np.arange(0, extent_b, spacing), indexing="ij")
    xyz = np.asarray(origin) + s.reshape(-1, 1) * np.asarray(axis_a) + t.reshape(-1, 1) * np.asarray(axis_b)
    return xyz, rng.uniform(0.0, 1.0, len(xyz)).astype(np.float32)


@pytest.fixture(scope="module")
def street_cloud() -> PointCloud:
    """A 30 m street along x: ground at z = -1.7, walls at y = +-5 up to z = 3 (10 cm grid)."""
    rng = np.random.default_rng(0)
    parts = [
        grid_plane([-15, -5, -1.7], [1, 0, 0], [0, 1, 0], 30, 10, 0.1, rng),
        grid_plane([-15, 5, -1.7], [1, 0, 0], [0, 0, 1], 30, 4.7, 0.1, rng),
        grid_plane([-15, -5, -1.7], [1, 0, 0], [0, 0, 1], 30, 4.7, 0.1, rng),
    ]
    xyz = np.concatenate([p[0] for p in parts])
    intensity = np.concatenate([p[1] for p in parts])
    return PointCloud(xyz, intensity, source="synthetic street")
