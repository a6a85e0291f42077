"""Town geometry: ground z = 0 plus boxes, capped vertical cylinders and ellipsoids as flat arrays.

Ids: boxes, then cylinders, then ellipsoids; the ground is ``n_primitives``, a miss -1. Each primitive has a
material, a texture seed and a day mask (parked cars move between the map and query days).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

MISS = -1
DAY_MAP = 1
DAY_QUERY = 2


class Material(IntEnum):
    """Surface classes; each has its own albedo texture and its own LiDAR reflectivity response."""

    ROAD = 0
    SIDEWALK = 1  # block plinth (top: paving, sides: kerb stones)
    FACADE = 2
    CAR = 3
    CAR_CABIN = 4
    POLE = 5
    LAMP = 6
    SIGN = 7
    BARK = 8
    FOLIAGE = 9
    HEDGE = 10
    GRASS = 11


@dataclass(frozen=True)
class Primitives:
    """All primitives of one town (or of one day's view of it), as flat arrays."""

    box_lo: np.ndarray  # (B, 3) float64
    box_hi: np.ndarray  # (B, 3)
    cyl_xy: np.ndarray  # (C, 2) axis position
    cyl_radius: np.ndarray  # (C,)
    cyl_z: np.ndarray  # (C, 2) bottom, top
    ell_center: np.ndarray  # (E, 3)
    ell_radii: np.ndarray  # (E, 3)
    material: np.ndarray  # (P,) int16, P = B + C + E
    seed: np.ndarray  # (P,) uint32
    days: np.ndarray  # (P,) uint8 bit mask of DAY_MAP / DAY_QUERY

    @property
    def n_boxes(self) -> int:
        return int(self.box_lo.shape[0])

    @property
    def n_cylinders(self) -> int:
        return int(self.cyl_xy.shape[0])

    @property
    def n_ellipsoids(self) -> int:
        return int(self.ell_center.shape[0])

    @property
    def n_primitives(self) -> int:
        return self.n_boxes + self.n_cylinders + self.n_ellipsoids

    @property
    def ground_id(self) -> int:
        return self.n_primitives

    def kind_of(self, prim: np.ndarray) -> np.ndarray:
        """0 box, 1 cylinder, 2 ellipsoid, 3 ground, -1 miss, per primitive id."""
        prim = np.asarray(prim)
        kind = np.full(prim.shape, -1, dtype=np.int8)
        b, c, e = self.n_boxes, self.n_cylinders, self.n_ellipsoids
        kind[(prim >= 0) & (prim < b)] = 0
        kind[(prim >= b) & (prim < b + c)] = 1
        kind[(prim >= b + c) & (prim < b + c + e)] = 2
        kind[prim == b + c + e] = 3
        return kind

    def xy_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, 2) lower and upper xy corners of every primitive's footprint."""
        lo = np.concatenate(
            [
                self.box_lo[:, :2],
                self.cyl_xy - self.cyl_radius[:, None],
                self.ell_center[:, :2] - self.ell_radii[:, :2],
            ]
        )
        hi = np.concatenate(
            [
                self.box_hi[:, :2],
                self.cyl_xy + self.cyl_radius[:, None],
                self.ell_center[:, :2] + self.ell_radii[:, :2],
            ]
        )
        return lo, hi

    def z_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo = np.concatenate(
            [self.box_lo[:, 2], self.cyl_z[:, 0], self.ell_center[:, 2] - self.ell_radii[:, 2]]
        )
        hi = np.concatenate(
            [self.box_hi[:, 2], self.cyl_z[:, 1], self.ell_center[:, 2] + self.ell_radii[:, 2]]
        )
        return lo, hi

    def for_day(self, day: int) -> tuple[Primitives, np.ndarray]:
        keep = (self.days & day) != 0
        b, c = self.n_boxes, self.n_cylinders
        kb, kc, ke = keep[:b], keep[b : b + c], keep[b + c :]
        view = Primitives(
            self.box_lo[kb],
            self.box_hi[kb],
            self.cyl_xy[kc],
            self.cyl_radius[kc],
            self.cyl_z[kc],
            self.ell_center[ke],
            self.ell_radii[ke],
            self.material[keep],
            self.seed[keep],
            self.days[keep],
        )
        return view, np.flatnonzero(keep)


