"""A tiny town (one block inside a ring of outer blocks) that generates, scans and renders in seconds."""

from __future__ import annotations

import dataclasses

import pytest

from app.config import SyntheticTownConfig
from app.synthetic import generate_town


def tiny_config(**overrides) -> SyntheticTownConfig:
    base = SyntheticTownConfig(
        seed=1,
        blocks_x=1,
        blocks_y=1,
        block_size_m=40.0,
        map_length_m=60.0,
        lidar_beams=16,
        lidar_azimuth_steps=256,
        camera_width=240,
        camera_height=80,
        camera_fx=140.0,
        camera_fy=140.0,
        camera_cx=119.5,
        camera_cy=39.5,
        query_count=2,
        map_voxel_m=0.05,
    )
    return dataclasses.replace(base, **overrides)


@pytest.fixture(scope="session")
def tiny_town():
    return generate_town(tiny_config())
