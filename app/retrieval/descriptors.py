"""Global descriptors of unit local descriptors: VLAD (AnyLoc-style, words from the map) and mean pooling."""

from __future__ import annotations

from dataclasses import dataclass

import faiss
import numpy as np
from scipy import sparse

from app.config import RetrievalConfig
from app.errors import MapDatabaseError

DESCRIPTORS = ("vlad", "mean")


def one_faiss_thread() -> None:
    """FAISS on one OpenMP thread in the calling thread (OpenMP's count is per calling thread, so each FAISS
    entry point sets it): beside other work, OpenMP's spinning threads made k-means 4-8x and a flat search ~2x
    slower, and on a quiet machine one thread is as fast as two (docs/results.md)."""
    faiss.omp_set_num_threads(1)


def normalize_local_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """(N, D) float32 unit vectors; uint8 (packed binary) descriptors become +-1 bit vectors first."""
    if descriptors.dtype == np.uint8:
        bits = np.unpackbits(descriptors, axis=1).astype(np.float32)
        descriptors = 2.0 * bits - 1.0
    values = np.asarray(descriptors, np.float32)
    norms = np.linalg.norm(values, axis=1, keepdims=True)
    return values / np.maximum(norms, 1e-12)


def l2_normalize_rows(matrix: np.ndarray) -> np.ndarray:
    norms = np.linalg.norm(matrix, axis=1, keepdims=True)
    return (matrix / np.maximum(norms, 1e-12)).astype(np.float32)


def train_vocabulary(descriptors: np.ndarray, config: RetrievalConfig) -> np.ndarray:
    """(K, D) float32 visual words: faiss k-means over a sample; K capped by the number of descriptors."""
    one_faiss_thread()
    data = normalize_local_descriptors(descriptors)
    if len(data) == 0:
        raise MapDatabaseError("no local descriptors to train the VLAD vocabulary on")
    rng = np.random.default_rng(config.seed)
    if len(data) > config.kmeans_max_training_points:
        data = data[rng.choice(len(data), config.kmeans_max_training_points, replace=False)]
    n_words = int(min(config.vocabulary_size, len(data)))
    kmeans = faiss.Kmeans(
        data.shape[1],
        n_words,
        niter=config.kmeans_iterations,
        seed=config.seed,
        nredo=3,  # keep the best of three initializations (k-means++-less faiss init can merge clusters)
        max_points_per_centroid=max(1, len(data) // n_words + 1),
        min_points_per_centroid=1,
    )
    kmeans.train(np.ascontiguousarray(data))
    return np.ascontiguousarray(kmeans.centroids, dtype=np.float32)


@dataclass
class GlobalEncoder:
    """Global descriptors of groups of local descriptors, given by a sparse membership matrix."""

    kind: str  # "vlad" or "mean"
    local_dim: int
    vocabulary: np.ndarray | None = None  # (K, D), VLAD only
    power_norm_alpha: float = 0.5
    pca: faiss.VectorTransform | None = None  # a trained faiss.PCAMatrix

    def __post_init__(self) -> None:
        if self.kind not in DESCRIPTORS:
            raise MapDatabaseError(f"unknown global descriptor {self.kind!r}; expected one of {DESCRIPTORS}")
        if self.kind == "vlad" and self.vocabulary is None:
            raise MapDatabaseError("VLAD needs a vocabulary")
        self._word_index = None
        if self.vocabulary is not None:
            self._word_index = faiss.IndexFlatL2(self.vocabulary.shape[1])
            self._word_index.add(np.ascontiguousarray(self.vocabulary, np.float32))

    @property
    def raw_dim(self) -> int:
        """Dimension before PCA."""
        if self.kind == "vlad" and self.vocabulary is not None:  # VLAD always has one (__post_init__)
            return int(self.vocabulary.size)
        return int(self.local_dim)

    @property
    def dim(self) -> int:
        return int(self.pca.d_out) if self.pca is not None else self.raw_dim

    def encode(self, normalized: np.ndarray, membership: sparse.spmatrix) -> np.ndarray:
        """(G, dim) float32 unit descriptors of (G, N) 0/1 ``membership``; an empty group gets zeros."""
        one_faiss_thread()
        raw = self._vlad(normalized, membership) if self.kind == "vlad" else membership @ normalized
        raw = np.asarray(raw, np.float32)
        if self.kind == "vlad":
            raw = self._intra_and_power_normalize(raw)
        encoded = l2_normalize_rows(raw)
        empty = np.asarray(membership.sum(axis=1)).ravel() == 0
        if self.pca is not None:
            encoded = l2_normalize_rows(self.pca.apply(np.ascontiguousarray(encoded)))
        encoded[empty] = 0.0
        return encoded

    def encode_one(self, normalized: np.ndarray) -> np.ndarray:
        membership = sparse.csr_matrix(np.ones((1, len(normalized)), np.float32))
        return self.encode(normalized, membership)[0]

    def _vlad(self, normalized: np.ndarray, membership: sparse.spmatrix) -> np.ndarray:
        assert self.vocabulary is not None and self._word_index is not None  # VLAD: set in __post_init__
        n_words, dim = self.vocabulary.shape
        n = len(normalized)
        if n == 0:
            return np.zeros((membership.shape[0], n_words * dim), np.float32)
        _, words = self._word_index.search(np.ascontiguousarray(normalized, np.float32), 1)
        words = words[:, 0]
        residuals = normalized - self.vocabulary[words]
        # Scatter each residual into its word's block: a sparse (N, K*D) matrix with D entries per row.
        columns = words[:, None] * dim + np.arange(dim)[None, :]
        rows = np.repeat(np.arange(n), dim)
        scattered = sparse.csr_matrix(
            (residuals.ravel(), (rows, columns.ravel())), shape=(n, n_words * dim), dtype=np.float32
        )
        return (membership @ scattered).toarray()

    def _intra_and_power_normalize(self, raw: np.ndarray) -> np.ndarray:
        assert self.vocabulary is not None  # VLAD: set in __post_init__
        n_words, dim = self.vocabulary.shape
        blocks = raw.reshape(len(raw), n_words, dim)
        norms = np.linalg.norm(blocks, axis=2, keepdims=True)
        blocks = blocks / np.maximum(norms, 1e-12)
        flat = blocks.reshape(len(raw), n_words * dim)
        if self.power_norm_alpha != 1.0:
            flat = np.sign(flat) * np.abs(flat) ** self.power_norm_alpha
        return flat


def train_pca(descriptors: np.ndarray, out_dim: int) -> faiss.PCAMatrix:
    """PCA-whitening (eigen_power -0.5) trained on (N, D) global descriptors; out_dim capped by N and D."""
    one_faiss_thread()
    out_dim = int(min(out_dim, descriptors.shape[1], max(1, len(descriptors) - 1)))
    pca = faiss.PCAMatrix(descriptors.shape[1], out_dim, -0.5)
    pca.train(np.ascontiguousarray(descriptors, np.float32))
    return pca


def build_encoder(kind: str, config: RetrievalConfig, training_descriptors: np.ndarray) -> GlobalEncoder:
    """An encoder of the given kind (without PCA); VLAD trains its vocabulary on training_descriptors."""
    local_dim = int(normalize_local_descriptors(training_descriptors[:1]).shape[1])
    vocabulary = train_vocabulary(training_descriptors, config) if kind == "vlad" else None
    return GlobalEncoder(kind, local_dim, vocabulary, config.power_norm_alpha)
