"""OpenCV SIFT and ORB with Lowe's ratio test: no model file, so tests run anywhere."""

from __future__ import annotations

import cv2
import numpy as np

from app.features.base import Features, ImageSize
from app.features.runtime import check_gray_u8, check_max_keypoints, check_size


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
            return cv2.SIFT.create(nfeatures=max_keypoints)
        return cv2.ORB.create(nfeatures=max_keypoints)

    def extract(self, image_gray_u8: np.ndarray, max_keypoints: int = 2048) -> Features:
        image = check_gray_u8(image_gray_u8, f"{self.name}.extract")
        max_keypoints = check_max_keypoints(max_keypoints)
        dtype = np.float32 if self.name == "sift" else np.uint8
        keypoints, descriptors = self._detector(max_keypoints).detectAndCompute(image, None)
        if descriptors is None or len(keypoints) == 0:
            return Features.empty(self.descriptor_dim, dtype)
        xy = np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2)
        response = np.array([k.response for k in keypoints], np.float32)
        order = np.argsort(-response, kind="stable")[:max_keypoints]
        return Features(xy[order], response[order], descriptors[order].astype(dtype))

    def extract_map(self, image_gray_u8: np.ndarray, max_keypoints: int = 2048) -> Features:
        return self.extract(image_gray_u8, max_keypoints)  # one detector for both modalities

    def match(
        self, features_a: Features, size_a: ImageSize, features_b: Features, size_b: ImageSize
    ) -> tuple[np.ndarray, np.ndarray]:
        check_size(size_a, f"{self.name}.match size_a")
        check_size(size_b, f"{self.name}.match size_b")
        empty = (np.zeros((0, 2), np.int64), np.zeros((0,), np.float32))
        if len(features_a) < 2 or len(features_b) < 2:
            return empty
        matcher = cv2.BFMatcher(self._norm)
        knn = matcher.knnMatch(features_a.descriptors, features_b.descriptors, k=2)
        knn = [pair for pair in knn if len(pair) == 2]
        if not knn:
            return empty
        query = np.array([p[0].queryIdx for p in knn], np.int64)
        train = np.array([p[0].trainIdx for p in knn], np.int64)
        first = np.array([p[0].distance for p in knn], np.float32)
        second = np.array([p[1].distance for p in knn], np.float32)
        backward = matcher.match(features_b.descriptors, features_a.descriptors)
        best_a_for_b = np.full(len(features_b), -1, np.int64)
        best_a_for_b[[m.queryIdx for m in backward]] = [m.trainIdx for m in backward]
        keep = (first < self.ratio * second) & (best_a_for_b[train] == query)
        if not np.any(keep):
            return empty
        scores = 1.0 - first[keep] / np.maximum(second[keep], 1e-9)
        return np.stack([query[keep], train[keep]], axis=1), scores.astype(np.float32)
