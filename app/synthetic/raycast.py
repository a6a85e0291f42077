"""Vectorized ray casting of (rays, primitives) batches against the town, culled by sector or tile."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.synthetic.world import MISS, Primitives

_EPS = 1e-4  # minimum hit distance (m): keeps shadow rays from hitting the surface they start on
_PAIR_BUDGET = 1 << 20  # rays x primitives per kernel call (memory ~ 12 bytes x 3 x this)
_BANDS_M = np.array([4.0, 8.0, 16.0, 32.0, 64.0])
_RAYS_PER_SECTOR = 3000


@dataclass(frozen=True)
class RayHits:
    """Nearest hit per ray: distance t (inf on a miss), primitive id (MISS = -1), point and unit normal."""

    t: np.ndarray
    prim: np.ndarray
    point: np.ndarray
    normal: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        return self.prim != MISS


class Scene:
    """One day's primitives prepared for casting; `ids` maps scene-local indices to the town's global ids."""

    def __init__(self, prims: Primitives, ids: np.ndarray, ground_id: int) -> None:
        self.prims = prims
        self.ids = np.asarray(ids, dtype=np.int64)
        self.ground_id = int(ground_id)
        f32 = np.float32
        self.box_lo = prims.box_lo.astype(f32)
        self.box_hi = prims.box_hi.astype(f32)
        self.cyl = np.concatenate([prims.cyl_xy, prims.cyl_radius[:, None], prims.cyl_z], axis=1).astype(f32)
        self.ell_c = prims.ell_center.astype(f32)
        self.ell_r = prims.ell_radii.astype(f32)
        lo, hi = prims.xy_bounds()
        self.xy_lo, self.xy_hi = lo, hi
        zlo, zhi = prims.z_bounds()
        self.z_lo, self.z_hi = zlo, zhi
        self.z_top = float(zhi.max()) if zhi.size else 0.0

    @property
    def n(self) -> int:
        return self.prims.n_primitives


def _safe_inverse(d: np.ndarray) -> np.ndarray:
    tiny = np.float32(1e-12)
    return 1.0 / np.where(np.abs(d) < tiny, np.where(d < 0, -tiny, tiny), d)


def _expanders(pairwise: bool):
    if pairwise:
        return (lambda a: a[:, None]), (lambda a: a[None, :])
    return (lambda a: a), (lambda a: a)


def _boxes_t(
    o: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray, pairwise: bool = True
) -> np.ndarray:
    """Slab test: distance at which each ray enters each box, inf on a miss (one axis at a time: faster)."""
    ray, prim = _expanders(pairwise)
    inv = _safe_inverse(d)
    t_near = t_far = None
    for axis in range(3):
        t1 = (prim(lo[:, axis]) - ray(o[:, axis])) * ray(inv[:, axis])
        t2 = (prim(hi[:, axis]) - ray(o[:, axis])) * ray(inv[:, axis])
        near, far = np.minimum(t1, t2), np.maximum(t1, t2)
        if t_near is None or t_far is None:
            t_near, t_far = near, far
        else:
            t_near, t_far = np.maximum(t_near, near), np.minimum(t_far, far)
    assert t_near is not None and t_far is not None
    return np.where((t_near <= t_far) & (t_near > _EPS), t_near, np.inf)


def _cylinders_t(o: np.ndarray, d: np.ndarray, cyl: np.ndarray, pairwise: bool = True) -> np.ndarray:
    """Distance to the side or the top cap of vertical cylinders given as rows (x, y, r, z0, z1)."""
    ray, prim = _expanders(pairwise)
    ox = ray(o[:, 0]) - prim(cyl[:, 0])
    oy = ray(o[:, 1]) - prim(cyl[:, 1])
    dx, dy, dz = ray(d[:, 0]), ray(d[:, 1]), ray(d[:, 2])
    r, z0, z1 = prim(cyl[:, 2]), prim(cyl[:, 3]), prim(cyl[:, 4])
    a = np.maximum(dx * dx + dy * dy, 1e-12)
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
    z_side = ray(o[:, 2]) + t_side * dz
    side_ok = (disc >= 0) & (t_side > _EPS) & (z_side >= z0) & (z_side <= z1)
    t_side = np.where(side_ok, t_side, np.inf)
    dz_safe = np.where(np.abs(dz) < 1e-12, 1e-12, dz)
    t_cap = (z1 - ray(o[:, 2])) / dz_safe
    cx, cy = ox + t_cap * dx, oy + t_cap * dy
    cap_ok = (t_cap > _EPS) & (dz < 0) & (cx * cx + cy * cy <= r * r)
    return np.minimum(t_side, np.where(cap_ok, t_cap, np.inf))


def _ellipsoids_t(
    o: np.ndarray, d: np.ndarray, centre: np.ndarray, radii: np.ndarray, pairwise: bool = True
) -> np.ndarray:
    """Distance to axis-aligned ellipsoids, by a unit-sphere test in coordinates scaled by their radii."""
    ray, prim = _expanders(pairwise)
    a = b = c = 0.0
    for axis in range(3):
        oc = (ray(o[:, axis]) - prim(centre[:, axis])) / prim(radii[:, axis])
        ds = ray(d[:, axis]) / prim(radii[:, axis])
        a, b, c = a + ds * ds, b + oc * ds, c + oc * oc
    disc = b * b - a * (c - 1.0)
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > _EPS), t, np.inf)


def _refine(
    scene: Scene, origins: np.ndarray, dirs: np.ndarray, t: np.ndarray, local: np.ndarray
) -> np.ndarray:
    """Each hit's distance recomputed in float64 (the float32 search is off by mm at grazing incidence)."""
    t = t.astype(np.float64)
    p = scene.prims
    n_b, n_c = p.n_boxes, p.n_cylinders
    for lo_id, hi_id, kernel in (
        (0, n_b, lambda o, d, i: _boxes_t(o, d, p.box_lo[i], p.box_hi[i], pairwise=False)),
        (
            n_b,
            n_b + n_c,
            lambda o, d, i: _cylinders_t(
                o, d, np.concatenate([p.cyl_xy[i], p.cyl_radius[i, None], p.cyl_z[i]], axis=1), pairwise=False
            ),
        ),
        (
            n_b + n_c,
            p.n_primitives,
            lambda o, d, i: _ellipsoids_t(o, d, p.ell_center[i], p.ell_radii[i], pairwise=False),
        ),
    ):
        sel = np.flatnonzero((local >= lo_id) & (local < hi_id))
        if sel.size:
            exact = kernel(origins[sel], dirs[sel], local[sel] - lo_id)
            t[sel] = np.where(np.isfinite(exact), exact, t[sel])
    return t


