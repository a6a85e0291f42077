"""Procedural texture primitives: box-filtered patterns keep their mean, hashes are deterministic."""

from __future__ import annotations

import numpy as np

from app.synthetic.textures import fbm, glyphs, hash01, pulse, stripes, value_noise


def test_pulse_is_the_exact_box_filter_of_an_indicator():
    d = np.linspace(-3, 3, 600001)
    step = d[1] - d[0]
    for footprint in (0.01, 0.3, 2.0):
        cov = pulse(d, 0.25, footprint)
        assert cov.min() >= 0 and cov.max() <= 1 + 1e-12
        assert np.sum(cov) * step == np.float64(np.sum(cov) * step)
        np.testing.assert_allclose(np.sum(cov) * step, 0.5, rtol=1e-4)  # area preserved: 2 x half width
    sharp = pulse(d, 0.25, 1e-6)
    np.testing.assert_array_equal(sharp[np.abs(d) < 0.24] > 0.99, True)
    np.testing.assert_array_equal(sharp[np.abs(d) > 0.26] < 0.01, True)


def test_stripes_fade_to_their_mean_when_the_footprint_exceeds_the_period():
    x = np.linspace(0, 10, 10001)
    assert stripes(x, 1.0, 0.1, 0.001).max() > 0.99
    np.testing.assert_allclose(stripes(x, 1.0, 0.1, 5.0), 0.2)
    np.testing.assert_allclose(stripes(x, 1.0, 0.1, 0.05).mean(), 0.2, atol=0.01)


def test_noise_and_glyphs_are_deterministic_and_bounded():
    rng = np.random.default_rng(0)
    u, v = rng.uniform(-100, 100, 5000), rng.uniform(-100, 100, 5000)
    n = value_noise(u, v, 0.7, 3)
    assert n.min() >= 0 and n.max() <= 1
    np.testing.assert_array_equal(n, value_noise(u, v, 0.7, 3))
    assert not np.allclose(n, value_noise(u, v, 0.7, 4))
    f_fine, f_coarse = fbm(u, v, 1.0, 1, 0.001), fbm(u, v, 1.0, 1, 10.0)
    assert f_fine.std() > 0.05 and np.all(f_coarse == 0)  # all octaves finer than the footprint fade out
    g = glyphs(u, v, 0.4, 0.6, 7, 0.001)
    assert set(np.unique(g)) <= {0.0, 1.0} and 0.1 < g.mean() < 0.9
    h = hash01(np.arange(-5, 5), 3, seed=2)
    np.testing.assert_array_equal(h, hash01(np.arange(-5, 5), 3, seed=2))
    assert len(np.unique(h)) == 10
