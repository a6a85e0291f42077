"""Town layout: determinism, streets, a route that loops and revisits, config validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import tiny_config

from app.synthetic import SyntheticConfigError, generate_town
from app.synthetic.town import LANE_OFFSET_M, PARKING_STRIP_M
from app.synthetic.world import DAY_MAP, DAY_QUERY, Material


def test_town_is_a_pure_function_of_its_seed():
    a, b = generate_town(tiny_config()), generate_town(tiny_config())
    for field in ("box_lo", "box_hi", "cyl_xy", "ell_center", "material", "seed", "days"):
        np.testing.assert_array_equal(getattr(a.prims, field), getattr(b.prims, field))
    np.testing.assert_array_equal(a.route_xy, b.route_xy)
    c = generate_town(tiny_config(seed=9))
    assert a.prims.n_boxes != c.prims.n_boxes or not np.array_equal(a.prims.box_hi, c.prims.box_hi)


def test_route_follows_the_right_hand_lane_and_has_the_requested_length():
    town = generate_town(tiny_config(blocks_x=2, blocks_y=2, map_length_m=500.0))
    assert town.route_length_m == pytest.approx(500.0)
    xy = town.route_xy
    to_axis = np.minimum(
        np.abs(xy[:, 0:1] - town.layout.street_x).min(axis=1),
        np.abs(xy[:, 1:2] - town.layout.street_y).min(axis=1),
    )
    driving_half = town.layout.street_width / 2 - PARKING_STRIP_M
    assert np.all(to_axis <= driving_half)  # on the road, never in the parking strip or on a sidewalk
    assert np.mean(np.abs(to_axis - LANE_OFFSET_M) < 1e-6) > 0.8  # the lane centre, except in the turns
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert steps.max() < 0.06  # continuous
    # Loops and revisits: some 5 m cell of the route is passed again after at least 100 m of driving.
    cells = np.floor(xy / 5.0).astype(np.int64)
    key = cells[:, 0] * 100003 + cells[:, 1]
    first = {}
    revisit = False
    for k, s in zip(key, town.route_s, strict=True):
        if k in first and s - first[k] > 100.0:
            revisit = True
            break
        first.setdefault(k, s)
    assert revisit


def test_nothing_stands_in_the_driving_lane():
    town = generate_town(tiny_config(blocks_x=2, blocks_y=2, map_length_m=300.0))
    p = town.prims
    pts = np.column_stack([town.route_xy[::10], np.full(len(town.route_xy[::10]), 1.0)])
    inside = np.all((pts[:, None] >= p.box_lo[None] - 0.3) & (pts[:, None] <= p.box_hi[None] + 0.3), axis=2)
    assert not inside.any()
    d = np.linalg.norm(pts[:, None, :2] - p.cyl_xy[None], axis=2) - p.cyl_radius
    assert d.min() > 0.5


def test_street_clutter_adds_sidewalk_objects_out_of_the_lane_and_leaves_the_rest_of_the_town():
    config = tiny_config(blocks_x=2, blocks_y=2, map_length_m=300.0)
    plain, cluttered = generate_town(config), generate_town(dataclasses.replace(config, street_clutter=1.0))
    a, b = plain.prims, cluttered.prims
    assert b.n_boxes > a.n_boxes + 10 and b.n_cylinders > a.n_cylinders + 20
    # The plain town's primitives are all still there, and the route is the same.
    boxes = {tuple(lo) + tuple(hi) for lo, hi in zip(b.box_lo, b.box_hi, strict=True)}
    assert all(tuple(lo) + tuple(hi) in boxes for lo, hi in zip(a.box_lo, a.box_hi, strict=True))
    cylinders = {tuple(xy) for xy in b.cyl_xy}
    assert all(tuple(xy) in cylinders for xy in a.cyl_xy)
    np.testing.assert_array_equal(plain.route_xy, cluttered.route_xy)
    # Nothing new stands in the driving lane, and it all stands on sidewalks (no taller than a kiosk).
    pts = np.column_stack([cluttered.route_xy[::10], np.full(len(cluttered.route_xy[::10]), 1.0)])
    inside = np.all((pts[:, None] >= b.box_lo[None] - 0.3) & (pts[:, None] <= b.box_hi[None] + 0.3), axis=2)
    assert not inside.any()
    d = np.linalg.norm(pts[:, None, :2] - b.cyl_xy[None], axis=2) - b.cyl_radius
    assert d.min() > 0.5
    new_cylinders = np.array([xy for xy in b.cyl_xy if tuple(xy) not in {tuple(c) for c in a.cyl_xy}])
    to_axis = np.minimum(
        np.abs(new_cylinders[:, 0:1] - plain.layout.street_x).min(axis=1),
        np.abs(new_cylinders[:, 1:2] - plain.layout.street_y).min(axis=1),
    )
    assert to_axis.min() >= config.street_width_m / 2  # beyond the kerb
    assert generate_town(dataclasses.replace(config, street_clutter=1.0)).prims.n_boxes == b.n_boxes


def test_some_parked_cars_change_between_the_days():
    town = generate_town(tiny_config(blocks_x=2, blocks_y=2, appearance_change=1.0))
    cars = town.prims.material == int(Material.CAR)
    days = town.prims.days[cars]
    assert np.any(days == DAY_MAP) and np.any(days == DAY_QUERY) and np.any(days == DAY_MAP | DAY_QUERY)
    still = generate_town(tiny_config(blocks_x=2, blocks_y=2, appearance_change=0.0))
    assert np.all(still.prims.days[still.prims.material == int(Material.CAR)] == DAY_MAP | DAY_QUERY)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("blocks_x", 0),
        ("street_width_m", 5.0),
        ("appearance_change", 2.0),
        ("lidar_keep_fraction", 0.0),
        ("lidar_response_jitter", -0.1),
        ("street_clutter", 1.5),
    ],
)
def test_bad_config_values_are_named(field, value):
    with pytest.raises(SyntheticConfigError, match=field):
        generate_town(tiny_config(**{field: value}))
