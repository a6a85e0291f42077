"""Classical backends that need no model file: OpenCV SIFT and ORB with Lowe's ratio test.

Used by tests that must run anywhere and as the baseline in evaluations.
"""

from __future__ import annotations

import cv2
import numpy as np

from app.features.base import Features, ImageSize


def _as_gray_u8(image: np.ndarray) -> np.ndarray:
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected an 8-bit grayscale image, got shape {image.shape} dtype {image.dtype}")
    return image


class OpenCVBackend:
    """SIFT (float 128-d, L2) or ORB (binary 32-byte, Hamming); mutual nearest neighbours + ratio test."""

    def __init__(self, kind: str = "sift", ratio: float = 0.8) -> None:
        if kind not in ("sift", "orb"):
            raise ValueError(f"unknown classical backend {kind!r}")
        self.name = kind
        self.ratio = ratio
        self.descriptor_dim = 128 if kind == "sift" else 32
        self._norm = cv2.NORM_L2 if kind == "sift" else cv2.NORM_HAMMING

    def _detector(self, max_keypoints: int):
        if self.name == "sift":
            return cv2.SIFT_create(nfeatures=max_keypoints)
        return cv2.ORB_create(nfeatures=max_keypoints)

    def extract(self, image_gray_u8: np.ndarray, max_keypoints: int = 2048) -> Features:
        image = _as_gray_u8(image_gray_u8)
        dtype = np.float32 if self.name == "sift" else np.uint8
        keypoints, descriptors = self._detector(max_keypoints).detectAndCompute(image, None)
        if descriptors is None or len(keypoints) == 0:
            return Features.empty(self.descriptor_dim, dtype)
        order = np.argsort([-k.response for k in keypoints])[:max_keypoints]
        xy = np.array([keypoints[i].pt for i in order], np.float32).reshape(-1, 2)
        scores = np.array([keypoints[i].response for i in order], np.float32)
        return Features(xy, scores, descriptors[order].astype(dtype))

    def match(
        self, features_a: Features, size_a: ImageSize, features_b: Features, size_b: ImageSize
    ) -> tuple[np.ndarray, np.ndarray]:
        empty = (np.zeros((0, 2), np.int64), np.zeros((0,), np.float32))
        if len(features_a) < 2 or len(features_b) < 2:
            return empty
        matcher = cv2.BFMatcher(self._norm)
        knn = matcher.knnMatch(features_a.descriptors, features_b.descriptors, k=2)
        backward = matcher.match(features_b.descriptors, features_a.descriptors)
        best_a_for_b = {m.queryIdx: m.trainIdx for m in backward}
        pairs, scores = [], []
        for candidates in knn:
            if len(candidates) < 2:
                continue
            first, second = candidates
            if first.distance < self.ratio * second.distance and best_a_for_b.get(first.trainIdx) == first.queryIdx:
                pairs.append((first.queryIdx, first.trainIdx))
                scores.append(1.0 - first.distance / max(second.distance, 1e-9))
        if not pairs:
            return empty
        return np.array(pairs, np.int64), np.array(scores, np.float32)