def _nearest(scene: Scene, o: np.ndarray, d: np.ndarray, boxes, cyls, ells) -> tuple[np.ndarray, np.ndarray]:
    k = d.shape[0]
    best_t = np.full(k, np.inf, dtype=np.float32)
    best_i = np.full(k, MISS, dtype=np.int64)
    n_b, n_c = scene.prims.n_boxes, scene.prims.n_cylinders
    tests = (
        (boxes, 0, lambda oo, dd, s: _boxes_t(oo, dd, scene.box_lo[s], scene.box_hi[s])),
        (cyls, n_b, lambda oo, dd, s: _cylinders_t(oo, dd, scene.cyl[s])),
        (ells, n_b + n_c, lambda oo, dd, s: _ellipsoids_t(oo, dd, scene.ell_c[s], scene.ell_r[s])),
    )
    for subset, offset, kernel in tests:
        if subset.size == 0:
            continue
        step = max(1, _PAIR_BUDGET // subset.size)
        for start in range(0, k, step):
            sl = slice(start, start + step)
            oo = o if o.shape[0] == 1 else o[sl]
            t = kernel(oo, d[sl], subset)
            j = np.argmin(t, axis=1)
            tj = t[np.arange(t.shape[0]), j]
            better = tj < best_t[sl]
            best_t[sl] = np.where(better, tj, best_t[sl])
            best_i[sl] = np.where(better, subset[j] + offset, best_i[sl])
    return best_t, best_i


def _split_kinds(scene: Scene, local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n_b, n_c = scene.prims.n_boxes, scene.prims.n_cylinders
    boxes = local[local < n_b]
    cyls = local[(local >= n_b) & (local < n_b + n_c)] - n_b
    ells = local[local >= n_b + n_c] - n_b - n_c
    return boxes, cyls, ells


def _ray_limits(origins: np.ndarray, dirs: np.ndarray, t_max: float, z_top: float) -> np.ndarray:
    oz, dz = origins[:, 2], dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dz < 0, -oz / dz, np.inf)
        t_ceiling = np.where(dz > 0, (max(z_top, 0.0) - oz) / dz, np.inf)
    t_ceiling = np.where(oz > z_top, np.where(dz >= 0, 0.0, np.inf), np.maximum(t_ceiling, 0.0))
    return np.minimum(np.minimum(t_ground, t_ceiling), t_max)


def _finish(
    scene: Scene, origins: np.ndarray, dirs: np.ndarray, t: np.ndarray, local: np.ndarray, t_max: float
) -> RayHits:
    t = _refine(scene, origins, dirs, t, local)
    oz, dz = origins[:, 2], dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dz < 0, -oz / dz, np.inf)
    use_ground = (t_ground < t) & (t_ground > _EPS)
    t = np.where(use_ground, t_ground, t)
    prim = np.where(local >= 0, scene.ids[np.maximum(local, 0)], MISS)
    prim = np.where(use_ground, scene.ground_id, prim)
    missed = ~np.isfinite(t) | (t > t_max)
    prim = np.where(missed, MISS, prim)
    t = np.where(missed, np.inf, t)
    local = np.where(use_ground | missed, -1, local)
    point = origins + dirs * np.where(missed, 0.0, t)[:, None]
    # Snap ground hits exactly onto the plane (t was computed in float64 there anyway).
    point[use_ground & ~missed, 2] = 0.0
    normal = _normals(scene, point, local)
    normal[use_ground & ~missed] = (0.0, 0.0, 1.0)
    return RayHits(t=t, prim=prim.astype(np.int64), point=point, normal=normal)


