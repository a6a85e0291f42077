"""Procedural albedo, colour and LiDAR reflectivity, box-filtered by the sample footprint."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.synthetic.raycast import RayHits
from app.synthetic.town import LANE_OFFSET_M, PARKING_STRIP_M, Town, TownLayout
from app.synthetic.world import Material

_MIN_FOOTPRINT = 1e-3
_LUMA = np.array([0.2126, 0.7152, 0.0722])


@dataclass(frozen=True)
class SurfaceSample:
    """Per hit: grey albedo, RGB tint, LiDAR reflectivity, material, and the query day's weathering field."""

    albedo: np.ndarray
    tint: np.ndarray
    reflectivity: np.ndarray
    material: np.ndarray
    weathering: np.ndarray


def hash_u32(*keys, seed=0) -> np.ndarray:
    """Integer hash (FNV-1a on 32-bit words, then an avalanche) of integer arrays, broadcast together."""
    arrays = np.broadcast_arrays(*[np.atleast_1d(k) for k in keys], np.atleast_1d(seed))
    shape = np.broadcast_shapes(*[np.shape(k) for k in keys], np.shape(seed))
    h = np.full(arrays[0].shape, 2166136261, dtype=np.uint32)
    for k in arrays:
        h = (h ^ _u32(k)) * np.uint32(16777619)
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h.reshape(shape)


def hash01(*keys, seed=0) -> np.ndarray:
    return (hash_u32(*keys, seed=seed) >> np.uint32(8)).astype(np.float64) / float(1 << 24)


def _u32(a) -> np.ndarray:
    a = np.asarray(a)
    return a if a.dtype == np.uint32 else a.astype(np.int64).astype(np.uint32)  # wraps modulo 2**32


def _lattice01(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray) -> np.ndarray:
    h = (ix * np.uint32(0x8DA6B343)) ^ (iy * np.uint32(0xD8163841)) ^ seed
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float64) * (1.0 / (1 << 24))


def value_noise(u: np.ndarray, v: np.ndarray, cell: float, seed) -> np.ndarray:
    """Smooth value noise in [0, 1] on a lattice of `cell` metres."""
    x, y = u / cell, v / cell
    fx, fy = np.floor(x), np.floor(y)
    ix, iy = _u32(fx), _u32(fy)
    fx, fy = x - fx, y - fy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    seed = hash_u32(seed, 0x5EED)  # decorrelates nearby seeds (octaves use seed + 7919 k)
    one = np.uint32(1)
    c00, c10 = _lattice01(ix, iy, seed), _lattice01(ix + one, iy, seed)
    c01, c11 = _lattice01(ix, iy + one, seed), _lattice01(ix + one, iy + one, seed)
    return (c00 * (1 - fx) + c10 * fx) * (1 - fy) + (c01 * (1 - fx) + c11 * fx) * fy


def fbm(u, v, cell: float, seed, footprint, octaves: int = 4) -> np.ndarray:
    """Zero-mean fractal noise (about +-0.5); octaves finer than twice the footprint fade out."""
    total = np.zeros(np.shape(u))
    amp, c = 1.0, cell
    norm = 0.0
    for k in range(octaves):
        fade = np.clip(c / (2 * footprint) - 1.0, 0.0, 1.0)
        total += amp * fade * (value_noise(u, v, c, seed + 7919 * k) - 0.5)
        norm += amp
        amp, c = amp * 0.5, c * 0.5
    return total / norm * 1.6


def pulse(d, half_width, footprint) -> np.ndarray:
    """Coverage of |d| < half_width by a box filter of width `footprint` centred at d (exact in 1D)."""
    fp = np.maximum(footprint, _MIN_FOOTPRINT)
    return np.clip(np.minimum(d + fp / 2, half_width) - np.maximum(d - fp / 2, -half_width), 0.0, None) / fp


