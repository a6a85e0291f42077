"""Procedural town layout from its config: a look-alike street grid, buildings, cars, a looping route."""

from __future__ import annotations

import functools
import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from app.config import SyntheticTownConfig
from app.errors import LidarRelocError
from app.synthetic.raycast import Scene
from app.synthetic.world import DAY_MAP, DAY_QUERY, Material, PrimitiveBuilder, Primitives

PLINTH_HEIGHT_M = 0.12  # kerb height: block plinths carry the sidewalks
LANE_OFFSET_M = 1.75  # right-hand traffic: the lane centre is this far right of the street axis
PARKING_STRIP_M = 2.2  # kerb-side parking strip width on each side
TURN_RADIUS_M = 5.0
ROUTE_STEP_M = 0.05


class SyntheticConfigError(LidarRelocError):
    code = "invalid_synthetic_config"


@dataclass(frozen=True)
class TownLayout:
    """Street grid geometry that the ground texture needs: street axes, widths and the built extent."""

    street_x: np.ndarray  # x of the north-south street axes (nx + 1)
    street_y: np.ndarray  # y of the east-west street axes (ny + 1)
    street_width: float
    sidewalk_width: float
    extent_lo: np.ndarray  # (2,) xy corner of the built area (outer faces of the outer blocks)
    extent_hi: np.ndarray
    seed: int


@dataclass(frozen=True)
class Town:
    """A generated town: its primitives, layout and the mapping drive's route (lane centre polyline)."""

    config: SyntheticTownConfig
    layout: TownLayout
    prims: Primitives
    route_xy: np.ndarray  # (M, 2) points every ROUTE_STEP_M along the route
    route_s: np.ndarray  # (M,) arc length

    @property
    def route_length_m(self) -> float:
        return float(self.route_s[-1])

    @cached_property
    def map_scene(self) -> Scene:
        return self._scene(DAY_MAP)

    @cached_property
    def query_scene(self) -> Scene:
        return self._scene(DAY_QUERY)

    def _scene(self, day: int) -> Scene:
        view, ids = self.prims.for_day(day)
        return Scene(view, ids, self.prims.ground_id)

    def route_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lane-centre positions (K, 2) and headings (K,) (rad, from +x) at arc lengths s (K,)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.route_length_m)
        x = np.interp(s, self.route_s, self.route_xy[:, 0])
        y = np.interp(s, self.route_s, self.route_xy[:, 1])
        ahead = np.clip(s + 0.5, 0, self.route_length_m)
        behind = np.clip(s - 0.5, 0, self.route_length_m)
        dx = np.interp(ahead, self.route_s, self.route_xy[:, 0]) - np.interp(
            behind, self.route_s, self.route_xy[:, 0]
        )
        dy = np.interp(ahead, self.route_s, self.route_xy[:, 1]) - np.interp(
            behind, self.route_s, self.route_xy[:, 1]
        )
        return np.stack([x, y], axis=1), np.arctan2(dy, dx)


def validate_config(config: SyntheticTownConfig) -> None:
    checks = {
        "blocks_x": config.blocks_x >= 1,
        "blocks_y": config.blocks_y >= 1,
        "block_size_m": config.block_size_m >= 2 * config.sidewalk_width_m + 20.0,
        "street_width_m": config.street_width_m >= 2 * (LANE_OFFSET_M + PARKING_STRIP_M),
        "map_length_m": config.map_length_m > 0,
        "drive_speed_mps": config.drive_speed_mps > 0,
        "scan_rate_hz": config.scan_rate_hz > 0,
        "lidar_beams": config.lidar_beams >= 1,
        "lidar_azimuth_steps": config.lidar_azimuth_steps >= 8,
        "lidar_range_m": config.lidar_range_m > 0,
        "lidar_keep_fraction": 0 < config.lidar_keep_fraction <= 1,
        "lidar_response_jitter": 0 <= config.lidar_response_jitter <= 2,
        "street_clutter": 0 <= config.street_clutter <= 1,
        "lidar_intensity_levels": config.lidar_intensity_levels >= 2,
        "appearance_change": 0 <= config.appearance_change <= 1,
        "camera_width": config.camera_width >= 8,
        "camera_height": config.camera_height >= 8,
        "camera_fx": config.camera_fx > 0,
        "camera_fy": config.camera_fy > 0,
        "query_count": config.query_count >= 0,
        "map_voxel_m": config.map_voxel_m >= 0,
        "gamma": config.gamma > 0,
    }
    bad = [name for name, ok in checks.items() if not ok]
    if bad:
        values = ", ".join(f"{name}={getattr(config, name)!r}" for name in bad)
        raise SyntheticConfigError(f"out of range: {values}", source="SyntheticTownConfig")


