"""``python -m research.evaluate DIR --refine render``: lidar-reloc evaluate with a research fine stage.

The same KITTI protocol and report as ``lidar-reloc evaluate`` (app.evaluation), with render-to-query and/or
dense NMI refinement (research/render_to_query.py) in place of the product's Relocalizer.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated

import typer

from app.evaluation import (
    EvaluationOptions,
    default_cache_dir,
    evaluate_kitti,
    format_table,
    method_config,
    write_report,
)
from app.features import get_backend
from research.config import RenderToQueryConfig
from research.render_to_query import REFINERS, make_relocalizer

RENDER_MODELS = ("bundled", "model")


def research_relocalizer(
    refine: str, render_model: str, heading_sweep: int | None, polish: bool, backend: str
):
    """The factory evaluate_kitti calls with (db, backend, localization config, retrieval config)."""
    if render_model not in RENDER_MODELS:
        raise typer.BadParameter(f"--render-model must be one of {RENDER_MODELS}")
    render_config = (
        RenderToQueryConfig()
        if heading_sweep is None
        else replace(RenderToQueryConfig(), heading_sweep=heading_sweep)
    )

    def factory(db, map_backend, localization, retrieval):
        render_matcher = get_backend(backend) if render_model == "bundled" else None
        return make_relocalizer(
            refine,
            db,
            map_backend,
            localization,
            retrieval,
            render_config=render_config,
            render_matcher=render_matcher,
            polish_matcher=get_backend(backend) if polish else None,
        )

    return factory


def main(
    directory: Annotated[Path, typer.Argument(help="KITTI-odometry-layout sequence directory.")],
    refine: Annotated[str, typer.Option(help=f"Final step after PnP: {', '.join(REFINERS)}.")] = "render",
    render_model: Annotated[
        str, typer.Option(help="The model that matches the renders: bundled or model (--model-dir's).")
    ] = "bundled",
    heading_sweep: Annotated[
        int | None,
        typer.Option(
            help="Headings of the NMI sweep for starts when the panorama stage fails (0: voted headings)."
        ),
    ] = None,
    polish: Annotated[
        bool,
        typer.Option("--polish", help="Polish the pose with render-to-query matched by the bundled model."),
    ] = False,
    map_frames: Annotated[str, typer.Option()] = "0:51:2",
    query_frames: Annotated[str, typer.Option()] = "1:51:2",
    prior_radius: Annotated[float | None, typer.Option("--prior-radius")] = None,
    model_dir: Annotated[str, typer.Option()] = "general",
    preset: Annotated[str, typer.Option()] = "default",
    set_: Annotated[list[str] | None, typer.Option("--set")] = None,
    json_out: Annotated[Path | None, typer.Option("--json")] = None,
) -> None:
    options = EvaluationOptions(
        map_frames=map_frames,
        query_frames=query_frames,
        prior_radius_m=prior_radius,
        model_dir=model_dir,
        preset=preset,
        overrides=tuple(set_ or ()),
        cache_dir=default_cache_dir(),
    )
    factory = research_relocalizer(
        refine, render_model, heading_sweep, polish, method_config(options).map.backend
    )
    report = evaluate_kitti(
        directory, options, log=lambda line: typer.echo(line, err=True), make_relocalizer=factory
    )
    report["research"] = {
        "refine": refine,
        "render_model": render_model,
        "heading_sweep": heading_sweep,
        "polish": polish,
    }
    typer.echo(format_table(report))
    if json_out is not None:
        write_report(report, json_out)


if __name__ == "__main__":
    typer.run(main)
