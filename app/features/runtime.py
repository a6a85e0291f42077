"""onnxruntime plumbing: model files, manifest checks, sessions (one set of options), input checks."""

from __future__ import annotations

import json
import os
from functools import cache
from pathlib import Path

import numpy as np

from app.checksums import file_sha256
from app.errors import ImageError, ModelError

MODELS_DIR = Path(__file__).resolve().parent / "models"
MANIFEST_NAME = "manifest.json"
# The smallest side a learned backend accepts (XFeat and ALIKED work on 32-pixel blocks).
MIN_IMAGE_SIDE = 32


def default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def export_command(backend: str) -> str:
    return f"lidar-reloc models export {backend}"


def read_manifest(model_dir: Path) -> dict:
    path = model_dir / MANIFEST_NAME
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ModelError(f"manifest is not valid JSON ({exc})", source=str(path)) from exc


def model_file(model_dir: Path, filename: str, backend: str) -> Path:
    """Path of one model file, checked against the manifest's sha256; ModelError when missing or altered."""
    path = model_dir / filename
    if not path.is_file():
        raise ModelError(
            f"model file is missing; build it with `{export_command(backend)}` "
            f"(needs the export extra: see app/features/export/__init__.py)",
            source=str(path),
        )
    entry = read_manifest(model_dir).get("files", {}).get(filename)
    if entry is not None and entry.get("sha256") != file_sha256(path):
        raise ModelError(
            f"model file does not match the sha256 in {MANIFEST_NAME}; re-run `{export_command(backend)}`",
            source=str(path),
        )
    return path


@cache
def _shared_cpu_arena() -> None:
    """Register one process-wide CPU arena for every session: an arena each keeps every session's peak."""
    import onnxruntime as ort

    info = ort.OrtMemoryInfo("Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT)
    ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, -1, -1, -1))


@cache
def create_session(path: str, threads: int):
    """One onnxruntime CPU session per (file, thread count) per process."""
    import onnxruntime as ort

    _shared_cpu_arena()
    options = ort.SessionOptions()
    options.add_session_config_entry("session.use_env_allocators", "1")
    options.add_session_config_entry("session.set_denormal_as_zero", "1")
    options.intra_op_num_threads = threads
    # No spin-waiting: layered matchers and concurrent requests would fight over the cores.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(path, sess_options=options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors for corrupt files
        raise ModelError(f"onnxruntime cannot load the model ({exc})", source=path) from exc


def check_gray_u8(image: np.ndarray, source: str, min_side: int = 1) -> np.ndarray:
    """The one input check of every backend: a 2-D uint8 array of at least ``min_side`` pixels a side."""
    if not isinstance(image, np.ndarray):
        raise ImageError(f"expected a numpy array, got {type(image).__name__}", source=source)
    if image.ndim == 3 and image.shape[2] in (3, 4):
        raise ImageError(
            f"expected a grayscale image (H, W), got a colour image of shape {image.shape}; "
            "convert it first (cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))",
            source=source,
        )
    if image.ndim != 2:
        raise ImageError(
            f"expected a grayscale image of shape (H, W), got shape {image.shape}", source=source
        )
    if image.dtype != np.uint8:
        raise ImageError(f"expected dtype uint8 (8-bit grayscale), got {image.dtype}", source=source)
    if min(image.shape) < min_side:
        raise ImageError(
            f"image of {image.shape[1]}x{image.shape[0]} px is too small "
            f"(needs at least {min_side} px a side)",
            source=source,
        )
    return np.ascontiguousarray(image)


def check_max_keypoints(max_keypoints: int) -> int:
    if (
        isinstance(max_keypoints, bool)
        or not isinstance(max_keypoints, (int, np.integer))
        or max_keypoints < 1
    ):
        raise ValueError(f"max_keypoints must be a positive integer, got {max_keypoints!r}")
    return int(max_keypoints)


def check_size(size: tuple[int, int], source: str) -> tuple[float, float]:
    """(width, height) of the image a feature set came from, as positive numbers."""
    try:
        width, height = float(size[0]), float(size[1])
    except (TypeError, ValueError, IndexError) as exc:
        raise ImageError(f"image size must be (width, height), got {size!r}", source=source) from exc
    if not (width > 0 and height > 0 and np.isfinite(width) and np.isfinite(height)):
        raise ImageError(f"image size must be positive (width, height), got {size!r}", source=source)
    return width, height