def _seed_of(rng: np.random.Generator) -> int:
    return int(rng.integers(0, 2**32))


def _add_buildings(
    b: PrimitiveBuilder, rng, cfg: SyntheticTownConfig, lo: np.ndarray, hi: np.ndarray
) -> None:
    s = cfg.sidewalk_width_m
    ilo, ihi = lo + s, hi - s
    h_lo, h_hi = cfg.building_height_m
    corner = 18.0  # the north/south rows own the corners; east/west rows fill between them
    for side in ("south", "north", "west", "east"):
        along_axis = 0 if side in ("south", "north") else 1
        a0, a1 = ilo[along_axis], ihi[along_axis]
        if along_axis == 1:
            a0, a1 = a0 + corner, a1 - corner
        pos = a0
        while a1 - pos > 4.0:
            width = min(rng.uniform(8.0, 20.0), a1 - pos)
            if a1 - pos - width < 6.0:
                width = a1 - pos
            if rng.random() > 0.08:  # else: a gap between buildings
                setback = rng.uniform(0.0, 1.5) if rng.random() < 0.5 else 0.0
                depth = rng.uniform(10.0, 16.0)
                height = rng.uniform(h_lo, h_hi)
                box_lo, box_hi = np.zeros(3), np.array([0.0, 0.0, height])
                other = 1 - along_axis
                box_lo[along_axis], box_hi[along_axis] = pos + 0.02, pos + width - 0.02
                if side in ("south", "west"):
                    box_lo[other] = ilo[other] + setback
                    box_hi[other] = box_lo[other] + depth
                else:
                    box_hi[other] = ihi[other] - setback
                    box_lo[other] = box_hi[other] - depth
                b.box(box_lo, box_hi, Material.FACADE, _seed_of(rng))
            pos += width


def _add_park(b: PrimitiveBuilder, rng, cfg: SyntheticTownConfig, lo: np.ndarray, hi: np.ndarray) -> None:
    s = cfg.sidewalk_width_m
    ilo, ihi = lo + s, hi - s
    t, h = 0.8, rng.uniform(0.9, 1.6)
    seed = _seed_of(rng)
    b.box((ilo[0], ilo[1], 0.0), (ihi[0], ilo[1] + t, h), Material.HEDGE, seed)
    b.box((ilo[0], ihi[1] - t, 0.0), (ihi[0], ihi[1], h), Material.HEDGE, seed + 1)
    b.box((ilo[0], ilo[1] + t, 0.0), (ilo[0] + t, ihi[1] - t, h), Material.HEDGE, seed + 2)
    b.box((ihi[0] - t, ilo[1] + t, 0.0), (ihi[0], ihi[1] - t, h), Material.HEDGE, seed + 3)
    for _ in range(int(rng.integers(5, 12))):
        x, y = rng.uniform(ilo[0] + 4, ihi[0] - 4), rng.uniform(ilo[1] + 4, ihi[1] - 4)
        _add_tree(b, rng, x, y, scale=rng.uniform(1.0, 1.6))


