"""Cubic cells of a map cloud, stored in cell order, so that a local crop is a few contiguous runs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Crop:
    """Points of a set of cells as runs ``[start, stop)`` of slots in cell order."""

    starts: np.ndarray  # int64 (R,)
    stops: np.ndarray  # int64 (R,)

    @property
    def size(self) -> int:
        return int((self.stops - self.starts).sum())

    def gather(self, array: np.ndarray) -> np.ndarray:
        """The crop's entries of an array stored in cell order along its last axis."""
        if self.starts.size == 0:
            return array[..., :0].copy()
        runs = zip(self.starts.tolist(), self.stops.tolist(), strict=True)
        return np.concatenate([array[..., a:b] for a, b in runs], axis=-1)

    def slots(self, positions: np.ndarray) -> np.ndarray:
        """Slots of the given positions within the crop (positions index the gathered arrays)."""
        lengths = self.stops - self.starts
        offsets = np.cumsum(lengths) - lengths
        run = np.searchsorted(offsets, positions, side="right") - 1
        return self.starts[run] + (positions - offsets[run])


class CellIndex:
    """Points bucketed into cubic cells of ``cell_m``; ``order`` lists the point ids in cell order."""

    def __init__(self, xyz: np.ndarray, cell_m: float = 2.0) -> None:
        self.cell_m = float(cell_m)
        keys = np.floor(xyz / self.cell_m).astype(np.int64)
        keys -= keys.min(axis=0)
        span = keys.max(axis=0) + 1
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        self.order: np.ndarray | None = np.argsort(flat, kind="stable").astype(np.int64)
        _, starts, counts = np.unique(flat[self.order], return_index=True, return_counts=True)
        self.starts = starts.astype(np.int64)
        self.stops = self.starts + counts
        # Cell centres from the first point of each cell (all its points share the integer key).
        first = keys[self.order[self.starts]]
        origin = np.floor(xyz.min(axis=0) / self.cell_m) * self.cell_m
        self.centres = origin + (first + 0.5) * self.cell_m
        self.half_diagonal = 0.5 * np.sqrt(3.0) * self.cell_m
        self.tree = cKDTree(self.centres, balanced_tree=False)  # see app/geometry.py KD-TREE NOTE

    @classmethod
    def from_arrays(
        cls, cell_m: float, starts: np.ndarray, stops: np.ndarray, centres: np.ndarray
    ) -> CellIndex:
        """A cell index from its arrays(), over points already stored in cell order (``order`` is None)."""
        index = cls.__new__(cls)
        index.cell_m = float(cell_m)
        index.order = None
        index.starts, index.stops = np.asarray(starts, np.int64), np.asarray(stops, np.int64)
        index.centres = np.asarray(centres, np.float64)
        index.half_diagonal = 0.5 * np.sqrt(3.0) * index.cell_m
        index.tree = cKDTree(index.centres, balanced_tree=False)  # see app/geometry.py KD-TREE NOTE
        return index

    def arrays(self) -> dict[str, np.ndarray]:
        """What from_arrays needs (the point order is the caller's to keep)."""
        return {
            "cell_m": np.float64(self.cell_m),
            "starts": self.starts,
            "stops": self.stops,
            "centres": self.centres,
        }

    def __len__(self) -> int:
        return int(self.starts.size)

    def query(self, centre: np.ndarray, radius_m: float, frustum_planes: np.ndarray | None = None) -> Crop:
        """Cells that may hold points within ``radius_m`` of ``centre``; ``frustum_planes``: (K, 4) planes
        n.x + d >= 0 inside (unit n, map frame) that a cell must not lie fully outside."""
        cells = np.asarray(
            self.tree.query_ball_point(np.asarray(centre, np.float64), radius_m + self.half_diagonal),
            np.int64,
        )
        if frustum_planes is not None and cells.size:
            signed = self.centres[cells] @ frustum_planes[:, :3].T + frustum_planes[:, 3]
            cells = cells[np.all(signed >= -self.half_diagonal, axis=1)]
        cells.sort()
        starts, stops = self.starts[cells], self.stops[cells]
        # Merge cells that follow each other in cell order into one run.
        new_run = np.ones(cells.size, dtype=bool)
        new_run[1:] = starts[1:] != stops[:-1]
        run_ids = np.cumsum(new_run) - 1
        run_stops = np.zeros(int(new_run.sum()), dtype=np.int64)
        np.maximum.at(run_stops, run_ids, stops)
        return Crop(starts[new_run], run_stops)
