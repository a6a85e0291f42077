"""The lidar-reloc command itself: --version, and bool options shown as flags in --help."""

from __future__ import annotations

import tomllib
from importlib.metadata import version
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from app.cli import app as cli

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def test_version_prints_the_package_version():
    result = CliRunner().invoke(cli, ["--version"])
    assert result.exit_code == 0, result.output
    assert result.output == f"lidar-reloc {version('lidar-reloc')}\n"
    assert version("lidar-reloc") == tomllib.loads(PYPROJECT.read_text())["project"]["version"]


def _help_lines(*args: str) -> list[str]:
    result = CliRunner().invoke(cli, [*args, "--help"], env={"COLUMNS": "220"})
    assert result.exit_code == 0, result.output
    return result.output.splitlines()


def _row(lines: list[str], option: str) -> str:
    rows = [line for line in lines if line.lstrip("│ ").startswith(f"{option} ")]  # the option's own row
    assert len(rows) == 1, (option, rows)
    return rows[0]


@pytest.mark.parametrize("command", ["evaluate", "serve", "openapi"])
def test_bool_options_show_as_flags_in_help(command):
    click_command = typer.main.get_command(cli).commands[command]
    flags = [p for p in click_command.params if getattr(p, "is_flag", False) and p.name != "help"]
    assert flags, command
    lines = _help_lines(command)
    for flag in flags:
        assert "<bool>" not in _row(lines, flag.opts[0]), flag.opts[0]
    valued = [p for p in click_command.params if p.param_type_name == "option" and not p.is_flag]
    for option in valued:  # options that take a value still show its type
        assert "<" in _row(lines, option.opts[0]), option.opts[0]


def test_evaluate_flags_still_take_no_value(tmp_path):
    click_command = typer.main.get_command(cli).commands["evaluate"]
    context = click_command.make_context(
        "evaluate",
        [str(tmp_path), "--retrieval-only", "--deskew", "--camera", "3", "--set", "projection.hec=false"],
    )
    assert context.params["retrieval_only"] is True and context.params["deskew"] is True
    assert context.params["camera"] == 3 and context.params["track"] is False
    assert context.params["set_"] == ["projection.hec=false"] and context.params["preset"] == "default"


def _all_commands(command, path=()):
    yield path, command
    for name, child in getattr(command, "commands", {}).items():
        yield from _all_commands(child, (*path, name))


def test_no_help_shows_a_flag_as_taking_a_value(capsys, monkeypatch):
    """Through the entry point's command (app.cli.cli_command): no --help of any command or group shows
    "<bool>", typer's built-in --help included."""
    from app.cli import cli_command

    monkeypatch.setenv("COLUMNS", "220")
    root = cli_command()
    paths = [path for path, _ in _all_commands(root)]
    assert len(paths) >= 10 and ("relocalize",) in paths and ("models", "package-general") in paths
    for path in paths:
        with pytest.raises(SystemExit) as done:
            root.main([*path, "--help"], prog_name="lidar-reloc")
        assert done.value.code == 0
        shown = capsys.readouterr().out
        assert "--help" in shown and "<bool>" not in shown, (
            path,
            [line for line in shown.splitlines() if "<bool>" in line],
        )