def _normals(scene: Scene, point: np.ndarray, local: np.ndarray) -> np.ndarray:
    normal = np.zeros_like(point)
    p = scene.prims
    n_b, n_c = p.n_boxes, p.n_cylinders
    sel = np.flatnonzero((local >= 0) & (local < n_b))
    if sel.size:
        i = local[sel]
        pts = point[sel]
        gaps = np.concatenate([np.abs(pts - p.box_lo[i]), np.abs(pts - p.box_hi[i])], axis=1)
        face = np.argmin(gaps, axis=1)
        n = np.zeros((sel.size, 3))
        n[np.arange(sel.size), face % 3] = np.where(face < 3, -1.0, 1.0)
        normal[sel] = n
    sel = np.flatnonzero((local >= n_b) & (local < n_b + n_c))
    if sel.size:
        i = local[sel] - n_b
        pts = point[sel]
        radial = pts[:, :2] - p.cyl_xy[i]
        on_cap = (np.abs(pts[:, 2] - p.cyl_z[i, 1]) < 1e-3) & (
            np.linalg.norm(radial, axis=1) < p.cyl_radius[i] * (1 - 1e-3)
        )
        n = np.zeros((sel.size, 3))
        n[:, :2] = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-12)
        n[on_cap] = (0.0, 0.0, 1.0)
        normal[sel] = n
    sel = np.flatnonzero(local >= n_b + n_c)
    if sel.size:
        i = local[sel] - n_b - n_c
        g = (point[sel] - p.ell_center[i]) / p.ell_radii[i] ** 2
        normal[sel] = g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)
    return normal


def _angular_spans(scene: Scene, origin: np.ndarray):
    """Per primitive seen from `origin`: footprint azimuth span about its centre azimuth, xy distance."""
    o = origin[:2]
    lo, hi = scene.xy_lo, scene.xy_hi
    gap = np.maximum(np.maximum(lo - o, o - hi), 0.0)
    near = np.linalg.norm(gap, axis=1)
    centre = (lo + hi) / 2 - o
    centre_az = np.arctan2(centre[:, 1], centre[:, 0])
    corners = (
        np.stack(
            [
                np.stack([lo[:, 0], lo[:, 1]], 1),
                np.stack([hi[:, 0], lo[:, 1]], 1),
                np.stack([lo[:, 0], hi[:, 1]], 1),
                np.stack([hi[:, 0], hi[:, 1]], 1),
            ],
            axis=1,
        )
        - o
    )
    corner_az = np.arctan2(corners[..., 1], corners[..., 0])
    rel = (corner_az - centre_az[:, None] + np.pi) % (2 * np.pi) - np.pi
    span_lo, span_hi = rel.min(axis=1), rel.max(axis=1)
    inside = near <= 1e-9  # the origin is above the footprint: every direction may hit it
    span_lo[inside], span_hi[inside] = -np.pi, np.pi
    return span_lo, span_hi, centre_az, near


def _sector_width_deg(ray_az: np.ndarray) -> float:
    occupied = np.count_nonzero(
        np.bincount(((np.degrees(ray_az) + 180.0) % 360.0).astype(np.int64), minlength=360)
    )
    density = ray_az.size / max(int(occupied), 1)  # rays per degree of azimuth actually covered
    return float(np.clip(_RAYS_PER_SECTOR / density, 0.25, 45.0))


