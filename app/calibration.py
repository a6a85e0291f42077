"""``lidar-reloc calibrate-gate``: fit a model's gate.json on its own right and wrong answers."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from app.evaluation import ERROR_GATE, EvaluationOptions, default_cache_dir, evaluate_kitti
from app.io.kitti import KittiSequence
from app.localization.gate import GATE_FILE, fit_gate

# Gate off: every pose that passes the other checks is an answer to label.
GATE_OFF = ("localization.min_inliers=4", "localization.min_inlier_ratio=0", "localization.gate=thresholds")
CONDITIONS = {
    "prior_10m": {"prior_radius_m": 10.0},
    "no_prior": {},
    "prior_30m_off": {"prior_radius_m": 10.0, "prior_offset_m": 30.0},
}


def collect_answers(streets: list[Path], model_dir: Path | None, log=print) -> list[dict]:
    """One row per localized answer with the gate off: evidence, condition, and whether it is right."""
    rows = []
    for street in streets:
        n = len(KittiSequence(street).frames)
        runs: list[tuple[str, Path, dict[str, Any]]] = [
            (name, street, dict(c)) for name, c in CONDITIONS.items()
        ]
        runs += [
            ("other_street", street, {"prior_radius_m": 10.0, "query_sequence": other})
            for other in streets
            if other != street
        ]
        for name, map_street, extra in runs:
            query_n = len(KittiSequence(extra["query_sequence"]).frames) if "query_sequence" in extra else n
            options = EvaluationOptions(
                map_frames=f"0:{n}:2",
                query_frames=f"1:{query_n}:2",
                model_dir=model_dir,
                cache_dir=default_cache_dir(),
                overrides=GATE_OFF,
                **extra,
            )
            report = evaluate_kitti(map_street, options, log=lambda _line: None)
            for q in report["queries"]:
                if q["status"] != "localized":
                    continue
                right = (
                    name != "other_street" and q["t_err_m"] < ERROR_GATE[0] and q["r_err_deg"] < ERROR_GATE[1]
                )
                rows.append(
                    {
                        "street": map_street.name,
                        "condition": name,
                        "frame": q["frame"],
                        "inliers": q["inliers"],
                        "inlier_ratio": q["inlier_ratio"],
                        "correspondences": q["n_correspondences"],
                        "right": bool(right),
                        "t_err_m": q["t_err_m"],
                        "r_err_deg": q["r_err_deg"],
                    }
                )
            log(f"{map_street.name} {name}: {sum(1 for r in rows if r['condition'] == name)} answers so far")
    return rows


def calibrate_gate_command(
    streets: Annotated[
        list[Path],
        typer.Argument(help="KITTI-layout sequences (maps from even frames, queries from odd ones)."),
    ],
    model_dir: Annotated[
        Path | None,
        typer.Option(help="Model folder to calibrate (default: the bundled XFeat; then --out is required)."),
    ] = None,
    out: Annotated[
        Path | None, typer.Option(help="Where to write the gate (default MODEL_DIR/gate.json).")
    ] = None,
    max_false_accept: Annotated[
        float, typer.Option(help="Largest share of wrong answers let through.")
    ] = 0.01,
    answers: Annotated[Path | None, typer.Option(help="Also write every labelled answer (JSON).")] = None,
) -> None:
    """Fit the acceptance gate of a model on its right and wrong answers; print the ROC summary."""
    target = out or (model_dir / GATE_FILE if model_dir is not None else None)
    if target is None:
        typer.echo("error: give --out for the bundled model (its package folder is read-only)", err=True)
        raise typer.Exit(2)
    rows = collect_answers(streets, model_dir, log=lambda line: typer.echo(line, err=True))
    right = np.array([r["right"] for r in rows], bool)
    gate = fit_gate(
        np.array([r["inliers"] for r in rows]),
        np.array([r["inlier_ratio"] for r in rows]),
        np.array([r["correspondences"] for r in rows]),
        right,
        max_false_accept,
        {
            "streets": [s.name for s in streets],
            "conditions": [*CONDITIONS, "other_street"],
            "model_dir": None if model_dir is None else str(model_dir),
        },
    )
    gate.save(target)
    if answers is not None:
        answers.write_text(json.dumps(rows, indent=1))
    summary = {k: v for k, v in dataclasses.asdict(gate).items() if k != "calibration"}
    summary.update({k: v for k, v in gate.calibration.items() if k != "roc"})
    typer.echo(json.dumps(summary))


def register(app: typer.Typer) -> None:
    app.command("calibrate-gate")(calibrate_gate_command)
