"""Command-line entry point: ``lidar-reloc``. Each stage registers its commands here."""

from __future__ import annotations

from typing import Annotated

import typer

from app.api.commands import register as _register_service
from app.batch import register as _register_batch
from app.calibration import register as _register_calibration
from app.evaluation import register as _register_evaluation
from app.features.adapt.cli import register as _register_train_features
from app.features.export.cli import models_app
from app.projection.cli import register as _register_projection
from app.synthetic.demo import register as _register_demo

app = typer.Typer(no_args_is_help=True, add_completion=False, help="Camera relocalization in LiDAR maps.")


def package_version() -> str:
    from importlib.metadata import version

    return version("lidar-reloc")


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"lidar-reloc {package_version()}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            help="Print the version and exit.",
            is_eager=True,
            callback=_print_version,
            metavar="",
        ),
    ] = False,
) -> None:
    """Camera relocalization in LiDAR maps."""


# Registration order is the order of the commands in --help.
app.add_typer(models_app, name="models")
_register_service(app)
_register_evaluation(app)
_register_demo(app)
_register_projection(app)
_register_train_features(app)
_register_calibration(app)
_register_batch(app)


def cli_command():
    """The click command of ``app``; empty metavars keep typer's rich help from printing "<bool>"."""
    import typer.main

    root = typer.main.get_command(app)

    def blank_help_metavar(command, parent) -> None:
        context = command.make_context(
            command.name or "lidar-reloc", [], parent=parent, resilient_parsing=True
        )
        option = command.get_help_option(context)
        if option is not None:
            option.metavar = ""
        for child in getattr(command, "commands", {}).values():
            blank_help_metavar(child, context)

    blank_help_metavar(root, None)
    return root


def main() -> None:
    cli_command()()


if __name__ == "__main__":
    main()
