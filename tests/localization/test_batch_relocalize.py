"""`lidar-reloc relocalize` against a map database on disk: renders of the street at known poses, one
corrupt file; the TUM trajectory holds the localized poses (checked against the truth), the JSON lines log
one answer or error per image, in order."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from pose_scenes import street_database
from typer.testing import CliRunner

from app.cli import app
from app.geometry import make_pose, pose_error, pose_from_quaternion
from app.io.types import PinholeCamera
from app.localization.views import level_camera_pose

CAMERA = PinholeCamera(800, 300, 450.0, 450.0, 399.5, 149.5)
CAMERA_JSON = json.dumps({"width": 800, "height": 300, "fx": 450.0, "fy": 450.0, "cx": 399.5, "cy": 149.5})
POSES = [([1.0, 0.5, 1.6], (1.0, 0.1, 0.0)), ([2.0, 0.3, 1.6], (1.0, 0.0, 0.0))]


@pytest.fixture(scope="module")
def street(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    db = street_database(root / "db")
    images, truths = [], []
    for k, (position, heading) in enumerate(POSES):
        T = level_camera_pose(make_pose(np.eye(3), position), np.asarray(heading, np.float64))
        path = root / f"{10 + k:06d}.png"
        cv2.imwrite(str(path), db.projector().render_perspective(T, CAMERA).image)
        images.append(path)
        truths.append(T)
    corrupt = root / "000012.png"
    corrupt.write_bytes(b"\x89PNG not really")
    return root, images, truths, corrupt


def test_batch_writes_a_tum_trajectory_and_one_log_line_per_image(street, tmp_path):
    root, images, truths, corrupt = street
    out = tmp_path / "out" / "poses.tum"
    result = CliRunner().invoke(
        app,
        [
            "relocalize",
            str(root / "db"),
            *map(str, [*images, corrupt]),
            "--camera",
            CAMERA_JSON,
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 1, result.output  # the corrupt image is an error, the others are answered
    assert "2 of 3 localized (1 errors)" in result.output
    rows = [line.split() for line in out.read_text().splitlines()]
    assert [float(r[0]) for r in rows] == [10.0, 11.0]  # timestamps from the numeric file names
    for row, truth in zip(rows, truths, strict=True):
        values = np.array(row[1:], np.float64)
        dt, dr = pose_error(pose_from_quaternion(values[:3], values[3:]), truth)
        assert dt < 0.1 and dr < 0.5, (dt, dr)
    log = [json.loads(line) for line in out.with_suffix(".jsonl").read_text().splitlines()]
    assert [entry["image"] for entry in log] == [str(p) for p in [*images, corrupt]]
    assert [entry.get("status") for entry in log] == ["localized", "localized", None]
    assert "corrupt" in log[2]["error"] and log[0]["mode"] == "global" and log[0]["inliers"] >= 50


def test_batch_tracks_between_consecutive_images(street, tmp_path):
    root, images, truths, _ = street
    out = tmp_path / "tracked.tum"
    result = CliRunner().invoke(
        app,
        [
            "relocalize",
            str(root / "db"),
            *map(str, images),
            "--camera",
            CAMERA_JSON,
            "--out",
            str(out),
            "--track",
        ],
    )
    assert result.exit_code == 0, result.output
    log = [json.loads(line) for line in out.with_suffix(".jsonl").read_text().splitlines()]
    assert [entry["mode"] for entry in log] == ["global", "tracking"]
    assert all(entry["status"] == "localized" for entry in log)
    T = np.asarray(log[1]["pose"]["T_map_camera"])
    assert pose_error(T, truths[1])[0] < 0.1


def test_batch_refuses_what_is_not_a_map_or_a_camera(street, tmp_path):
    root, images, _, _ = street
    not_a_map = CliRunner().invoke(
        app, ["relocalize", str(tmp_path), str(images[0]), "--camera", CAMERA_JSON]
    )
    assert not_a_map.exit_code == 2 and "not a map database" in not_a_map.output
    bad_camera = CliRunner().invoke(
        app, ["relocalize", str(root / "db"), str(images[0]), "--camera", '{"width": 800}']
    )
    assert bad_camera.exit_code == 2 and "--camera" in bad_camera.output
    bad_url = CliRunner().invoke(
        app, ["relocalize", "http://127.0.0.1:9/maps", str(images[0]), "--camera", CAMERA_JSON]
    )
    assert bad_url.exit_code == 2 and "map URL" in bad_url.output