def cast_from_point(
    scene: Scene, origin: np.ndarray, dirs: np.ndarray, t_max: float = 200.0, sector_deg: float | None = None
) -> RayHits:
    """Nearest hit of rays from one origin (3,) along unit dirs (N, 3); sector_deg None: from ray density."""
    origin = np.asarray(origin, dtype=np.float64).reshape(3)
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    n = dirs.shape[0]
    origins = np.broadcast_to(origin, (n, 3))
    limit = _ray_limits(origins, dirs, t_max, scene.z_top)
    best_t = np.full(n, np.inf, dtype=np.float32)
    best_i = np.full(n, MISS, dtype=np.int64)
    if scene.n and n:
        span_lo, span_hi, centre_az, near = _angular_spans(scene, origin)
        above = scene.z_lo > origin[2] + t_max  # nothing to gain from primitives out of reach vertically
        candidates = np.flatnonzero((near <= t_max) & ~above)
        ray_az = np.arctan2(dirs[:, 1], dirs[:, 0])
        width = np.radians(_sector_width_deg(ray_az) if sector_deg is None else sector_deg)
        n_sectors = int(np.ceil(2 * np.pi / width))
        sector = np.minimum(((ray_az + np.pi) / width).astype(np.int64), n_sectors - 1)
        band = np.searchsorted(_BANDS_M, limit)
        key = sector * (len(_BANDS_M) + 1) + band
        order = np.argsort(key, kind="stable")
        keys, starts = np.unique(key[order], return_index=True)
        ends = np.append(starts[1:], n)
        o32 = origin.astype(np.float32)[None]
        d32 = dirs.astype(np.float32)
        for k, s, e in zip(keys, starts, ends, strict=True):
            sec, bnd = divmod(int(k), len(_BANDS_M) + 1)
            reach = _BANDS_M[bnd] if bnd < len(_BANDS_M) else t_max
            centre = -np.pi + (sec + 0.5) * width
            gap = (centre_az[candidates] - centre + np.pi) % (2 * np.pi) - np.pi
            overlap = (gap + span_hi[candidates] >= -width / 2) & (gap + span_lo[candidates] <= width / 2)
            local = candidates[overlap & (near[candidates] <= reach)]
            if local.size == 0:
                continue
            rays = order[s:e]
            t, i = _nearest(scene, o32, d32[rays], *_split_kinds(scene, local))
            best_t[rays], best_i[rays] = t, i
    return _finish(scene, origins, dirs, best_t, best_i, t_max)


def cast_rays(
    scene: Scene, origins: np.ndarray, dirs: np.ndarray, t_max: float = 200.0, tile_m: float = 8.0
) -> RayHits:
    """Nearest hit of rays with their own origins (N, 3) and unit directions (N, 3) (e.g. shadow rays)."""
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    n = dirs.shape[0]
    limit = _ray_limits(origins, dirs, t_max, scene.z_top)
    best_t = np.full(n, np.inf, dtype=np.float32)
    best_i = np.full(n, MISS, dtype=np.int64)
    active = np.flatnonzero(limit > _EPS)
    if scene.n and active.size:
        tiles = np.floor(origins[active, :2] / tile_m).astype(np.int64)
        key = (tiles[:, 0] << 32) + (tiles[:, 1] & 0xFFFFFFFF)
        order = active[np.argsort(key, kind="stable")]
        _, starts = np.unique(np.sort(key, kind="stable"), return_index=True)
        ends = np.append(starts[1:], order.size)
        ends_xyz = origins + dirs * np.minimum(limit, t_max)[:, None]
        o32, d32 = origins.astype(np.float32), dirs.astype(np.float32)
        for s, e in zip(starts, ends, strict=True):
            rays = order[s:e]
            pts = np.concatenate([origins[rays], ends_xyz[rays]])
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            overlap = np.all((scene.xy_lo <= hi[:2]) & (scene.xy_hi >= lo[:2]), axis=1)
            overlap &= (scene.z_lo <= hi[2]) & (scene.z_hi >= lo[2])
            local = np.flatnonzero(overlap)
            if local.size == 0:
                continue
            t, i = _nearest(scene, o32[rays], d32[rays], *_split_kinds(scene, local))
            best_t[rays], best_i[rays] = t, i
    return _finish(scene, origins, dirs, best_t, best_i, t_max)