def stripes(x, period, half_width, footprint) -> np.ndarray:
    """Coverage of stripes |x - k period| < half_width; their mean once the footprint nears the period."""
    d = x - period * np.round(x / period)
    mix = np.clip(2 * np.asarray(footprint) / period - 1.0, 0.0, 1.0)
    return (1 - mix) * pulse(d, half_width, footprint) + mix * (2 * half_width / period)


def rect(u, v, u0, u1, v0, v1, footprint) -> np.ndarray:
    return pulse(u - (u0 + u1) / 2, (u1 - u0) / 2, footprint) * pulse(
        v - (v0 + v1) / 2, (v1 - v0) / 2, footprint
    )


def glyphs(u, v, char_w, char_h, seed, footprint, density: float = 0.45) -> np.ndarray:
    """Ink coverage of text-like characters: each char cell is a random 5x7 bit grid with a blank margin."""
    cu, cv = np.floor(u / char_w), np.floor(v / char_h)
    fu, fv = u / char_w - cu, v / char_h - cv
    gx, gy = np.floor((fu - 0.1) / 0.8 * 5), np.floor((fv - 0.12) / 0.76 * 7)
    inside = (gx >= 0) & (gx < 5) & (gy >= 0) & (gy < 7)
    # Letters are mostly strokes: bits along a few random rows and columns of the cell.
    bit = hash01(
        cu.astype(np.int64), cv.astype(np.int64), gx.astype(np.int64), gy.astype(np.int64), seed=seed
    )
    row = hash01(cu.astype(np.int64), gy.astype(np.int64), 11, seed=seed) < 0.35
    col = hash01(cu.astype(np.int64), gx.astype(np.int64), 13, seed=seed) < 0.3
    ink = inside & ((bit < density * 0.5) | row | col)
    mix = np.clip(
        np.asarray(footprint) / (0.8 * char_w / 5) - 1.0, 0.0, 1.0
    )  # bits smaller than the footprint
    return (1 - mix) * ink + mix * 0.4


def _luma_normalized(rgb) -> np.ndarray:
    rgb = np.asarray(rgb, dtype=np.float64)
    return rgb / (rgb @ _LUMA)[..., None]


_FACADE_TINTS = _luma_normalized(
    [
        [1.1, 1.0, 0.8],
        [1.35, 0.85, 0.7],
        [1.0, 1.0, 1.0],
        [1.08, 1.02, 0.85],
        [0.9, 1.0, 1.15],
        [1.25, 1.0, 0.6],
    ]
)
_CAR_COLOURS = np.array([0.05, 0.8, 0.55, 0.25, 0.2, 0.35, 0.6, 0.12])
_CAR_TINTS = _luma_normalized(
    [
        [1, 1, 1],
        [1, 1, 1.02],
        [1, 1, 1.05],
        [1.9, 0.6, 0.5],
        [0.6, 0.8, 1.8],
        [0.8, 1.2, 0.8],
        [1.2, 1.1, 0.7],
        [1, 1, 1],
    ]
)
_SIGN_STYLES = np.array([[0.85, 0.1], [0.2, 0.85], [0.25, 0.85], [0.7, 0.1]])  # background, ink albedo
_SIGN_TINTS = _luma_normalized([[1, 1, 1], [0.5, 0.8, 1.9], [1.9, 0.55, 0.5], [1.3, 1.1, 0.3]])
_TINT = {
    Material.ROAD: _luma_normalized([1.0, 1.0, 1.03]),
    Material.SIDEWALK: _luma_normalized([1.03, 1.0, 0.96]),
    Material.POLE: _luma_normalized([0.95, 1.0, 1.05]),
    Material.LAMP: _luma_normalized([1.0, 1.0, 1.0]),
    Material.BARK: _luma_normalized([1.3, 0.95, 0.7]),
    Material.FOLIAGE: _luma_normalized([0.6, 1.25, 0.45]),
    Material.HEDGE: _luma_normalized([0.55, 1.2, 0.5]),
    Material.GRASS: _luma_normalized([0.8, 1.15, 0.55]),
}

