"""Spatial index of a map cloud for fast local crops (the points near a projection pose).

A ``cKDTree.query_ball_point`` over millions of points returns a Python list per call and costs 0.1-0.3 s for a
50 m crop of kitti-odom04 (3 M points), more than the whole panorama budget. So the points are bucketed once
into cubic cells, stored in cell order, and a cKDTree is built over the (few thousand) occupied cell centres:
a crop asks the tree for the cells that may intersect the sphere and concatenates their contiguous slices
(a few ms). Callers then apply the exact radius (they compute the range anyway). Crops may optionally keep
only the cells that intersect a view frustum (perspective renders).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


class CellIndex:
    """Points bucketed into cubic cells of ``cell_m``; ``order`` lists the point ids in cell order."""

    def __init__(self, xyz: np.ndarray, cell_m: float = 4.0) -> None:
        self.cell_m = float(cell_m)
        keys = np.floor(xyz / self.cell_m).astype(np.int64)
        keys -= keys.min(axis=0)
        span = keys.max(axis=0) + 1
        flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]
        self.order = np.argsort(flat, kind="stable").astype(np.int64)
        cell_keys, starts, counts = np.unique(flat[self.order], return_index=True, return_counts=True)
        self.starts = starts.astype(np.int64)
        self.counts = counts.astype(np.int64)
        # Cell centres from the first point of each cell (all its points share the integer key).
        first = keys[self.order[self.starts]]
        origin = np.floor(xyz.min(axis=0) / self.cell_m) * self.cell_m
        self.centres = origin + (first + 0.5) * self.cell_m
        self.half_diagonal = 0.5 * np.sqrt(3.0) * self.cell_m
        self.tree = cKDTree(self.centres)
        self._n_cells = cell_keys.size

    def __len__(self) -> int:
        return self._n_cells

    def cells_near(self, centre: np.ndarray, radius_m: float) -> np.ndarray:
        """Ids of the cells that may hold points within ``radius_m`` of ``centre``."""
        cells = self.tree.query_ball_point(np.asarray(centre, np.float64), radius_m + self.half_diagonal)
        return np.asarray(cells, dtype=np.int64)

    def slots_in_cells(self, cells: np.ndarray) -> np.ndarray:
        """Positions in cell order (int64) of the points of the given cells; point id = ``order[slot]``.

        Cells are sorted first, so the result is a few long runs of consecutive slots: arrays stored in cell
        order (``array[order]``) are gathered almost contiguously.
        """
        if cells.size == 0:
            return np.empty(0, dtype=np.int64)
        cells = np.sort(cells)
        starts, counts = self.starts[cells], self.counts[cells]
        total = int(counts.sum())
        # Position p of the output belongs to cell k: order index = starts[k] + (p - offset[k]).
        offsets = np.cumsum(counts) - counts
        return np.repeat(starts - offsets, counts) + np.arange(total, dtype=np.int64)

    def query(self, centre: np.ndarray, radius_m: float, frustum_planes: np.ndarray | None = None) -> np.ndarray:
        """Slots (see :meth:`slots_in_cells`) of the cells within ``radius_m``: a superset of the sphere.

        ``frustum_planes``: optional (K, 4) planes ``n.x + d >= 0`` inside (map frame); cells whose bounding
        sphere lies fully outside any plane are skipped.
        """
        cells = self.cells_near(centre, radius_m)
        if frustum_planes is not None and cells.size:
            signed = self.centres[cells] @ frustum_planes[:, :3].T + frustum_planes[:, 3]
            cells = cells[np.all(signed >= -self.half_diagonal, axis=1)]
        return self.slots_in_cells(cells)