def _add_tree(b: PrimitiveBuilder, rng, x: float, y: float, scale: float = 1.0) -> None:
    trunk_h = rng.uniform(2.4, 3.2) * scale
    b.cylinder(x, y, 0.12 * scale + 0.04, 0.0, trunk_h + 0.5, Material.BARK, _seed_of(rng))
    r = rng.uniform(1.5, 2.3) * scale
    b.ellipsoid(
        (x, y, trunk_h + 0.8 * r), (r, r * rng.uniform(0.85, 1.15), 0.9 * r), Material.FOLIAGE, _seed_of(rng)
    )


def _sidewalk_point(along: int, kerb: float, inward: float, a: float, depth: float) -> np.ndarray:
    """(x, y) at ``a`` along the side's axis, ``depth`` metres in from its kerb."""
    p = np.zeros(2)
    p[along], p[1 - along] = a, kerb + inward * depth
    return p


def _block_sides(lo: np.ndarray, hi: np.ndarray) -> Iterator[tuple[int, int, float, float]]:
    """(along, other, kerb, inward) of a block's south, north, west and east sidewalks: the axis the
    sidewalk runs along, the other axis, the kerb's coordinate on it and the sign that points inwards."""
    for side in ("south", "north", "west", "east"):
        along = 0 if side in ("south", "north") else 1
        other = 1 - along
        low_side = side in ("south", "west")
        yield along, other, float(lo[other] if low_side else hi[other]), 1.0 if low_side else -1.0


def _add_sidewalk_furniture(b: PrimitiveBuilder, rng, cfg: SyntheticTownConfig, lo, hi) -> None:
    for along, other, kerb, inward in _block_sides(lo, hi):
        a0, a1 = lo[along], hi[along]
        at = functools.partial(_sidewalk_point, along, kerb, inward)
        # Street lamps every ~25 m, 0.5 m from the kerb, heads reaching over the road.
        phase = rng.uniform(4.0, 14.0)
        for a in np.arange(a0 + phase, a1 - 3.0, rng.uniform(22.0, 28.0)):
            p = at(a, 0.5)
            b.cylinder(p[0], p[1], 0.08, 0.0, 6.5, Material.POLE, _seed_of(rng))
            head_lo, head_hi = np.array([0.0, 0.0, 6.3]), np.array([0.0, 0.0, 6.55])
            head_lo[along], head_hi[along] = a - 0.2, a + 0.2
            ends = sorted([kerb + inward * 0.5, kerb - inward * 0.9])
            head_lo[other], head_hi[other] = ends
            b.box(head_lo, head_hi, Material.LAMP, _seed_of(rng))
        if rng.random() < 0.5:
            spacing = cfg.tree_spacing_m * rng.uniform(0.85, 1.15)
            for a in np.arange(a0 + spacing / 2 + 1.0, a1 - 2.0, spacing):
                p = at(a + rng.uniform(-1, 1), 1.7)
                _add_tree(b, rng, p[0], p[1])
        # A street sign near each end, plate facing the traffic along the street.
        for a in (a0 + 2.5, a1 - 2.5):
            if rng.random() < 0.6:
                p = at(a, 0.4)
                b.cylinder(p[0], p[1], 0.04, 0.0, 2.9, Material.POLE, _seed_of(rng))
                w, hgt = rng.uniform(0.5, 0.9), rng.uniform(0.4, 0.8)
                plate_lo, plate_hi = np.array([0.0, 0.0, 2.9 - hgt]), np.array([0.0, 0.0, 2.9])
                plate_lo[along], plate_hi[along] = a + 0.05, a + 0.09
                plate_lo[other], plate_hi[other] = p[other] - w / 2, p[other] + w / 2
                b.box(plate_lo, plate_hi, Material.SIGN, _seed_of(rng))
        for _ in range(int(rng.integers(0, 3))):
            p = at(rng.uniform(a0 + 5, a1 - 5), cfg.sidewalk_width_m - 0.6)
            size = rng.uniform(0.5, 1.0)
            b.box(
                (p[0] - size / 2, p[1] - size / 2, 0.0),
                (p[0] + size / 2, p[1] + size / 2, rng.uniform(0.8, 1.3)),
                Material.POLE,
                _seed_of(rng),
            )


