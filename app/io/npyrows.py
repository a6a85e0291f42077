"""Rows of a ``.npy`` file read on demand with ``os.pread``: nothing of the file stays resident.

A serving process reads a few candidates' rows per query from arrays that grow with the map; a memory
map keeps every page it ever touched in the process's RSS, a positioned read only what the caller keeps.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

import numpy as np

# Rows this close (bytes of file between two wanted rows) are read together with what lies between them.
MAX_GAP_BYTES = 64 * 1024
MAX_SPAN_BYTES = 8 * 1024 * 1024  # the largest single read


class NpyRows:
    """Read-only row access to a C-ordered ``.npy`` array; thread-safe (pread has no shared file offset)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        with open(self.path, "rb") as f:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
            else:
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
            self._data_offset = f.tell()
        if fortran or dtype.hasobject or len(shape) == 0:
            raise ValueError(f"{self.path.name}: not a C-ordered numeric array")
        self.shape: tuple[int, ...] = tuple(int(n) for n in shape)
        self.dtype = np.dtype(dtype)
        self._row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize
        expected = self._data_offset + self.shape[0] * self._row_bytes
        if self.path.stat().st_size < expected:
            raise ValueError(f"{self.path.name}: truncated ({self.path.stat().st_size} < {expected} bytes)")
        self._fd: int | None = os.open(self.path, os.O_RDONLY)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def __getitem__(self, key: int | slice | np.ndarray) -> np.ndarray:
        """``a[i]``, ``a[start:stop]`` or ``a[index_array]`` (any shape) as numpy would answer them."""
        if isinstance(key, slice):
            start, stop, step = key.indices(self.shape[0])
            if step != 1:
                raise IndexError(f"{self.path.name}: only unit-step slices are read")
            return self.rows(start, stop)
        if isinstance(key, (int, np.integer)):
            index = int(key) + (self.shape[0] if key < 0 else 0)
            return self.take(np.array([index]))[0]
        indices = np.asarray(key)
        if indices.dtype.kind not in "iu":
            raise IndexError(f"{self.path.name}: integer indices only, got {indices.dtype}")
        return self.take(indices.ravel()).reshape((*indices.shape, *self.shape[1:]))

    def __array__(self, dtype: np.dtype | None = None, copy: bool | None = None) -> np.ndarray:  # noqa: ARG002
        """The whole array, read now (callers that need all of it, such as a re-projection job)."""
        whole = self.rows(0, self.shape[0])
        return whole if dtype is None else whole.astype(dtype)

    def rows(self, start: int, stop: int) -> np.ndarray:
        """A fresh array of rows start:stop (clipped to the array)."""
        start, stop = max(0, int(start)), min(self.shape[0], int(stop))
        count = max(0, stop - start)
        if self._fd is None:
            raise ValueError(f"{self.path.name}: closed")
        data = os.pread(self._fd, count * self._row_bytes, self._data_offset + start * self._row_bytes)
        if len(data) != count * self._row_bytes:
            raise OSError(f"{self.path.name}: short read at row {start}")
        return np.frombuffer(data, self.dtype).reshape((count, *self.shape[1:])).copy()

    def take(self, indices: np.ndarray) -> np.ndarray:
        """Rows at the given indices, in their order.

        Sorted indices whose gaps are under ``MAX_GAP_BYTES`` are read as one span (at most
        ``MAX_SPAN_BYTES`` each): a view's few thousand scattered map points cost a few reads, not one
        system call per run of consecutive rows (that was ~120 ms per view on kitti-odom04)."""
        indices = np.asarray(indices, np.int64).ravel()
        if len(indices) == 0:
            return np.zeros((0, *self.shape[1:]), self.dtype)
        if indices.min() < 0 or indices.max() >= self.shape[0]:
            raise IndexError(f"{self.path.name}: row index outside 0..{self.shape[0] - 1}")
        order = np.argsort(indices, kind="stable")
        ordered = indices[order]
        max_gap = max(1, MAX_GAP_BYTES // max(self._row_bytes, 1))
        max_span = max(1, MAX_SPAN_BYTES // max(self._row_bytes, 1))
        out = np.empty((len(indices), *self.shape[1:]), self.dtype)
        breaks = np.flatnonzero(np.diff(ordered) > max_gap) + 1
        for a, b in zip(np.concatenate([[0], breaks]), np.concatenate([breaks, [len(ordered)]]), strict=True):
            while a < b:  # split a long span so that no read holds more than max_span rows
                end = a + int(np.searchsorted(ordered[a:b], ordered[a] + max_span, side="left"))
                block = self.rows(ordered[a], ordered[end - 1] + 1)
                out[order[a:end]] = block[ordered[a:end] - ordered[a]]
                a = end
        return out

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):  # interpreter shutdown: os may be gone
            self.close()
