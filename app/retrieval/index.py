"""Window descriptors in a FAISS inner-product index (entry i: window ``i % n_windows`` of panorama
``i // n_windows``; an empty window is zero, scoring 0), and their files."""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import faiss
import numpy as np
from scipy import sparse

from app.errors import MapDatabaseError
from app.retrieval.descriptors import GlobalEncoder, l2_normalize_rows, one_faiss_thread, train_pca
from app.retrieval.windows import WindowGeometry, window_membership


class PanoramaKeypoints(Protocol):
    """Per-panorama keypoints as retrieval reads them: one panorama at a time (a map need not hold all)."""

    @property
    def n_panoramas(self) -> int: ...

    @property
    def descriptor_dim(self) -> int: ...

    def of_panorama(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(panorama columns, viewing elevations deg, unit descriptors) of panorama k."""
        ...

    def prefetch(self, ks: Iterable[int]) -> None:
        """Make of_panorama(k) cheap for each k of ks (read ahead, together); a no-op in memory."""
        ...

    def descriptor_sample(self, max_count: int, seed: int) -> np.ndarray:
        """Unit descriptors of at most max_count keypoints drawn without replacement (all when fewer)."""
        ...


def sample_rows(n_rows: int, max_count: int, seed: int) -> np.ndarray:
    """Row indices of a descriptor sample: all rows, or max_count drawn by default_rng(seed)."""
    if n_rows <= max_count:
        return np.arange(n_rows)
    return np.random.default_rng(seed).choice(n_rows, max_count, replace=False)


@dataclass(frozen=True)
class MapKeypoints:
    """Every panorama's keypoints in memory, concatenated: panorama k owns offsets[k]:offsets[k+1]."""

    columns: np.ndarray  # (N,) float panorama x
    elevations_deg: np.ndarray  # (N,) viewing elevation
    descriptors: np.ndarray  # (N, D) float32 unit vectors
    offsets: np.ndarray

    @property
    def n_panoramas(self) -> int:
        return len(self.offsets) - 1

    def of_panorama(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        span = slice(int(self.offsets[k]), int(self.offsets[k + 1]))
        return self.columns[span], self.elevations_deg[span], self.descriptors[span]

    @property
    def descriptor_dim(self) -> int:
        return int(self.descriptors.shape[1])

    def prefetch(self, ks: Iterable[int]) -> None:
        """Nothing to read: every panorama is in memory."""

    def descriptor_sample(self, max_count: int, seed: int) -> np.ndarray:
        return self.descriptors[sample_rows(len(self.descriptors), max_count, seed)]


INDEX_PRECISIONS = ("float32", "float16")


def empty_faiss_index(dim: int, precision: str) -> faiss.Index:
    """An inner-product index storing float32 (flat) or float16 (scalar quantizer) descriptors."""
    if precision not in INDEX_PRECISIONS:
        raise MapDatabaseError(f"unknown index precision {precision!r}; expected one of {INDEX_PRECISIONS}")
    if precision == "float16":
        return faiss.IndexScalarQuantizer(dim, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_INNER_PRODUCT)
    return faiss.IndexFlatIP(dim)


class WindowIndex:
    """Global descriptors of all sliding windows of all panoramas, searchable by inner product; the FAISS
    index is their only copy (a float32 flat index, or a float16 scalar quantizer at half the memory)."""

    def __init__(
        self, geometry: WindowGeometry, encoder: GlobalEncoder, faiss_index: faiss.Index, n_panoramas: int
    ) -> None:
        self.geometry = geometry
        self.encoder = encoder
        self.faiss_index = faiss_index
        self.n_panoramas = n_panoramas

    @classmethod
    def from_descriptors(
        cls,
        geometry: WindowGeometry,
        encoder: GlobalEncoder,
        descriptors: np.ndarray,
        n_panoramas: int,
        precision: str = "float32",
    ) -> WindowIndex:
        index = empty_faiss_index(descriptors.shape[1], precision)
        index.add(np.ascontiguousarray(descriptors, np.float32))
        return cls(geometry, encoder, index, n_panoramas)

    @property
    def n_windows(self) -> int:
        return self.geometry.n_windows

    @property
    def precision(self) -> str:
        return "float32" if isinstance(self.faiss_index, faiss.IndexFlat) else "float16"

    @property
    def descriptors(self) -> np.ndarray:
        """(M * n_windows, dim) float32: a view of a flat index's storage, else decoded (a copy)."""
        index = self.faiss_index
        if isinstance(index, faiss.IndexFlat):
            view = faiss.rev_swig_ptr(index.get_xb(), index.ntotal * index.d)
            return np.asarray(view).reshape(index.ntotal, index.d)
        return index.reconstruct_n(0, index.ntotal)

    def window_descriptors(self, ids: np.ndarray) -> np.ndarray:
        """(len(ids), dim) float32 descriptors of the given windows."""
        one_faiss_thread()
        if isinstance(self.faiss_index, faiss.IndexFlat):
            return self.descriptors[ids]
        return self.faiss_index.reconstruct_batch(np.ascontiguousarray(ids, np.int64))

    def search(
        self, query_descriptor: np.ndarray, allowed: np.ndarray, n_panoramas: int
    ) -> list[tuple[int, int, float]]:
        """Best first (panorama_id, best window, similarity) over the (M, n_windows) ``allowed`` windows."""
        one_faiss_thread()
        allowed_ids = np.flatnonzero(allowed.ravel()).astype(np.int64)
        if len(allowed_ids) == 0 or n_panoramas <= 0:
            return []
        # Each panorama has at most n_windows entries, so this many hits hold >= n_panoramas panoramas.
        k = int(min(len(allowed_ids), n_panoramas * self.n_windows))
        query = np.ascontiguousarray(query_descriptor.reshape(-1), np.float32)
        if len(allowed_ids) == self.faiss_index.ntotal:
            found_scores, found_ids = self.faiss_index.search(query[None], k)
            keep = found_ids[0] >= 0
            scores, ids = found_scores[0][keep], found_ids[0][keep]
        else:
            # A prior's windows only (the spatial filter): the cost follows the prior's area, not the map's.
            all_scores = self.window_descriptors(allowed_ids) @ query
            order = np.argsort(-all_scores, kind="stable")[:k]
            scores, ids = all_scores[order], allowed_ids[order]
        panoramas = ids // self.n_windows
        # Hits are sorted by score, so the first hit of each panorama is its best window.
        _, first = np.unique(panoramas, return_index=True)
        first = np.sort(first)[:n_panoramas]
        return [(int(panoramas[i]), int(ids[i] % self.n_windows), float(scores[i])) for i in first]


def panorama_memberships(keypoints: PanoramaKeypoints, geometry: WindowGeometry, k: int) -> sparse.csr_matrix:
    columns, elevations, _ = keypoints.of_panorama(k)
    return window_membership(columns, elevations, geometry)


def build_window_index(
    keypoints: PanoramaKeypoints,
    geometry: WindowGeometry,
    encoder: GlobalEncoder,
    pca_dim: int = 0,
    precision: str = "float32",
) -> WindowIndex:
    """Encode every window of every panorama; with pca_dim > 0, train PCA-whitening on them first."""
    one_faiss_thread()
    if pca_dim <= 0 or encoder.pca is not None:  # nothing to train: each panorama's block goes straight in
        index = empty_faiss_index(encoder.dim, precision)  # (a map's windows are never all in memory)
        for k in range(keypoints.n_panoramas):
            _, _, descriptors = keypoints.of_panorama(k)
            block = encoder.encode(descriptors, panorama_memberships(keypoints, geometry, k))
            index.add(np.ascontiguousarray(block, np.float32))
        return WindowIndex(geometry, encoder, index, keypoints.n_panoramas)
    blocks = []
    for k in range(keypoints.n_panoramas):  # one sparse product per panorama, not per keypoint
        _, _, descriptors = keypoints.of_panorama(k)
        blocks.append(encoder.encode(descriptors, panorama_memberships(keypoints, geometry, k)))
    encoded = np.concatenate(blocks) if blocks else np.zeros((0, encoder.raw_dim), np.float32)
    non_empty = np.linalg.norm(encoded, axis=1) > 0
    if non_empty.sum() < 2:
        raise MapDatabaseError("too few non-empty windows to train PCA on")
    encoder.pca = train_pca(encoded[non_empty], pca_dim)
    encoded = l2_normalize_rows(encoder.pca.apply(np.ascontiguousarray(encoded)))
    encoded[~non_empty] = 0.0
    return WindowIndex.from_descriptors(geometry, encoder, encoded, keypoints.n_panoramas, precision)


def save_window_index(index: WindowIndex, directory: Path) -> list[Path]:
    """Write the index (FAISS file, vocabulary, optional PCA, geometry) into directory; returns the files."""
    directory.mkdir(parents=True, exist_ok=True)
    files = [directory / "windows.faiss", directory / "index.json"]
    faiss.write_index(index.faiss_index, str(files[0]))
    meta = {
        "geometry": asdict(index.geometry),
        "descriptor": index.encoder.kind,
        "local_dim": index.encoder.local_dim,
        "power_norm_alpha": index.encoder.power_norm_alpha,
        "n_panoramas": index.n_panoramas,
        "pca": index.encoder.pca is not None,
    }
    files[1].write_text(json.dumps(meta, indent=2))
    if index.encoder.vocabulary is not None:
        files.append(directory / "vocabulary.npy")
        np.save(files[-1], index.encoder.vocabulary)
    if index.encoder.pca is not None:
        files.append(directory / "pca.faiss")
        faiss.write_VectorTransform(index.encoder.pca, str(files[-1]))
    return files


def load_window_index(directory: Path) -> WindowIndex:
    try:
        meta = json.loads((directory / "index.json").read_text())
        geometry = WindowGeometry(
            **{**meta["geometry"], "elevation_deg": tuple(meta["geometry"]["elevation_deg"])}
        )
        vocabulary = np.load(directory / "vocabulary.npy") if meta["descriptor"] == "vlad" else None
        pca = faiss.read_VectorTransform(str(directory / "pca.faiss")) if meta["pca"] else None
        faiss_index = faiss.read_index(str(directory / "windows.faiss"))
        encoder = GlobalEncoder(
            meta["descriptor"], int(meta["local_dim"]), vocabulary, meta["power_norm_alpha"], pca
        )
    except (OSError, KeyError, ValueError, TypeError, RuntimeError, json.JSONDecodeError) as error:
        raise MapDatabaseError(f"retrieval index is unreadable: {error}", source=str(directory)) from error
    expected = int(meta["n_panoramas"]) * geometry.n_windows
    if faiss_index.ntotal != expected:
        raise MapDatabaseError(
            f"retrieval index holds {faiss_index.ntotal} windows, expected {expected}",
            source=str(directory),
        )
    return WindowIndex(geometry, encoder, faiss_index, int(meta["n_panoramas"]))