class PrimitiveBuilder:
    def __init__(self) -> None:
        self._boxes: list[tuple[tuple[float, ...], tuple[float, ...], int, int, int]] = []
        self._cylinders: list[tuple[float, float, float, float, float, int, int, int]] = []
        self._ellipsoids: list[tuple[tuple[float, ...], tuple[float, ...], int, int, int]] = []

    def box(self, lo, hi, material: Material, seed: int, days: int = DAY_MAP | DAY_QUERY) -> None:
        self._boxes.append((tuple(lo), tuple(hi), int(material), int(seed), days))

    def cylinder(self, x, y, radius, z0, z1, material: Material, seed: int, days: int = DAY_MAP | DAY_QUERY):
        self._cylinders.append((x, y, radius, z0, z1, int(material), int(seed), days))

    def ellipsoid(
        self, center, radii, material: Material, seed: int, days: int = DAY_MAP | DAY_QUERY
    ) -> None:
        self._ellipsoids.append((tuple(center), tuple(radii), int(material), int(seed), days))

    def build(self) -> Primitives:
        def col(rows, i, width=None):
            values = [r[i] for r in rows]
            if width is None:
                return np.asarray(values, dtype=np.float64)
            return np.asarray(values, dtype=np.float64).reshape(-1, width)

        boxes, cyls, ells = self._boxes, self._cylinders, self._ellipsoids
        material = [r[2] for r in boxes] + [r[5] for r in cyls] + [r[2] for r in ells]
        seed = [r[3] for r in boxes] + [r[6] for r in cyls] + [r[3] for r in ells]
        days = [r[4] for r in boxes] + [r[7] for r in cyls] + [r[4] for r in ells]
        return Primitives(
            box_lo=col(boxes, 0, 3),
            box_hi=col(boxes, 1, 3),
            cyl_xy=np.stack([col(cyls, 0), col(cyls, 1)], axis=1).reshape(-1, 2),
            cyl_radius=col(cyls, 2),
            cyl_z=np.stack([col(cyls, 3), col(cyls, 4)], axis=1).reshape(-1, 2),
            ell_center=col(ells, 0, 3),
            ell_radii=col(ells, 1, 3),
            material=np.asarray(material, dtype=np.int16),
            seed=(np.asarray(seed, dtype=np.int64) & 0xFFFFFFFF).astype(np.uint32),
            days=np.asarray(days, dtype=np.uint8),
        )


def surface_distance(prims: Primitives, prim: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Unsigned distance (m) from each point to its primitive's surface (first-order for ellipsoids)."""
    prim = np.asarray(prim)
    points = np.asarray(points, dtype=np.float64)
    out = np.full(prim.shape, np.inf)
    kind = prims.kind_of(prim)
    b, c = prims.n_boxes, prims.n_cylinders

    sel = kind == 0
    if sel.any():
        lo, hi = prims.box_lo[prim[sel]], prims.box_hi[prim[sel]]
        centre, half = (lo + hi) / 2, (hi - lo) / 2
        q = np.abs(points[sel] - centre) - half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
        inside = np.minimum(q.max(axis=1), 0.0)
        out[sel] = np.abs(outside + inside)
    sel = kind == 1
    if sel.any():
        i = prim[sel] - b
        p = points[sel]
        radial = np.linalg.norm(p[:, :2] - prims.cyl_xy[i], axis=1) - prims.cyl_radius[i]
        z0, z1 = prims.cyl_z[i, 0], prims.cyl_z[i, 1]
        vertical = np.maximum(z0 - p[:, 2], p[:, 2] - z1)
        d = np.stack([radial, vertical], axis=1)
        out[sel] = np.abs(np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0))
    sel = kind == 2
    if sel.any():
        i = prim[sel] - b - c
        rel = points[sel] - prims.ell_center[i]
        radii = prims.ell_radii[i]
        f = np.sum((rel / radii) ** 2, axis=1) - 1.0
        grad = 2.0 * rel / radii**2
        out[sel] = np.abs(f) / np.maximum(np.linalg.norm(grad, axis=1), 1e-12)
    sel = kind == 3
    out[sel] = np.abs(points[sel, 2])
    return out