# LiDAR response per material: reflectivity = offset + gain * albedo ** power (then retro / glass effects).
_RESPONSE = {
    Material.ROAD: (0.06, 0.60, 1.0),  # asphalt returns ~0.15-0.25 at 905 nm
    Material.SIDEWALK: (0.05, 0.55, 1.2),
    Material.FACADE: (0.05, 0.70, 0.8),
    Material.CAR: (0.06, 0.35, 1.5),
    Material.CAR_CABIN: (0.06, 0.35, 1.5),
    Material.POLE: (0.15, 0.50, 1.0),
    Material.LAMP: (0.15, 0.50, 1.0),
    Material.SIGN: (0.10, 0.40, 1.0),
    Material.BARK: (0.10, 0.60, 1.0),
    Material.FOLIAGE: (0.40, 0.90, 0.6),  # chlorophyll: dark in the visible, bright at 905 nm
    Material.HEDGE: (0.38, 0.90, 0.6),
    Material.GRASS: (0.30, 0.80, 0.7),
}


@dataclass
class _Pattern:
    albedo: np.ndarray
    tint: np.ndarray
    retro: np.ndarray  # 0..1 share of retro-reflective surface (LiDAR-bright paint, sign sheeting, plates)
    glass: np.ndarray  # 0..1 share of glass (LiDAR-dark)


def _plain(albedo, tint, n) -> _Pattern:
    return _Pattern(
        np.asarray(albedo, dtype=np.float64), np.broadcast_to(tint, (n, 3)).copy(), np.zeros(n), np.zeros(n)
    )


