"""Local features and matchers behind one interface (base.FeatureBackend), built once per process."""

from __future__ import annotations

import threading
from pathlib import Path

from app.config import BACKENDS
from app.features.base import FeatureBackend, Features, ImageSize
from app.features.classical import OpenCVBackend
from app.features.learned import AlikedBackend, XFeatBackend
from app.features.runtime import default_threads

BACKEND_NAMES = BACKENDS
# XFeat descriptors trained on generated towns only: the cross-modal model for streets nobody trained on.
GENERAL_MODEL_DIR = Path(__file__).resolve().parent / "models" / "general"
MODEL_NAMES = ("general", "bundled")


def resolve_model_dir(model: str | Path | None) -> Path | None:
    """ "general" -> GENERAL_MODEL_DIR, "bundled" or None -> None (the package's XFeat), else a folder."""
    if model is None or str(model) == "bundled":
        return None
    if str(model) == "general":
        return GENERAL_MODEL_DIR
    return Path(model)


# The process's one backend cache (the service's maps and ingest worker share it too), keyed by
# (name, threads, adaptive matching, resolved model folder); built under the lock, so once per key.
_cache: dict[tuple[str, int, bool, str | None], FeatureBackend] = {}
_lock = threading.Lock()


def get_backend(
    name: str = "xfeat",
    threads: int | None = None,
    *,
    adaptive_matching: bool = True,
    model_dir: str | Path | None = None,
) -> FeatureBackend:
    """The process-wide backend ``name``; learned ones: ``adaptive_matching`` (LightGlue's early stopping and
    pruning), ``model_dir`` (default: the bundled models); ModelError names the export command to run."""
    if name not in BACKEND_NAMES:
        raise ValueError(f"unknown feature backend {name!r}; expected one of {', '.join(BACKEND_NAMES)}")
    if threads is not None and (not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
    if model_dir is not None and name not in ("xfeat", "aliked"):
        raise ValueError(f"model_dir applies to the learned backends only, not {name!r}")
    folder = str(Path(model_dir).resolve()) if model_dir is not None else None
    key = (name, threads or default_threads(), bool(adaptive_matching), folder)
    with _lock:
        backend = _cache.get(key)
        if backend is None:
            backend = _build(name, key[1], key[2], folder)
            _cache[key] = backend
        return backend


def _build(name: str, threads: int, adaptive: bool, model_dir: str | None = None) -> FeatureBackend:
    if name == "xfeat":
        return XFeatBackend(model_dir=model_dir, threads=threads, adaptive_matching=adaptive)
    if name == "aliked":
        return AlikedBackend(model_dir=model_dir, threads=threads, adaptive_matching=adaptive)
    return OpenCVBackend(name)


__all__ = [
    "BACKEND_NAMES",
    "GENERAL_MODEL_DIR",
    "MODEL_NAMES",
    "FeatureBackend",
    "Features",
    "ImageSize",
    "get_backend",
    "resolve_model_dir",
]
