"""PoseLib vs OpenCV USAC on constructed 2D-3D scenes with noise and outliers (known pose).

python3 tests/benchmarks/bench_pnp.py [--trials 40]
Prints one table row per (solver, noise, outlier fraction, n) and a JSON object on the last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "localization"))
from pose_scenes import make_scene

from app.config import LocalizationConfig
from app.geometry import pose_error
from app.localization.pnp import SOLVERS, estimate_pose


def run(trials: int) -> dict:
    rows = []
    for n in (60, 300):
        for noise_px in (1.0, 3.0):
            for outlier_frac in (0.4, 0.8, 0.9):
                for solver in SOLVERS:
                    config = LocalizationConfig(solver=solver)
                    dts, drs, ms, found = [], [], [], 0
                    for seed in range(trials):
                        scene = make_scene(
                            n=n, noise_px=noise_px, outlier_frac=outlier_frac, seed=1000 + seed
                        )
                        start = time.perf_counter()
                        result = estimate_pose(scene.points_2d, scene.points_3d, scene.camera, config)
                        ms.append((time.perf_counter() - start) * 1e3)
                        if result.success:
                            dt, dr = pose_error(result.T_map_camera, scene.T_map_camera)
                        else:
                            dt, dr = np.inf, np.inf
                        found += bool(dt < 1.0 and dr < 3.0)
                        dts.append(dt)
                        drs.append(dr)
                    row = {
                        "solver": solver,
                        "n": n,
                        "noise_px": noise_px,
                        "outlier_frac": outlier_frac,
                        "median_dt_m": float(np.median(dts)),
                        "median_dr_deg": float(np.median(drs)),
                        "success_1m_3deg": found / trials,
                        "median_ms": float(np.median(ms)),
                    }
                    rows.append(row)
                    print(
                        f"{solver:16s} n={n:4d} noise={noise_px:.1f}px outliers={outlier_frac:.0%}  "
                        f"median {row['median_dt_m'] * 100:7.2f} cm {row['median_dr_deg']:6.3f} deg  "
                        f"ok(1m/3deg) {row['success_1m_3deg']:.2f}  {row['median_ms']:6.1f} ms"
                    )
    return {"trials": trials, "rows": rows}


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=40)
    print(json.dumps(run(parser.parse_args().trials)))