def _ground(layout: TownLayout, x, y, fp) -> tuple[_Pattern, np.ndarray]:
    """Road surface with markings inside the built extent, grass outside; returns (pattern, material)."""
    n = x.size
    seed = layout.seed
    w = layout.street_width
    xy = np.stack([x, y], axis=1)
    inside = np.all((xy >= layout.extent_lo) & (xy <= layout.extent_hi), axis=1)
    sx, sy = layout.street_x, layout.street_y
    ix = np.abs(x[:, None] - sx[None]).argmin(axis=1)
    iy = np.abs(y[:, None] - sy[None]).argmin(axis=1)
    dx, dy = x - sx[ix], y - sy[iy]
    on_ns, on_ew = np.abs(dx) < w / 2, np.abs(dy) < w / 2
    crossing = on_ns & on_ew
    ns = on_ns & ~on_ew
    # Street-aligned coordinates: across (signed, from the axis), along, a = signed distance to the crossing.
    across = np.where(ns, dx, dy)
    along = np.where(ns, y, x)
    a = np.where(ns, dy, dx)
    axis = ns.astype(np.int64)
    arm = np.sign(a).astype(np.int64)
    dist = np.abs(a) - w / 2
    lane = -np.sign(a) * np.sign(across) > 0  # the half of the road that drives into this crossing
    lateral = np.abs(across) - LANE_OFFSET_M
    key = (ix, iy, axis, arm)

    asphalt = 0.2 + 0.06 * fbm(x, y, 3.0, seed, fp) + 0.05 * fbm(x, y, 0.3, seed + 1, fp, 3)
    repair = pulse(value_noise(x, y, 7.0, seed + 2) - 0.9, 0.1, 0.02)  # repaired patches, darker
    asphalt -= 0.06 * repair
    asphalt -= 0.03 * pulse(lateral - 0.0, 1.2, fp) * (~crossing)  # polished wheel tracks
    ink = np.zeros(n)
    streets = ~crossing
    dash = pulse(along - 9.0 * np.round(along / 9.0), 1.5, fp)
    ink += streets * (dist > 7.0) * pulse(across, 0.075, fp) * dash
    ink += streets * (dist > 0.5) * pulse(np.abs(across) - (w / 2 - PARKING_STRIP_M), 0.06, fp)
    slots = hash01(ix * 31 + iy, axis, seed=seed + 3) < 0.5
    ink += streets * slots * (np.abs(across) > w / 2 - PARKING_STRIP_M) * stripes(along, 6.0, 0.06, fp)
    has_crosswalk = hash01(*key, seed=seed + 4) < 0.65
    zebra = (
        pulse(dist - 2.5, 1.5, fp) * stripes(across + 0.25, 1.0, 0.25, fp) * (np.abs(across) < w / 2 - 0.4)
    )
    ink += streets * has_crosswalk * zebra
    stop_at = np.where(has_crosswalk, 4.8, 1.0)
    ink += streets * lane * (np.abs(across) < w / 2 - PARKING_STRIP_M) * pulse(dist - stop_at, 0.2, fp)
    has_arrow = hash01(*key, seed=seed + 5) < 0.6
    m = dist - 9.0  # from the arrow tip, pointing to the crossing
    head = pulse(m - 0.7, 0.7, fp) * pulse(lateral, 0.55 * np.clip(m / 1.4, 0, 1), fp)
    shaft = pulse(m - 3.1, 1.7, fp) * pulse(lateral, 0.12, fp)
    kind = hash01(*key, seed=seed + 6)
    branch = (kind < 0.4) * pulse(m - 3.6, 0.4, fp) * pulse(lateral * np.sign(kind - 0.2) - 0.45, 0.35, fp)
    ink += streets * lane * has_arrow * np.clip(head + shaft + branch, 0, 1)
    has_text = hash01(*key, seed=seed + 7) < 0.35
    text = glyphs(lateral + 0.9, dist - 13.0, 0.6, 2.2, hash_u32(*key, seed=seed + 8), fp)
    ink += streets * lane * has_text * (np.abs(lateral) < 0.9) * (dist > 13.0) * (dist < 15.2) * text
    manhole_at = 8.0 + 30.0 * hash01(*key, seed=seed + 9)
    ring = np.hypot(dist - manhole_at, lateral + 0.8)
    asphalt = asphalt - 0.08 * pulse(ring, 0.35, fp) * streets * (hash01(*key, seed=seed + 10) < 0.5)
    wear = 0.75 + 0.25 * value_noise(x, y, 0.7, seed + 11)
    ink = np.clip(ink, 0, 1) * wear
    road_albedo = asphalt * (1 - ink) + 0.85 * ink
    grass = 0.2 + 0.08 * fbm(x, y, 1.5, seed + 12, fp)
    is_road = inside & (on_ns | on_ew)
    material = np.where(is_road, int(Material.ROAD), int(Material.GRASS))
    albedo = np.where(is_road, road_albedo, grass)
    tint = np.where(is_road[:, None], _TINT[Material.ROAD], _TINT[Material.GRASS])
    retro = np.where(is_road, ink, 0.0)
    return _Pattern(albedo, tint, retro, np.zeros(n)), material


def _sidewalk(p, n_hat, lo, hi, seed, fp, sidewalk_width) -> _Pattern:
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    top = n_hat[:, 2] > 0.5
    edge = np.minimum.reduce([x - lo[:, 0], hi[:, 0] - x, y - lo[:, 1], hi[:, 1] - y])
    tile = 0.3 + 0.3 * hash01(seed, 1)
    tiles = np.floor(x / tile).astype(np.int64), np.floor(y / tile).astype(np.int64)
    joint = np.maximum(stripes(x, tile, 0.006, fp), stripes(y, tile, 0.006, fp))
    paving = 0.45 + 0.14 * (hash01(*tiles, seed=seed) - 0.5) + 0.05 * fbm(x, y, 2.0, seed, fp)
    paving = paving * (1 - joint) + 0.28 * joint
    kerb_top = 0.62 + 0.05 * fbm(x, y, 0.5, seed + 1, fp)
    yard = 0.3 + 0.1 * fbm(x, y, 1.0, seed + 2, fp)
    top_albedo = np.where(edge < 0.25, kerb_top, np.where(edge < sidewalk_width, paving, yard))
    u = np.where(np.abs(n_hat[:, 0]) > 0.5, y, x)
    side = 0.55 + 0.06 * fbm(u, z, 0.4, seed + 3, fp) - 0.1 * stripes(u, 1.0, 0.006, fp)
    return _plain(np.where(top, top_albedo, side), _TINT[Material.SIDEWALK], p.shape[0])


