"""``lidar-reloc train-features``: XFeat's descriptors trained on camera/render pairs (on app.cli.app)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer

from app.config import AdaptationConfig
from app.errors import LidarRelocError
from app.io.kitti import parse_frames


def train_features_command(
    out: Annotated[
        Path, typer.Option("--out", help="Output model folder (xfeat.onnx + LighterGlue + manifest).")
    ],
    directories: Annotated[
        list[Path] | None,
        typer.Argument(
            help="KITTI-layout sequence directories (mapping runs); none with --synthetic-towns only."
        ),
    ] = None,
    frames: Annotated[
        list[str] | None,
        typer.Option(
            help="Mapping frames (start:stop:step), once for all sequences or once per sequence "
            "(default: the even frames): their scans build the map, their camera images are the training "
            "images. Never the query images."
        ),
    ] = None,
    camera: Annotated[int, typer.Option(help="Camera index k of image_k/ and P_k.")] = 2,
    deskew: Annotated[
        list[str] | None,
        typer.Option(
            help="Motion-compensate the scans of this sequence (its directory name; KITTI raw drives), "
            "repeatable."
        ),
    ] = None,
    synthetic_towns: Annotated[
        int, typer.Option(help="Also train on this many generated towns (seeds --synthetic-seed, +1, ...).")
    ] = 0,
    synthetic_seed: Annotated[int, typer.Option(help="First synthetic town seed.")] = 1000,
    views_per_town: Annotated[int, typer.Option(help="Camera views per synthetic town.")] = 24,
    synthetic_generator: Annotated[
        int,
        typer.Option(
            help="Town generator version: 1 (the general model's), 2 (HDL-64E-like speckle), "
            "3 (varied street layouts), 4 (each town's own NIR response per material) or 5 (junction "
            "clutter: bollards, bicycle stands, cabinets, traffic lights)."
        ),
    ] = 1,
    start_model: Annotated[
        Path | None,
        typer.Option(
            help="Start from this model folder's descriptors (e.g. the "
            "general model) instead of the bundled ones."
        ),
    ] = None,
    iterations: Annotated[int | None, typer.Option(help="Training iterations (one crop pair each).")] = None,
    branch: Annotated[str | None, typer.Option(help="Trainable descriptor path: block3 or fusion.")] = None,
    asymmetric: Annotated[
        bool,
        typer.Option(
            "--asymmetric",
            metavar="",  # a flag: no "<bool>" in the help
            help="Train a second branch copy for map images (exported as xfeat_map.onnx); without it the "
            "model has the start model's sides (one branch for both without a start model).",
        ),
    ] = False,
    learning_rate: Annotated[float | None, typer.Option(help="Adam learning rate.")] = None,
    keep_weight: Annotated[
        float | None, typer.Option(help="Weight of the stay-near-the-bundled-descriptors term.")
    ] = None,
    scales: Annotated[str | None, typer.Option(help="Comma-separated pair scales, e.g. 0.5,0.7,1.0.")] = None,
    max_shift: Annotated[
        float | None,
        typer.Option(
            help="Largest camera-crop shift from the render crop, as a "
            "fraction of the crop size (0: aligned crops)."
        ),
    ] = None,
    augment: Annotated[
        float | None,
        typer.Option(help="Photometric augmentation strength of the crop pairs, 0-1 (default 0: none)."),
    ] = None,
    threads: Annotated[int | None, typer.Option(help="torch threads (default 1).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of crops and samples.")] = None,
) -> None:
    """Fine-tune XFeat's descriptors on camera images against map renders at their poses (KITTI mapping runs
    and/or synthetic towns) and export the result as a model folder (use it with --model-dir)."""
    overrides: dict[str, Any] = {
        "iterations": iterations,
        "branch": branch,
        "asymmetric": True if asymmetric else None,
        "learning_rate": learning_rate,
        "keep_weight": keep_weight,
        "threads": threads,
        "seed": seed,
        "max_shift_frac": max_shift,
        "augment": augment,
    }
    config = replace(AdaptationConfig(), **{k: v for k, v in overrides.items() if v is not None})
    directories, frames, deskewed = directories or [], frames or [], set(deskew or [])
    try:
        if scales is not None:
            config = replace(config, scales=tuple(float(s) for s in scales.split(",")))
        if len(frames) not in (0, 1, len(directories)):
            raise LidarRelocError(
                f"{len(frames)} --frames for {len(directories)} sequences: give one for all "
                "or one per sequence",
                source="--frames",
            )
        unknown = deskewed - {d.name for d in directories}
        if unknown:
            raise LidarRelocError(
                f"--deskew names no given sequence: {', '.join(sorted(unknown))}", source="--deskew"
            )
        from app.features.adapt.train import KittiSource, train_features  # imports torch: only when training

        specs: list[str | None] = (
            [*frames] * len(directories) if len(frames) == 1 else [*frames] or [None] * len(directories)
        )
        sources = [
            KittiSource(d, None if f is None else tuple(parse_frames(f)), d.name in deskewed)
            for d, f in zip(directories, specs, strict=True)
        ]
        seeds = list(range(synthetic_seed, synthetic_seed + synthetic_towns))
        report = train_features(
            sources,
            camera,
            out,
            config,
            log=typer.echo,
            synthetic_seeds=seeds,
            views_per_town=views_per_town,
            start_model=start_model,
            generator_version=synthetic_generator,
        )
    except (LidarRelocError, ValueError, ImportError) as exc:  # ImportError: torch / the export extra missing
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(f"trained in {report['train_s']} s on {report['pairs']} pairs; model folder {out}")


def register(app: typer.Typer) -> None:
    app.command("train-features")(train_features_command)
