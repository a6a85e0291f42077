"""The one interface every local-feature backend implements (learned ONNX or classical OpenCV)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class Features:
    """Local features of one image: keypoints (N, 2) float32 x, y in pixels of the image given to
    ``extract``; scores (N,) float32; descriptors (N, D) float32 (or uint8 for binary descriptors)."""

    keypoints: np.ndarray
    scores: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return int(self.keypoints.shape[0])

    def subset(self, index: np.ndarray) -> Features:
        return Features(self.keypoints[index], self.scores[index], self.descriptors[index])

    @staticmethod
    def empty(descriptor_dim: int, dtype: type = np.float32) -> Features:
        return Features(
            np.zeros((0, 2), np.float32), np.zeros((0,), np.float32), np.zeros((0, descriptor_dim), dtype)
        )


ImageSize = tuple[int, int]  # (width, height)


class FeatureBackend(Protocol):
    """extract: 8-bit grayscale image (H, W) -> Features; extract_map: the same for a map image (a model
    with a map-side extractor describes LiDAR renders with it; otherwise extract).
    match: -> (pairs (M, 2) int64 indices into a and b, scores (M,) float32, higher is better)."""

    name: str
    descriptor_dim: int

    def extract(self, image_gray_u8: np.ndarray, max_keypoints: int = 2048) -> Features: ...

    def extract_map(self, image_gray_u8: np.ndarray, max_keypoints: int = 2048) -> Features: ...

    def match(
        self, features_a: Features, size_a: ImageSize, features_b: Features, size_b: ImageSize
    ) -> tuple[np.ndarray, np.ndarray]: ...