def _facade(u, v, width, top, seed, fp) -> _Pattern:
    n = u.size
    style = hash01(seed, 1)
    is_brick, is_panel = (style >= 0.5) & (style < 0.8), style >= 0.8
    base = np.where(
        is_brick, 0.3 + 0.15 * hash01(seed, 2), np.where(is_panel, 0.4, 0.45) + 0.3 * hash01(seed, 3)
    )
    floor_h = 2.9 + 0.7 * hash01(seed, 4)
    cell = 2.4 + 1.4 * hash01(seed, 5)
    shop = hash01(seed, 6) < 0.55
    ground_h = floor_h + np.where(shop, 0.9, 0.2)
    tint = _FACADE_TINTS[(hash_u32(seed, 7) % len(_FACADE_TINTS)).astype(np.int64)]
    tint = np.where(is_brick[:, None], _FACADE_TINTS[1], tint)

    albedo = base + 0.10 * fbm(u, v, 1.5, seed, fp)
    row = np.floor(v / 0.075)
    brick_u = u + 0.12 * (row % 2)
    mortar = np.maximum(stripes(v, 0.075, 0.006, fp), stripes(brick_u, 0.24, 0.006, fp))
    brick_tone = 1 + 0.25 * (
        hash01(np.floor(brick_u / 0.24).astype(np.int64), row.astype(np.int64), seed=seed) - 0.5
    )
    albedo = np.where(is_brick, (albedo * brick_tone) * (1 - mortar) + 0.55 * mortar, albedo)
    panel_joint = np.maximum(stripes(u, 1.5, 0.01, fp), stripes(v, floor_h, 0.01, fp))
    albedo = np.where(is_panel, albedo * (1 - 0.5 * panel_joint), albedo)
    albedo = albedo * (1 - 0.45 * pulse(v - 0.22, 0.22, fp))  # dark base band
    albedo += 0.2 * pulse(v - ground_h, 0.08, fp)  # cornice line above the ground floor

    n_cells = np.maximum(np.floor(width / cell), 1)
    margin = (width - n_cells * cell) / 2
    cu = (u - margin) / cell
    ci = np.floor(cu)
    fu = (cu - ci - 0.5) * cell
    in_grid = (ci >= 0) & (ci < n_cells)
    ci = ci.astype(np.int64)

    glass = np.zeros(n)
    # Upper floors: framed windows, glass tone varying per window (curtains, reflections).
    fl = np.floor((v - ground_h) / floor_h)
    fv = (v - ground_h) - (fl + 0.5) * floor_h
    win_w = cell * (0.35 + 0.3 * hash01(seed, 8))
    win_h = floor_h * (0.45 + 0.2 * hash01(seed, 9))
    upper = in_grid & (v > ground_h) & (v < top - 0.4)
    pane = upper * rect(fu, fv, -win_w / 2, win_w / 2, -win_h / 2, win_h / 2, fp)
    frame = upper * rect(fu, fv, -win_w / 2 - 0.08, win_w / 2 + 0.08, -win_h / 2 - 0.12, win_h / 2 + 0.06, fp)
    pane_tone = 0.07 + 0.15 * hash01(ci, fl.astype(np.int64), seed=seed)
    albedo = albedo * (1 - frame) + 0.8 * (frame - pane) + pane_tone * pane
    glass += pane
    # Ground floor. Shops: big windows with stickers, a door every few cells, a sign band with lettering.
    door_cell = hash01(ci, 21, seed=seed) < np.where(shop, 0.25, 0.0)
    door_cell |= ci == np.floor(hash01(seed, 10) * n_cells).astype(np.int64)
    door = in_grid & door_cell
    door_cov = door * pulse(fu, 0.55, fp) * pulse(v - 1.1, 1.1, fp)
    door_tone = 0.08 + 0.5 * hash01(ci, 22, seed=seed)
    shop_win = in_grid * shop * ~door_cell * rect(fu, v, -cell * 0.42, cell * 0.42, 0.5, ground_h - 1.05, fp)
    res_win = in_grid * ~shop * ~door_cell * rect(fu, v, -win_w / 2, win_w / 2, 0.9, 2.2, fp)
    ground_glass = shop_win + res_win
    sticker = glyphs(u, v - 1.1, 0.16, 0.22, hash_u32(seed, 23), fp) * pulse(v - 1.3, 0.2, fp)
    sticker *= hash01(ci, 24, seed=seed) < 0.6
    glass_tone = 0.1 + 0.12 * hash01(ci, 25, seed=seed) + 0.6 * sticker
    albedo = albedo * (1 - ground_glass - door_cov) + glass_tone * ground_glass + door_tone * door_cov
    glass += ground_glass * (1 - sticker)
    # Posters on the piers between windows (residential) or beside the doors.
    poster_on = hash01(ci, 26, seed=seed) < 0.45
    poster = in_grid * poster_on * ~door_cell * rect(fu, v, cell / 2 - 0.55, cell / 2 - 0.05, 0.7, 1.9, fp)
    poster *= ~shop
    poster_ink = glyphs(u, v - 0.7, 0.12, 0.17, hash_u32(seed, 27), fp)
    poster_bg = 0.2 + 0.7 * hash01(ci, 28, seed=seed)
    albedo = albedo * (1 - poster) + poster * (poster_bg * (1 - poster_ink) + (1 - poster_bg) * poster_ink)
    band = shop * rect(u, v, 0.3, width - 0.3, ground_h - 0.85, ground_h - 0.15, fp)
    letters = glyphs(u - 0.3, v - (ground_h - 0.85) - 0.05, 0.42, 0.6, hash_u32(seed, 29), fp)
    band_bg = np.where(hash01(seed, 30) < 0.5, 0.85, 0.12)
    albedo = albedo * (1 - band) + band * (band_bg * (1 - letters) + (1 - band_bg) * letters)
    return _Pattern(np.clip(albedo, 0.02, 0.95), tint, np.zeros(n), np.clip(glass, 0, 1))


