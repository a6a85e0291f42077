"""research/self_training.py: pseudo-labels are the answers' estimated poses, never the ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.geometry import make_pose, quaternion_xyzw
from app.io.kitti import KittiSequence
from research.self_training import accepted_views

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "kitti-odom04"


@pytest.mark.skipif(not (DATA / "calib.txt").exists(), reason=f"KITTI sample not present at {DATA}")
def test_accepted_answers_become_views_at_their_estimated_poses():
    sequence = KittiSequence(DATA)
    tilt = make_pose(
        np.array([[1.0, 0, 0], [0, np.cos(0.02), -np.sin(0.02)], [0, np.sin(0.02), np.cos(0.02)]]),
        np.zeros(3),
    )
    records = []
    for frame, status, shift in ((0, "localized", 0.4), (2, "not_localized", 0.0), (4, "localized", 5.0)):
        estimate = sequence.T_world_camera(frame, 2) @ tilt
        estimate[:3, 3] += [shift, 0.0, 0.0]
        record = {
            "frame": frame,
            "status": status,
            "inliers": 200 - 20 * frame,
            "t_err_m": shift if status == "localized" else None,
        }
        if status == "localized":
            record |= {
                "est_position": estimate[:3, 3].tolist(),
                "est_orientation_xyzw": quaternion_xyzw(estimate).tolist(),
            }
        records.append((record, estimate))
    answers = {"queries": [r for r, _ in records]}
    views, errors = accepted_views(answers, sequence, 2, max_error_m=0.0)
    assert [v.frame for v in views] == [0, 4] and errors == [0.4, 5.0]
    for view, (_, estimate) in zip(views, (records[0], records[2]), strict=True):
        np.testing.assert_allclose(view.T_map_camera, estimate, atol=1e-6)  # the estimate, not the truth
        assert not np.allclose(view.T_map_camera, sequence.T_world_camera(view.frame, 2), atol=1e-3)
        assert view.gray.dtype == np.uint8 and view.gray.shape == (view.camera.height, view.camera.width)
    kept, _ = accepted_views(answers, sequence, 2, max_error_m=3.0)  # the oracle filter drops the 5 m one
    assert [v.frame for v in kept] == [0]
    strong, _ = accepted_views(answers, sequence, 2, max_error_m=0.0, min_inliers=150)  # 200 and 120 inliers
    assert [v.frame for v in strong] == [0]
    truth, _ = accepted_views(answers, sequence, 2, max_error_m=0.0, true_poses=True)  # the control
    assert all(np.allclose(v.T_map_camera, sequence.T_world_camera(v.frame, 2)) for v in truth)
