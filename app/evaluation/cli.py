"""``lidar-reloc evaluate``: the typer command over evaluate_kitti.

Only the protocol has flags; method settings come as ``--preset`` and ``--set section.field=value``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from app.config import ConfigOverrideError, preset_names
from app.errors import LidarRelocError
from app.evaluation.report import format_table, write_report
from app.evaluation.runner import EvaluationOptions, default_cache_dir, evaluate_kitti


def _flag(name: str, help_text: str) -> typer.models.OptionInfo:
    # metavar "" keeps typer's rich help from showing "<bool>" for a flag that takes no value.
    return typer.Option(name, help=help_text, metavar="")


def evaluate_command(
    directory: Annotated[Path, typer.Argument(help="KITTI-odometry-layout sequence directory.")],
    map_frames: Annotated[
        str, typer.Option(help="Frames whose scans build the map (start:stop:step).")
    ] = "0:51:2",
    query_frames: Annotated[str, typer.Option(help="Frames whose images are the queries.")] = "1:51:2",
    camera: Annotated[int, typer.Option(help="Camera index k of image_k/ and P_k.")] = 2,
    deskew: Annotated[
        bool,
        _flag(
            "--deskew",
            "Motion-compensate the map's scans (KITTI raw drives; never for "
            "odometry releases, which are compensated).",
        ),
    ] = False,
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Write the report here (and the plot as .png).")
    ] = None,
    preset: Annotated[
        str,
        typer.Option(
            help=f"The method's settings: {', '.join(preset_names())} "
            "(app.config.PRESETS); --set goes on top."
        ),
    ] = "default",
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Override a setting: SECTION.FIELD=VALUE, any field of map, mapbuild, projection, "
            "retrieval, localization (repeatable; e.g. map.backend=sift, projection.hec=false, "
            "localization.two_stage=false).",
        ),
    ] = None,
    prior_radius: Annotated[
        float | None, typer.Option("--prior-radius", help="Prior: truth + offset within R m.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of the prior offsets.")] = 0,
    retrieval_only: Annotated[bool, _flag("--retrieval-only", "Recall@K only, no fine stage.")] = False,
    cache_dir: Annotated[
        Path | None, typer.Option(help="Cache of map clouds and databases (default ~/.cache/...).")
    ] = None,
    model_dir: Annotated[
        str,
        typer.Option(
            help="XFeat's model: general (trained on generated towns, the default of new maps), bundled (the "
            "package's XFeat), or a model folder (e.g. from train-features)."
        ),
    ] = "general",
    frames_per_query: Annotated[
        int,
        typer.Option(
            help="Multi-frame queries: each query also uses up to N-1 earlier query frames, relative poses "
            "from the ground truth with wheel-odometry noise (1 %, 0.5 deg per 10 m)."
        ),
    ] = 1,
    stream_frames: Annotated[
        bool,
        _flag(
            "--stream-frames",
            "With --frames-per-query: earlier frames keep the matches of their own query (a streaming "
            "client's cache, one frame's latency) instead of being matched again.",
        ),
    ] = False,
    track: Annotated[
        bool,
        _flag(
            "--track",
            "Tracking: after a localized answer, the next query's prior is that "
            "pose moved by the wheel odometry (3 m / 15 deg; no global "
            "retrieval); else the usual prior.",
        ),
    ] = False,
    track_without_odometry: Annotated[
        bool, _flag("--track-without-odometry", "--track with the last answer's pose itself as the guess.")
    ] = False,
    track_from_truth: Annotated[
        bool,
        _flag(
            "--track-from-truth",
            "--track starting from the first query's true "
            "pose (a track initialised from a right pose) "
            "instead of a global query.",
        ),
    ] = False,
    no_cache: Annotated[bool, _flag("--no-cache", "Build into a temporary directory.")] = False,
) -> None:
    """Relocalize a KITTI sequence's images in a map of its scans and report Recall@K, RR, errors."""
    options = EvaluationOptions(
        map_frames=map_frames,
        query_frames=query_frames,
        camera=camera,
        deskew=deskew,
        prior_radius_m=prior_radius,
        seed=seed,
        retrieval_only=retrieval_only,
        model_dir=model_dir,
        frames_per_query=frames_per_query,
        stream_frames=stream_frames,
        track=track or track_without_odometry or track_from_truth,
        track_odometry=not track_without_odometry,
        track_from_truth=track_from_truth,
        preset=preset,
        overrides=tuple(set_ or ()),
        cache_dir=None if no_cache else (cache_dir or default_cache_dir()),
    )
    try:
        report = evaluate_kitti(directory, options, log=lambda line: typer.echo(line, err=True))
    except (ConfigOverrideError, LidarRelocError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    typer.echo(format_table(report))
    if json_out is not None:
        json_path, png_path = write_report(report, json_out)
        typer.echo(f"wrote {json_path} and {png_path}")
    if options.cache_dir is not None:
        typer.echo(cache_line(Path(options.cache_dir)), err=True)


def cache_line(cache: Path) -> str:
    """Where evaluate's cache is and its size (delete it, or run with --no-cache, to reclaim it)."""
    size = sum(f.stat().st_size for f in cache.rglob("*") if f.is_file()) if cache.is_dir() else 0
    shown = f"{size / 2**30:.1f} GiB" if size >= 2**30 else f"{size / 2**20:.0f} MiB"
    return f"cache: {cache} holds {shown} of map clouds and databases (delete it to reclaim; --no-cache)"


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate_command)