def _add_street_clutter(b: PrimitiveBuilder, rng, cfg: SyntheticTownConfig, lo, hi) -> None:
    """Bollard rows, bicycle stands, cabinets and traffic-light poles on a block's sidewalks, each with
    probability ``street_clutter``: what a real junction shows 15-25 m away (docs/results.md, stop 37)."""
    share = cfg.street_clutter
    for along, other, kerb, inward in _block_sides(lo, hi):
        a0, a1 = lo[along] + 1.0, hi[along] - 1.0
        at = functools.partial(_sidewalk_point, along, kerb, inward)
        if rng.random() < share:  # a row of bollards along the kerb
            start = rng.uniform(a0, max(a0, a1 - 6.0))
            stop = min(a1, start + rng.uniform(5.0, 20.0))
            radius, height = rng.uniform(0.05, 0.1), rng.uniform(0.7, 1.1)
            for a in np.arange(start, stop, rng.uniform(1.2, 3.0)):
                p = at(a, 0.3)
                b.cylinder(p[0], p[1], radius, 0.0, height, Material.POLE, _seed_of(rng))
        if rng.random() < share:  # bicycle stands: thin hoops across the sidewalk
            start = rng.uniform(a0, max(a0, a1 - 5.0))
            for k in range(int(rng.integers(3, 8))):
                a = start + 0.8 * k
                centre = at(a, 1.2)
                lo_box, hi_box = np.zeros(3), np.zeros(3)
                lo_box[along], hi_box[along] = a - 0.03, a + 0.03
                lo_box[other], hi_box[other] = centre[other] - 0.4, centre[other] + 0.4
                hi_box[2] = 0.8
                b.box(lo_box, hi_box, Material.POLE, _seed_of(rng))
        if rng.random() < 0.5 * share:  # a cabinet or kiosk against the facade side of the sidewalk
            a = rng.uniform(a0 + 1.0, max(a0 + 1.0, a1 - 1.0))
            length, depth, height = rng.uniform(0.8, 2.5), rng.uniform(0.5, 1.8), rng.uniform(1.2, 2.6)
            centre = at(a, cfg.sidewalk_width_m - depth / 2 - 0.2)
            lo_box, hi_box = np.zeros(3), np.zeros(3)
            lo_box[along], hi_box[along] = a - length / 2, a + length / 2
            lo_box[other], hi_box[other] = centre[other] - depth / 2, centre[other] + depth / 2
            hi_box[2] = height
            b.box(lo_box, hi_box, Material.CAR if rng.random() < 0.5 else Material.POLE, _seed_of(rng))
        if rng.random() < share:  # a traffic-light pole near the corner, its head facing the street
            p = at(a0 + rng.uniform(0.5, 2.0), 0.5)
            b.cylinder(p[0], p[1], 0.07, 0.0, 3.6, Material.POLE, _seed_of(rng))
            b.box(
                (p[0] - 0.15, p[1] - 0.15, 2.6), (p[0] + 0.15, p[1] + 0.15, 3.5), Material.SIGN, _seed_of(rng)
            )


