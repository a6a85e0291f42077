"""``lidar-reloc train-features``: per-map adaptation of XFeat's descriptors (registered on app.cli.app)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from app.config import AdaptationConfig
from app.errors import LidarRelocError


def train_features_command(
    directory: Annotated[Path, typer.Argument(help="KITTI-odometry-layout sequence directory (the mapping run).")],
    out: Annotated[Path, typer.Option("--out", help="Output model folder (xfeat.onnx + LighterGlue + manifest).")],
    frames: Annotated[str, typer.Option(help="Mapping frames (start:stop:step): their scans build the map, their "
                                             "camera images are the training images. Never the query images.")
                      ] = "0:51:2",
    camera: Annotated[int, typer.Option(help="Camera index k of image_k/ and P_k.")] = 2,
    iterations: Annotated[int | None, typer.Option(help="Training iterations (one crop pair each).")] = None,
    branch: Annotated[str | None, typer.Option(help="Trainable descriptor path: block3 or fusion.")] = None,
    learning_rate: Annotated[float | None, typer.Option(help="Adam learning rate.")] = None,
    keep_weight: Annotated[float | None, typer.Option(help="Weight of the stay-near-the-bundled-descriptors "
                                                           "term.")] = None,
    scales: Annotated[str | None, typer.Option(help="Comma-separated pair scales, e.g. 0.5,0.7,1.0.")] = None,
    max_shift: Annotated[float | None, typer.Option(help="Largest camera-crop shift from the render crop, as a "
                                                         "fraction of the crop size (0: aligned crops).")] = None,
    threads: Annotated[int | None, typer.Option(help="torch threads (default 1).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of crops and samples.")] = None,
) -> None:
    """Fine-tune XFeat's descriptors on the mapping run's camera images against map renders at their poses
    and export the result as a model folder (use it with --model-dir)."""
    from app.io.kitti import parse_frames

    overrides = {"iterations": iterations, "branch": branch, "learning_rate": learning_rate,
                 "keep_weight": keep_weight, "threads": threads, "seed": seed, "max_shift_frac": max_shift}
    config = replace(AdaptationConfig(), **{k: v for k, v in overrides.items() if v is not None})
    try:
        if scales is not None:
            config = replace(config, scales=tuple(float(s) for s in scales.split(",")))
        from app.features.adapt.train import train_features

        report = train_features(directory, list(parse_frames(frames)), camera, out, config, log=typer.echo)
    except (LidarRelocError, ValueError, ImportError) as exc:  # ImportError: torch / the export extra missing
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(f"trained in {report['train_s']} s on {report['pairs']} pairs; model folder {out}")


def register(app: typer.Typer) -> None:
    """Add ``train-features`` to the typer app (torch is imported only when it runs)."""
    app.command("train-features")(train_features_command)
