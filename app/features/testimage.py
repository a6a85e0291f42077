"""A deterministic textured test image and a known homography warp of it: no real data to ship."""

from __future__ import annotations

import cv2
import numpy as np


def textured_image(width: int = 640, height: int = 480, seed: int = 0) -> np.ndarray:
    """8-bit gray scene of random polygons, ellipses and lines over smooth shading and fine noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    image = 90 + 50 * np.sin(xx / 37.0 + rng.uniform(0, 6)) * np.cos(yy / 53.0 + rng.uniform(0, 6))
    image = image.astype(np.float32)
    for _ in range(70):
        colour = float(rng.uniform(0, 255))
        kind = rng.integers(0, 3)
        cx, cy = rng.uniform(0, width), rng.uniform(0, height)
        if kind == 0:
            points = np.stack([cx + rng.uniform(-60, 60, 5), cy + rng.uniform(-60, 60, 5)], 1)
            cv2.fillPoly(image, [points.astype(np.int32)], colour)
        elif kind == 1:
            axes = (int(rng.uniform(5, 45)), int(rng.uniform(5, 45)))
            cv2.ellipse(image, (int(cx), int(cy)), axes, float(rng.uniform(0, 180)), 0, 360, colour, -1)
        else:
            end = (int(cx + rng.uniform(-120, 120)), int(cy + rng.uniform(-120, 120)))
            cv2.line(image, (int(cx), int(cy)), end, colour, int(rng.integers(1, 5)))
    image += rng.normal(0, 6, image.shape).astype(np.float32)
    image = cv2.GaussianBlur(image, (0, 0), 0.8)
    return np.clip(image, 0, 255).astype(np.uint8)


def known_homography(width: int = 640, height: int = 480) -> np.ndarray:
    """3x3 float64 moderate perspective change (rotation ~8°, scale ~0.9, small tilt) about the centre."""
    angle = np.deg2rad(8.0)
    scale = 0.9
    centre = np.array([[1, 0, -width / 2], [0, 1, -height / 2], [0, 0, 1]], np.float64)
    rotate = np.array(
        [
            [scale * np.cos(angle), -scale * np.sin(angle), 0],
            [scale * np.sin(angle), scale * np.cos(angle), 0],
            [0, 0, 1],
        ],
        np.float64,
    )
    tilt = np.array([[1, 0, 0], [0, 1, 0], [1.5e-4, -1.0e-4, 1]], np.float64)
    back = np.array([[1, 0, width / 2 + 10], [0, 1, height / 2 - 6], [0, 0, 1]], np.float64)
    return back @ tilt @ rotate @ centre


def warp(image: np.ndarray, homography: np.ndarray) -> np.ndarray:
    """The image seen through ``homography`` (maps source pixels to destination pixels), same size."""
    height, width = image.shape[:2]
    return cv2.warpPerspective(image, homography, (width, height), flags=cv2.INTER_LINEAR, borderValue=0)


def apply_homography(homography: np.ndarray, points_xy: np.ndarray) -> np.ndarray:
    ones = np.ones((points_xy.shape[0], 1))
    mapped = np.hstack([points_xy.astype(np.float64), ones]) @ homography.T
    return mapped[:, :2] / mapped[:, 2:3]