def _add_parked_cars(b: PrimitiveBuilder, rng, cfg: SyntheticTownConfig, layout: TownLayout) -> None:
    w = cfg.street_width_m
    moved = 0.35 * cfg.appearance_change  # share of slots whose occupancy changes between the days
    segments = []
    for axis, lines, cross in ((1, layout.street_x, layout.street_y), (0, layout.street_y, layout.street_x)):
        for line in lines:
            for c0, c1 in itertools.pairwise(cross):
                segments.append((axis, line, c0 + w / 2 + 7.0, c1 - w / 2 - 7.0))
    for axis, line, s0, s1 in segments:
        for side in (-1.0, 1.0):
            for s in np.arange(s0, s1 - 5.0, 6.0):
                on_map = rng.random() < cfg.parked_car_density
                on_query = (not on_map) if rng.random() < moved else on_map
                days = (DAY_MAP if on_map else 0) | (DAY_QUERY if on_query else 0)
                length, width = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95)
                if not days:
                    rng.random(3)  # keep the draw count per slot fixed
                    continue
                centre_s = s + 3.0 + rng.uniform(-0.4, 0.4)
                across = line + side * (w / 2 - PARKING_STRIP_M / 2)
                seed = _seed_of(rng)
                _add_car(b, axis, centre_s, across, length, width, rng.uniform(1.35, 1.6), seed, days)


def _add_car(
    b: PrimitiveBuilder,
    axis: int,
    s: float,
    across: float,
    length: float,
    width: float,
    height: float,
    seed: int,
    days: int,
) -> None:
    body_lo, body_hi = np.zeros(3), np.zeros(3)
    body_lo[axis], body_hi[axis] = s - length / 2, s + length / 2
    body_lo[1 - axis], body_hi[1 - axis] = across - width / 2, across + width / 2
    body_lo[2], body_hi[2] = 0.18, 0.95
    b.box(body_lo, body_hi, Material.CAR, seed, days)
    cab_lo, cab_hi = body_lo.copy(), body_hi.copy()
    cab_lo[axis], cab_hi[axis] = s - 0.32 * length, s + 0.22 * length
    cab_lo[1 - axis] += 0.08
    cab_hi[1 - axis] -= 0.08
    cab_lo[2], cab_hi[2] = 0.95, height
    b.box(cab_lo, cab_hi, Material.CAR_CABIN, seed, days)