def _car(u, v, n_hat, seed, fp, cabin: np.ndarray, u_len: np.ndarray) -> _Pattern:
    colour = (hash_u32(seed, 1) % len(_CAR_COLOURS)).astype(np.int64)
    paint = _CAR_COLOURS[colour] + 0.03 * fbm(u, v, 0.5, seed, fp, 2)
    tint = _CAR_TINTS[colour]
    side = np.abs(n_hat[:, 2]) < 0.5
    albedo = np.where(side & (v < 0.42), 0.06, paint)
    end = side & (u_len < 2.2)  # faces across the car's axis (front, back)
    plate = end * rect(u, v, u_len / 2 - 0.26, u_len / 2 + 0.26, 0.36, 0.48, fp)
    lights = end * (pulse(np.abs(u - u_len / 2) - (u_len / 2 - 0.3), 0.15, fp) * pulse(v - 0.72, 0.07, fp))
    albedo = albedo * (1 - plate - lights) + 0.85 * plate + 0.7 * lights
    window = (
        cabin * side * pulse(v - 1.2, 0.2, fp) * (1 - pulse(np.abs(u - u_len / 2) - (u_len / 2), 0.08, fp))
    )
    albedo = albedo * (1 - window) + 0.06 * window
    return _Pattern(albedo, tint, plate, window)


