"""``lidar-reloc models export``: ONNX files from the wheels' weights, checked (docs/decisions.md)."""

from __future__ import annotations

from pathlib import Path

from app.features.runtime import MODELS_DIR


def export_backend(name: str, out_dir: Path | None = None, check_only: bool = False, log=print) -> dict:
    """Export (or with check_only, only check) the ONNX files of backend ``name``; the parity report."""
    from app.features.export import tool  # imports torch: only when the command runs

    return tool.run(name, Path(out_dir) if out_dir is not None else MODELS_DIR, check_only, log)
