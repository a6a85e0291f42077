"""The illumination-invariant transform on a synthetic shadowed patch with a physical camera model.

Scene: two materials (left / right half) under direct sun (5500 K) on the bottom half and under blue
skylight only (12000 K, 12 % of the intensity) on the top half, imaged by narrow-band sensors at the
Point Grey peaks (470 / 540 / 620 nm) with Wien's approximation, quantized to 8 bits. Known answer: with
alpha from the peaks the invariant is the same on both sides of the shadow edge (up to quantization) while
the materials stay apart; grayscale is not.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import ImageError
from research.config import InvariantInputConfig
from research.invariant import alpha_from_peaks, camera_to_gray, illumination_invariant

PEAKS_NM = {"b": 470.0, "g": 540.0, "r": 620.0}
C2_NM_K = 1.4388e7  # second radiation constant in nm K


def _planck_wien(peak_nm: float, temperature_k: float) -> float:
    return peak_nm**-5 * np.exp(-C2_NM_K / (peak_nm * temperature_k))


def _channel(reflectance: float, peak_nm: float, temperature_k: float, intensity: float) -> float:
    """Sensor reading; ``intensity`` is the illuminant's power at the green peak (relative)."""
    return (
        intensity
        * reflectance
        * _planck_wien(peak_nm, temperature_k)
        / _planck_wien(PEAKS_NM["g"], temperature_k)
    )


def shadowed_patch(size: int = 64) -> np.ndarray:
    """uint8 BGR (size, size, 3): materials left/right, shadow (skylight only) on the top half."""
    materials = [{"b": 0.15, "g": 0.35, "r": 0.55}, {"b": 0.45, "g": 0.50, "r": 0.20}]
    lights = [(12000.0, 0.12), (5500.0, 1.0)]  # (colour temperature, intensity): top shadow, bottom sun
    raw = np.zeros((size, size, 3))
    half = size // 2
    for row, (temperature, intensity) in enumerate(lights):
        for col, rho in enumerate(materials):
            pixel = [_channel(rho[k], PEAKS_NM[k], temperature, intensity) for k in ("b", "g", "r")]
            raw[row * half : (row + 1) * half, col * half : (col + 1) * half] = pixel
    raw *= 230.0 / raw.max()  # exposure: the brightest channel just below saturation
    return np.clip(np.rint(raw), 0, 255).astype(np.uint8)


def _quadrant_means(image: np.ndarray) -> np.ndarray:
    """Means of the 4 quadrants (inset by 4 px), as [[shadow A, shadow B], [sun A, sun B]]."""
    h = image.shape[0] // 2
    return np.array(
        [
            [image[r * h + 4 : (r + 1) * h - 4, c * h + 4 : (c + 1) * h - 4].mean() for c in (0, 1)]
            for r in (0, 1)
        ]
    )


@pytest.fixture(scope="module")
def patch() -> np.ndarray:
    return shadowed_patch()


def test_alpha_from_peaks_cancels_colour_temperature():
    alpha = alpha_from_peaks(PEAKS_NM["b"], PEAKS_NM["g"], PEAKS_NM["r"])
    # The defining identity, and the range reported for Point Grey sensors.
    assert 1 / PEAKS_NM["g"] == pytest.approx(alpha / PEAKS_NM["b"] + (1 - alpha) / PEAKS_NM["r"])
    assert 0.4 < alpha < 0.52


def test_invariant_removes_the_shadow_but_keeps_the_materials(patch):
    alpha = alpha_from_peaks(PEAKS_NM["b"], PEAKS_NM["g"], PEAKS_NM["r"])
    invariant = _quadrant_means(illumination_invariant(patch, alpha))
    log_gray = _quadrant_means(np.log(patch.astype(np.float64).mean(axis=2) + 0.5))
    shadow_step_invariant = np.abs(invariant[0] - invariant[1]).max()
    shadow_step_gray = np.abs(log_gray[0] - log_gray[1]).min()
    material_step_invariant = np.abs(invariant[:, 0] - invariant[:, 1]).min()
    assert shadow_step_gray > 1.5  # the shadow is a factor ~5-8 in brightness
    assert shadow_step_invariant < 0.05  # quantization of the dark shadow side is what remains
    assert material_step_invariant > 10 * shadow_step_invariant


def test_a_wrong_alpha_leaves_the_shadow_in(patch):
    right = alpha_from_peaks(PEAKS_NM["b"], PEAKS_NM["g"], PEAKS_NM["r"])
    steps = {}
    for alpha in (right, 0.0, 1.0):
        means = _quadrant_means(illumination_invariant(patch, alpha))
        steps[alpha] = np.abs(means[0] - means[1]).max()
    assert steps[0.0] > 5 * steps[right] and steps[1.0] > 5 * steps[right]


def test_camera_to_gray_modes_shadow_contrast(patch):
    def edge_contrast(mode: str) -> float:
        out = camera_to_gray(patch, InvariantInputConfig(mode=mode))
        assert out.dtype == np.uint8 and out.shape == patch.shape[:2]
        q = _quadrant_means(out.astype(np.float64))
        return float(np.abs(q[0] - q[1]).max() / max(np.abs(q[:, 0] - q[:, 1]).min(), 1.0))

    # Shadow-edge step relative to the material step: large for luminance, small for the invariant,
    # in between for the blend.
    gray, invariant, blend = edge_contrast("gray"), edge_contrast("invariant"), edge_contrast("blend")
    assert invariant < 0.1 < gray
    assert invariant < blend < gray


def test_gray_modes_accept_gray_and_invariant_modes_refuse_it(patch):
    gray = camera_to_gray(patch, InvariantInputConfig(mode="gray"))
    assert np.array_equal(camera_to_gray(gray, InvariantInputConfig(mode="gray")), gray)
    with pytest.raises(ImageError, match="colour"):
        camera_to_gray(gray, InvariantInputConfig(mode="invariant"))
    with pytest.raises(ImageError, match="8-bit"):
        illumination_invariant(patch.astype(np.float32))
    with pytest.raises(ImageError, match="unknown camera input mode"):
        camera_to_gray(patch, InvariantInputConfig(mode="sepia"))
    with pytest.raises(ImageError, match="blue < green < red"):
        alpha_from_peaks(620.0, 540.0, 470.0)