def _sign(u, v, n_hat, seed, fp, u_len, v0, v1) -> _Pattern:
    n = u.size
    style = (hash_u32(seed, 1) % len(_SIGN_STYLES)).astype(np.int64)
    bg, ink_tone = _SIGN_STYLES[style, 0], _SIGN_STYLES[style, 1]
    face = np.abs(n_hat[:, 2]) < 0.5
    border = 1 - rect(u, v, 0.05, u_len - 0.05, v0 + 0.05, v1 - 0.05, fp)
    ink = glyphs(u - 0.1, v - v0 - 0.1, 0.14, 0.2, seed, fp) * rect(
        u, v, 0.1, u_len - 0.1, v0 + 0.1, v1 - 0.1, fp
    )
    albedo = bg * (1 - ink) + ink_tone * ink
    albedo = albedo * (1 - border) + 0.85 * border
    albedo = np.where(face, albedo, 0.4)
    return _Pattern(albedo, _SIGN_TINTS[style], face * 1.0, np.zeros(n))


def _face_coordinates(p, n_hat, lo, hi):
    """(u, v, u_len): u along the face from its lower corner, v = height (horizontal faces: v along y)."""
    horizontal = np.abs(n_hat[:, 2]) > 0.5
    faces_x = np.abs(n_hat[:, 0]) > 0.5
    u = np.where(faces_x, p[:, 1] - lo[:, 1], p[:, 0] - lo[:, 0])
    u_len = np.where(faces_x, hi[:, 1] - lo[:, 1], hi[:, 0] - lo[:, 0])
    v = np.where(horizontal, p[:, 1] - lo[:, 1], p[:, 2])
    return u, v, u_len


