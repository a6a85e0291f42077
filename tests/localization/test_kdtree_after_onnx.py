"""Regression: building the map's KD-tree after an onnxruntime session exists must not crash.

ORT sessions flush denormals on the creating thread; scipy's balanced cKDTree build then overflowed the
stack on a cloud with duplicate points (SIGSEGV in the service and the test run). Run in a child process so
that a crash fails this test instead of killing the whole test run.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

_SCRIPT = """
import sys
import numpy as np
sys.path.insert(0, HERE)
from pose_scenes import street_cloud
from app.features import get_backend
from app.projection.panorama import MapProjector

get_backend("xfeat").extract(np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8), 512)
cloud = street_cloud(length_m=40.0, half_width_m=6.0)  # the test street: has duplicate points
tree = MapProjector(cloud).point_tree
distance, index = tree.query(cloud.xyz[1234])
print(f"{distance:.6f} {index}")
"""


def test_kdtree_builds_after_an_onnxruntime_session():
    script = _SCRIPT.replace("HERE", repr(str(Path(__file__).parent)))
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, check=False
    )
    assert done.returncode == 0, f"child exited {done.returncode}: {done.stderr[-1500:]}"
    distance, _ = done.stdout.split()
    assert float(distance) < 1e-9  # the query is a point of the cloud
