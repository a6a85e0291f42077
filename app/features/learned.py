"""Learned backends run through onnxruntime: XFeat + LighterGlue (default) and ALIKED-n16 + LightGlue.

The ONNX files come from ``lidar-reloc models export`` (app/features/export); their graphs are described in
app/features/export/graphs.py. Sessions are created once per process (runtime.create_session).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from app.errors import ImageError
from app.features.base import Features, ImageSize
from app.features.runtime import (
    MIN_IMAGE_SIDE,
    MODELS_DIR,
    check_gray_u8,
    check_max_keypoints,
    check_size,
    create_session,
    default_threads,
    model_file,
)

# LightGlue's filter_matches threshold, the same in both packages.
MATCH_THRESHOLD = 0.1

XFEAT_FILE = "xfeat.onnx"
LIGHTERGLUE_FILE = "lighterglue_xfeat.onnx"
ALIKED_FILE = "aliked_n16.onnx"
LIGHTGLUE_ALIKED_FILE = "lightglue_aliked.onnx"


class LightGlueMatcher:
    """Runs an exported (Lighter/Light)Glue graph on one pair and applies the match threshold."""

    def __init__(self, session, descriptor_dim: int, threshold: float = MATCH_THRESHOLD) -> None:
        self._session = session
        self._inputs = [i.name for i in session.get_inputs()]
        self.descriptor_dim = descriptor_dim
        self.threshold = threshold

    def _check(self, features: Features, which: str) -> None:
        d = features.descriptors
        if d.ndim != 2 or d.shape[1] != self.descriptor_dim or features.keypoints.shape != (d.shape[0], 2):
            raise ImageError(
                f"features {which} do not fit this matcher: keypoints {features.keypoints.shape}, "
                f"descriptors {d.shape}, expected (N, 2) and (N, {self.descriptor_dim})",
                source="match",
            )

    def match(
        self, features_a: Features, size_a: ImageSize, features_b: Features, size_b: ImageSize
    ) -> tuple[np.ndarray, np.ndarray]:
        wa, ha = check_size(size_a, "match size_a")
        wb, hb = check_size(size_b, "match size_b")
        self._check(features_a, "a")
        self._check(features_b, "b")
        if len(features_a) == 0 or len(features_b) == 0:
            return np.zeros((0, 2), np.int64), np.zeros((0,), np.float32)
        feed = dict(
            zip(
                self._inputs,
                (
                    np.ascontiguousarray(features_a.keypoints[None], np.float32),
                    np.ascontiguousarray(features_b.keypoints[None], np.float32),
                    np.ascontiguousarray(features_a.descriptors[None], np.float32),
                    np.ascontiguousarray(features_b.descriptors[None], np.float32),
                    np.array([[wa, ha]], np.float32),
                    np.array([[wb, hb]], np.float32),
                ),
            )
        )
        best, score = self._session.run(None, feed)
        index_a = np.flatnonzero(score > self.threshold)
        pairs = np.stack([index_a, best[index_a]], axis=1).astype(np.int64)
        return pairs, score[index_a].astype(np.float32)


class _LearnedBackend:
    """Shared part of the learned backends: one extractor and one matcher session."""

    name: str
    descriptor_dim: int
    files: tuple[str, str]

    def __init__(self, model_dir: Path | None = None, threads: int | None = None) -> None:
        model_dir = Path(model_dir) if model_dir is not None else MODELS_DIR
        threads = threads or default_threads()
        extractor, matcher = (model_file(model_dir, name, self.name) for name in self.files)
        self._extractor = create_session(str(extractor), threads)
        self._matcher = LightGlueMatcher(create_session(str(matcher), threads), self.descriptor_dim)

    def _detect(self, image_gray_u8: np.ndarray, max_keypoints: int, model_input):
        """Checked input -> model input -> raw (keypoints, scores, descriptors) of the extractor graph."""
        image = check_gray_u8(image_gray_u8, f"{self.name}.extract", MIN_IMAGE_SIDE)
        top_k = check_max_keypoints(max_keypoints)
        x, geometry = model_input(image)
        outputs = self._extractor.run(None, {"image": x, "top_k": np.array(top_k, np.int64)})
        return image.shape, geometry, outputs

    def match(
        self, features_a: Features, size_a: ImageSize, features_b: Features, size_b: ImageSize
    ) -> tuple[np.ndarray, np.ndarray]:
        return self._matcher.match(features_a, size_a, features_b, size_b)


class XFeatBackend(_LearnedBackend):
    """XFeat keypoints + 64-d descriptors, matched with LighterGlue.

    The image is resized (bilinear, as XFeat's own preprocess_tensor) to the largest multiples of 32 not above
    its size, and keypoints are scaled back to the input's pixels; TopK padding rows are dropped.
    """

    name = "xfeat"
    descriptor_dim = 64
    files = (XFEAT_FILE, LIGHTERGLUE_FILE)

    @staticmethod
    def model_input(image: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
        """(1, 1, H32, W32) float32 in [0, 1] and the (x, y) factors from model pixels to input pixels."""
        height, width = image.shape
        h32, w32 = (height // 32) * 32, (width // 32) * 32
        x = image.astype(np.float32) / np.float32(255.0)
        if (h32, w32) != (height, width):
            x = cv2.resize(x, (w32, h32), interpolation=cv2.INTER_LINEAR)
        return x[None, None], (width / w32, height / h32)

    def extract(self, image_gray_u8: np.ndarray, max_keypoints: int = 2048) -> Features:
        _, (sx, sy), (keypoints, scores, descriptors) = self._detect(image_gray_u8, max_keypoints, self.model_input)
        keep = scores > 0
        keypoints = keypoints[keep] * np.array([sx, sy], np.float32)
        return Features(keypoints.astype(np.float32), scores[keep], descriptors[keep])


class AlikedBackend(_LearnedBackend):
    """ALIKED-n16 keypoints (sub-pixel) + 128-d descriptors, matched with LightGlue (ALIKED weights).

    The image is replicate-padded to multiples of 32 here (ALIKED's InputPadder split: half before, half
    after), keypoints are shifted back and those that fall in the padding are dropped.
    """

    name = "aliked"
    descriptor_dim = 128
    files = (ALIKED_FILE, LIGHTGLUE_ALIKED_FILE)

    @staticmethod
    def model_input(image: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """(1, 1, H32, W32) float32 in [0, 1] and the (left, top) padding."""
        height, width = image.shape
        pad_h = (-height) % 32
        pad_w = (-width) % 32
        top, left = pad_h // 2, pad_w // 2
        x = image.astype(np.float32) / np.float32(255.0)
        if pad_h or pad_w:
            x = np.pad(x, ((top, pad_h - top), (left, pad_w - left)), mode="edge")
        return x[None, None], (left, top)

    def extract(self, image_gray_u8: np.ndarray, max_keypoints: int = 2048) -> Features:
        (height, width), (left, top), (keypoints, scores, descriptors) = self._detect(
            image_gray_u8, max_keypoints, self.model_input
        )
        keypoints = keypoints - np.array([left, top], np.float32)
        inside = (
            (keypoints[:, 0] >= 0) & (keypoints[:, 0] <= width - 1)
            & (keypoints[:, 1] >= 0) & (keypoints[:, 1] <= height - 1)
        )
        keep = (scores >= 0) & inside
        return Features(keypoints[keep].astype(np.float32), scores[keep], descriptors[keep])