def shade_surfaces(town: Town, hits: RayHits, footprint: np.ndarray) -> SurfaceSample:
    """Appearance of every hit (misses: albedo 0); footprint (N,): the sample's size on the surface (m)."""
    prims = town.prims
    n = hits.t.shape[0]
    fp = np.maximum(np.broadcast_to(np.asarray(footprint, dtype=np.float64), (n,)), _MIN_FOOTPRINT)
    albedo, tint = np.zeros(n), np.ones((n, 3))
    retro, glass = np.zeros(n), np.zeros(n)
    material = np.full(n, -1, dtype=np.int64)
    weathering = np.zeros(n)
    kind = prims.kind_of(hits.prim)
    prim = np.maximum(hits.prim, 0)
    mat_of_hit = np.where(kind >= 0, prims.material[np.minimum(prim, prims.n_primitives - 1)], -1)

    def put(sel, pat: _Pattern, mat) -> None:
        albedo[sel], tint[sel], retro[sel], glass[sel], material[sel] = (
            pat.albedo,
            pat.tint,
            pat.retro,
            pat.glass,
            mat,
        )

    sel = np.flatnonzero(kind == 3)
    if sel.size:
        pat, mat = _ground(town.layout, hits.point[sel, 0], hits.point[sel, 1], fp[sel])
        put(sel, pat, mat)
        weathering[sel] = fbm(hits.point[sel, 0], hits.point[sel, 1], 4.0, town.layout.seed + 99, fp[sel], 2)

    boxes = kind == 0
    for mat in np.unique(mat_of_hit[boxes]):
        sel = np.flatnonzero(boxes & (mat_of_hit == mat))
        i = hits.prim[sel]
        p, nh = hits.point[sel], hits.normal[sel]
        lo, hi, seed = prims.box_lo[i], prims.box_hi[i], prims.seed[i].astype(np.int64)
        u, v, u_len = _face_coordinates(p, nh, lo, hi)
        m = Material(int(mat))
        if m == Material.SIDEWALK:
            pat = _sidewalk(p, nh, lo, hi, seed, fp[sel], town.layout.sidewalk_width)
        elif m == Material.FACADE:
            pat = _facade(u, v, u_len, hi[:, 2], seed, fp[sel])
            roof = nh[:, 2] > 0.5
            pat.albedo = np.where(roof, 0.3 + 0.1 * fbm(p[:, 0], p[:, 1], 2.0, seed, fp[sel]), pat.albedo)
        elif m in (Material.CAR, Material.CAR_CABIN):
            pat = _car(u, v, nh, seed, fp[sel], np.full(sel.size, m == Material.CAR_CABIN), u_len)
        elif m == Material.SIGN:
            pat = _sign(u, v, nh, seed, fp[sel], u_len, lo[:, 2], hi[:, 2])
        elif m == Material.HEDGE:
            pat = _plain(0.1 + 0.1 * fbm(u, v + p[:, 0] + p[:, 1], 0.25, seed, fp[sel]), _TINT[m], sel.size)
        else:
            pat = _plain(
                0.45 + 0.1 * fbm(u, v, 0.5, seed, fp[sel]), _TINT.get(m, _TINT[Material.POLE]), sel.size
            )
        put(sel, pat, int(mat))
        weathering[sel] = fbm(u, v, 3.0, seed + 99, fp[sel], 2)

    sel = np.flatnonzero(kind == 1)
    if sel.size:
        i = hits.prim[sel] - prims.n_boxes
        p = hits.point[sel]
        seed = prims.seed[hits.prim[sel]].astype(np.int64)
        r = prims.cyl_radius[i]
        ang = np.arctan2(p[:, 1] - prims.cyl_xy[i, 1], p[:, 0] - prims.cyl_xy[i, 0])
        u, v = ang * r, p[:, 2]
        mats = mat_of_hit[sel]
        bark = 0.18 + 0.12 * fbm(u * 3.0, v * 0.5, 0.3, seed, fp[sel])
        metal = 0.5 + 0.05 * fbm(u, v, 0.5, seed, fp[sel]) - 0.3 * pulse(v - 2.2, 0.05, fp[sel])
        is_bark = mats == int(Material.BARK)
        pat = _Pattern(
            np.where(is_bark, bark, metal),
            np.where(is_bark[:, None], _TINT[Material.BARK], _TINT[Material.POLE]),
            np.zeros(sel.size),
            np.zeros(sel.size),
        )
        put(sel, pat, mats)
        weathering[sel] = fbm(u, v, 2.0, seed + 99, fp[sel], 2)

    sel = np.flatnonzero(kind == 2)
    if sel.size:
        i = hits.prim[sel] - prims.n_boxes - prims.n_cylinders
        p = hits.point[sel]
        seed = prims.seed[hits.prim[sel]].astype(np.int64)
        rel = p - prims.ell_center[i]
        u = np.arctan2(rel[:, 1], rel[:, 0]) * prims.ell_radii[i, 0]
        leaves = 0.13 + 0.14 * fbm(u, rel[:, 2], 0.35, seed, fp[sel])
        pat = _plain(leaves, _TINT[Material.FOLIAGE], sel.size)
        put(sel, pat, int(Material.FOLIAGE))
        weathering[sel] = fbm(u, rel[:, 2], 1.0, seed + 99, fp[sel], 2)

    albedo = np.clip(albedo, 0.0, 1.0)
    reflectivity = _reflectivity(albedo, material, retro, glass, hits, fp)
    return SurfaceSample(albedo, tint, reflectivity, material, weathering)


def _reflectivity(albedo, material, retro, glass, hits: RayHits, fp) -> np.ndarray:
    """NIR reflectivity: the material's curve of the albedo, retro boost, glass loss, NIR-only texture."""
    refl = np.zeros(albedo.shape)
    for mat, (offset, gain, power) in _RESPONSE.items():
        sel = material == int(mat)
        refl[sel] = offset + gain * albedo[sel] ** power
    refl = refl * (1 - retro) + retro * np.maximum(0.9, refl)
    refl = refl * (1 - glass) + glass * 0.03
    p = hits.point
    nir = fbm(p[:, 0] + p[:, 2], p[:, 1] - p[:, 2], 2.0, 424242, fp, 2)
    return np.clip(refl * (1 + 0.08 * nir), 0.0, 1.0) * (material >= 0)