def _route(rng, layout: TownLayout, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Random walk on the street grid (no U-turns, unvisited streets preferred), as a lane-centre polyline."""
    nx, ny = len(layout.street_x) - 1, len(layout.street_y) - 1
    node = np.array([int(rng.integers(0, nx + 1)), int(rng.integers(0, ny + 1))])
    moves = np.array([(1, 0), (-1, 0), (0, 1), (0, -1)])
    pitch_x = np.diff(layout.street_x).mean() if nx else 1.0
    visited: set[tuple[tuple[int, int], ...]] = set()

    def edge_of(a: np.ndarray, c: np.ndarray) -> tuple[tuple[int, int], ...]:
        return tuple(sorted([(int(a[0]), int(a[1])), (int(c[0]), int(c[1]))]))

    heading: np.ndarray | None = None
    nodes, dirs = [node.copy()], []
    travelled = 0.0
    while travelled < length_m + 2 * pitch_x:
        options, weights = [], []
        for m in moves:
            nxt = node + m
            if not (0 <= nxt[0] <= nx and 0 <= nxt[1] <= ny):
                continue
            if heading is not None and np.all(m == -heading):
                continue
            options.append(m)
            weights.append(1.0 if edge_of(node, nxt) in visited else 6.0)
        if not options:  # a 1-block-wide grid end: turn around
            assert heading is not None  # the first move always has options
            options, weights = [-heading], [1.0]
        m = options[int(rng.choice(len(options), p=np.asarray(weights) / np.sum(weights)))]
        nxt = node + m
        visited.add(edge_of(node, nxt))
        a = np.array([layout.street_x[node[0]], layout.street_y[node[1]]])
        c = np.array([layout.street_x[nxt[0]], layout.street_y[nxt[1]]])
        travelled += float(np.linalg.norm(c - a))
        heading = m
        nodes.append(nxt.copy())
        dirs.append(m.astype(np.float64))
        node = nxt
    points = _lane_polyline(layout, nodes, dirs)
    return _resample(points, ROUTE_STEP_M, length_m)


def _lane_polyline(layout: TownLayout, nodes, dirs) -> np.ndarray:
    def xy(n) -> np.ndarray:
        return np.array([layout.street_x[n[0]], layout.street_y[n[1]]])

    def right(u) -> np.ndarray:
        return np.array([u[1], -u[0]])

    pts = [xy(nodes[0]) + right(dirs[0]) * LANE_OFFSET_M]
    for k in range(1, len(dirs)):
        u1, u2 = dirs[k - 1], dirs[k]
        centre = xy(nodes[k])
        if np.allclose(u1, u2):
            continue
        if np.allclose(u1, -u2):  # U-turn (only on a one-street grid): loop around the node
            pts += [
                centre + right(u1) * LANE_OFFSET_M,
                centre + u1 * 3 * LANE_OFFSET_M,
                centre - right(u1) * LANE_OFFSET_M,
            ]
            continue
        corner = centre + right(u1) * LANE_OFFSET_M + right(u2) * LANE_OFFSET_M
        p0, p2 = corner - u1 * TURN_RADIUS_M, corner + u2 * TURN_RADIUS_M
        tt = np.linspace(0, 1, 12)[:, None]
        pts += list((1 - tt) ** 2 * p0 + 2 * tt * (1 - tt) * corner + tt**2 * p2)
    pts.append(xy(nodes[-1]) + right(dirs[-1]) * LANE_OFFSET_M)
    return np.asarray(pts)


def _resample(points: np.ndarray, step: float, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    points = points[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    s_new = np.arange(0.0, min(length_m, s[-1]) + 1e-9, step)
    return np.stack([np.interp(s_new, s, points[:, 0]), np.interp(s_new, s, points[:, 1])], axis=1), s_new


def generate_town(config: SyntheticTownConfig) -> Town:
    validate_config(config)
    rng = np.random.default_rng(config.seed)
    nx, ny, w = config.blocks_x, config.blocks_y, config.street_width_m
    pitch = config.block_size_m + w
    street_x = (np.arange(nx + 1) - nx / 2) * pitch
    street_y = (np.arange(ny + 1) - ny / 2) * pitch
    # Block edges, including one ring of outer blocks so that the outer streets have facades on both sides.
    edge_x = np.concatenate([[street_x[0] - pitch], street_x, [street_x[-1] + pitch]])
    edge_y = np.concatenate([[street_y[0] - pitch], street_y, [street_y[-1] + pitch]])
    layout = TownLayout(
        street_x=street_x,
        street_y=street_y,
        street_width=w,
        sidewalk_width=config.sidewalk_width_m,
        extent_lo=np.array([edge_x[0] + w / 2, edge_y[0] + w / 2]),
        extent_hi=np.array([edge_x[-1] - w / 2, edge_y[-1] - w / 2]),
        seed=_seed_of(rng),
    )
    b = PrimitiveBuilder()
    for i in range(len(edge_x) - 1):
        for j in range(len(edge_y) - 1):
            lo = np.array([edge_x[i] + w / 2, edge_y[j] + w / 2])
            hi = np.array([edge_x[i + 1] - w / 2, edge_y[j + 1] - w / 2])
            b.box((lo[0], lo[1], 0.0), (hi[0], hi[1], PLINTH_HEIGHT_M), Material.SIDEWALK, _seed_of(rng))
            if rng.random() < 0.15:
                _add_park(b, rng, config, lo, hi)
            else:
                _add_buildings(b, rng, config, lo, hi)
            _add_sidewalk_furniture(b, rng, config, lo, hi)
            if config.street_clutter > 0:  # its own draws: the rest of the town stays the same
                _add_street_clutter(b, np.random.default_rng([config.seed, 7, i, j]), config, lo, hi)
    _add_parked_cars(b, rng, config, layout)
    route_xy, route_s = _route(rng, layout, config.map_length_m)
    return Town(config=config, layout=layout, prims=b.build(), route_xy=route_xy, route_s=route_s)
