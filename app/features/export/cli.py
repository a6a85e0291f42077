"""The ``models`` command group of the CLI (registered on app.cli.app)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from app.errors import LidarRelocError
from app.features import GENERAL_MODEL_DIR
from app.features.export import export_backend
from app.features.general import package_general_model

models_app = typer.Typer(no_args_is_help=True, add_completion=False, help="Feature model files (ONNX).")


@models_app.command("export")
def export_command(
    backend: Annotated[
        str, typer.Argument(help="xfeat (XFeat + LighterGlue) or aliked (ALIKED-n16 + LightGlue)")
    ] = "xfeat",
    out: Annotated[
        Path | None, typer.Option("--out", help="Output folder (default: the package's app/features/models)")
    ] = None,
    check: Annotated[
        bool, typer.Option("--check", help="Only check the existing files against PyTorch", metavar="")
    ] = False,
) -> None:
    """Export the backend's ONNX files from the weights in the scm-* wheels and check them against PyTorch."""
    try:
        report = export_backend(backend, out, check_only=check, log=typer.echo)
    except LidarRelocError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    except ImportError as exc:
        typer.echo(f"error: {exc}; install the export extra (see app/features/export/__init__.py)", err=True)
        raise typer.Exit(1) from exc
    typer.echo("parity passed" if report.get("passed") else "parity FAILED")


@models_app.command("package-general")
def package_general_command(
    source: Annotated[Path, typer.Argument(help="A train-features folder trained on generated towns only.")],
    out: Annotated[
        Path | None, typer.Option("--out", help="Default: the package's app/features/models/general")
    ] = None,
) -> None:
    """Make a synthetic-only train-features folder the package's general model (refusing KITTI-trained)."""
    try:
        manifest = package_general_model(source, out or GENERAL_MODEL_DIR)
    except LidarRelocError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(
        f"packaged {source} -> {out or GENERAL_MODEL_DIR} ({manifest['files']['xfeat.onnx']['sha256'][:12]})"
    )
