"""Camera-side input for cross-modal matching: grayscale + CLAHE, or the illumination-invariant image.

LiDAR reflectance has no shadows; a camera image does. The one-channel illumination-invariant transform
(Maddern et al., "Illumination invariant imaging: applications in robust vision-based localisation, mapping
and classification for autonomous vehicles", ICRA 2014 workshop) removes them for a colour camera::

    I = 0.5 + log G - alpha * log B - (1 - alpha) * log R,   1/lambda_G = alpha/lambda_B + (1-alpha)/lambda_R

Why it works: with narrow-band sensors (peaks lambda_k) and a Planckian illuminant in Wien's approximation,
channel k reads ``log C_k = log(E * S) + log(rho_k * lambda_k^-5) - c2 / (lambda_k * T)``. The weights
(1, -alpha, -(1 - alpha)) sum to zero, so the illumination intensity E (and the geometry term S) cancels;
alpha is chosen so that the colour-temperature term c2/T cancels too. Sunlit and shadowed parts of one
material (direct sun ~5500 K vs blue skylight ~10000 K at a tenth of the intensity) map to the same value.

The price, seen on kitti-odom04: achromatic materials (rho equal in every channel: white paint, grey
asphalt) all map to the same constant, so the invariant erases the contrast of lane markings, the render's
strongest structure. ``mode="blend"`` therefore mixes the (percentile-stretched) invariant with the
grayscale image; ``mode="invariant_clahe"`` adds CLAHE on top. Measured against grayscale + CLAHE in
research/bench_levers.py.
"""

from __future__ import annotations

import cv2
import numpy as np

from app.config import CameraInputConfig
from app.errors import ImageError
from app.features import camera_input
from app.features.camera_input import apply_camera_clahe, check_bgr
from research.config import InvariantInputConfig

CAMERA_INPUT_MODES = (*camera_input.CAMERA_INPUT_MODES, "invariant", "invariant_clahe", "blend")


def alpha_from_peaks(blue_nm: float, green_nm: float, red_nm: float) -> float:
    """The invariant's alpha for sensor peak wavelengths: solves
    1/lambda_G = alpha/lambda_B + (1-alpha)/lambda_R.

    E.g. the Point Grey Bumblebee2's 470/540/620 nm give 0.464 (Maddern et al. use ~0.48 for these sensors).
    """
    if not (0 < blue_nm < green_nm < red_nm):
        raise ImageError(
            f"peak wavelengths must satisfy 0 < blue < green < red, got {blue_nm}, {green_nm}, {red_nm}",
            source="alpha_from_peaks",
        )
    return float((1.0 / green_nm - 1.0 / red_nm) / (1.0 / blue_nm - 1.0 / red_nm))


def illumination_invariant(
    image_bgr: np.ndarray, alpha: float = 0.48, *, source: str = "image"
) -> np.ndarray:
    """Raw invariant 0.5 + log G - alpha log B - (1 - alpha) log R of an 8-bit BGR image, float32 (H, W).

    Channels are taken as (value + 0.5) / 256 so that log never sees 0. Not stretched: values are roughly
    in [-1, 2] and only differences matter.
    """
    image = check_bgr(image_bgr, source)
    if not 0.0 <= alpha <= 1.0:
        raise ImageError(f"alpha must lie in [0, 1], got {alpha}", source=source)
    logs = np.log((image.astype(np.float32) + 0.5) * np.float32(1.0 / 256.0))
    blue, green, red = logs[:, :, 0], logs[:, :, 1], logs[:, :, 2]
    return (0.5 + green - np.float32(alpha) * blue - np.float32(1.0 - alpha) * red).astype(np.float32)


def stretch_to_u8(
    values: np.ndarray,
    low_percentile: float = 1.0,
    high_percentile: float = 99.0,
    mask: np.ndarray | None = None,
) -> np.ndarray:
    """Linear stretch of a float image between two percentiles (of the ``mask`` pixels, default all) to
    uint8."""
    sample = values[mask] if mask is not None else values.ravel()
    sample = sample[np.isfinite(sample)]
    if sample.size == 0:
        return np.zeros(values.shape, np.uint8)
    low, high = np.percentile(sample, [low_percentile, high_percentile])
    if high <= low:
        return np.full(values.shape, 128, np.uint8)
    scaled = (np.nan_to_num(values, nan=low) - low) * np.float32(255.0 / (high - low))
    return np.clip(scaled + 0.5, 0, 255).astype(np.uint8)


def camera_to_gray(
    image: np.ndarray,
    config: InvariantInputConfig | CameraInputConfig | None = None,
    *,
    source: str = "image",
) -> np.ndarray:
    """The one-channel uint8 image the camera side is matched with, per ``config.mode``:

    - ``gray``: plain luminance; ``gray_clahe``: luminance + CLAHE (the pipeline's default preprocessing);
    - ``invariant``: the illumination-invariant image, stretched between ``stretch_percentiles``;
    - ``invariant_clahe``: the same + CLAHE;
    - ``blend``: ``blend_weight`` x stretched invariant + (1 - blend_weight) x luminance, then CLAHE (the
      invariant removes shadows, the luminance keeps the achromatic contrast of white paint on asphalt).

    A gray (H, W) input is accepted for the gray modes only (ImageError for the others).
    """
    config = config or InvariantInputConfig()
    if config.mode in camera_input.CAMERA_INPUT_MODES:
        return camera_input.camera_to_gray(
            image, CameraInputConfig(config.mode, config.clahe_clip, config.clahe_tiles), source=source
        )
    if config.mode not in CAMERA_INPUT_MODES:
        raise ImageError(
            f"unknown camera input mode {config.mode!r}, expected one of {CAMERA_INPUT_MODES}",
            source="CameraInputConfig.mode",
        )
    low, high = config.stretch_percentiles
    gray = stretch_to_u8(illumination_invariant(image, config.alpha, source=source), low, high)
    if config.mode == "blend":
        luminance = cv2.cvtColor(check_bgr(image, source), cv2.COLOR_BGR2GRAY)
        w = float(np.clip(config.blend_weight, 0.0, 1.0))
        gray = cv2.addWeighted(gray, w, luminance, 1.0 - w, 0.0)
    if config.mode in ("invariant_clahe", "blend"):
        gray = apply_camera_clahe(gray, config.clahe_clip, config.clahe_tiles)
    return np.ascontiguousarray(gray)
