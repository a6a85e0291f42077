"""``lidar-reloc relocalize``: images against a local map database or a service map URL, one answer type."""

from __future__ import annotations

import json
import os
import re
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from app.api.models import CameraIn, PriorIn, RelocalizeResponse, Thresholds
from app.client import LidarRelocClient
from app.errors import ImageError, MapDatabaseError
from app.localization.pipeline import Relocalizer
from app.mapdb import MapDatabase

Answerer = Callable[[Path, PriorIn | None], RelocalizeResponse]
_MAP_URL = re.compile(r"^(?P<base>https?://[^/]+(?:/.*?)?)/v1/maps/(?P<map_id>[^/]+)/?$")


@dataclass(frozen=True)
class BatchSummary:
    n_images: int
    n_localized: int
    n_errors: int  # images that could not be relocalized at all (unreadable, wrong size, service error)


def tum_timestamp(path: Path, index: int) -> float:
    """The image's file stem when it is a number (000021.png -> 21.0), else its index."""
    try:
        return float(path.stem)
    except ValueError:
        return float(index)


def tum_line(timestamp: float, answer: RelocalizeResponse) -> str:
    """``timestamp tx ty tz qx qy qz qw`` of a localized answer (TUM trajectory format)."""
    assert answer.pose is not None, "tum_line needs a localized answer"
    values = [*answer.pose.position, *answer.pose.orientation_xyzw]
    return f"{timestamp:.6f} " + " ".join(f"{v:.9g}" for v in values)


def local_answerer(map_dir: Path, camera: CameraIn) -> Answerer:
    """Relocalize against a map database on disk with the map's own feature model and default settings."""
    import cv2

    root = map_dir / "db" if (map_dir / "db" / "manifest.json").is_file() else map_dir
    relocalizer = Relocalizer(MapDatabase.load(root))
    pinhole = camera.to_camera()
    map_id = map_dir.name if root != map_dir else root.name

    def answer(path: Path, prior: PriorIn | None) -> RelocalizeResponse:
        image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ImageError("the file is corrupt or not an image", source=str(path))
        if image.ndim == 3 and image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
        result = relocalizer.relocalize(image, pinhole, None if prior is None else prior.to_prior())
        return RelocalizeResponse.from_result(
            map_id, result, {}, Thresholds.of(relocalizer.config, relocalizer.gate)
        )

    return answer


def service_answerer(url: str, api_key: str | None, camera: CameraIn) -> tuple[Answerer, Callable[[], None]]:
    """Relocalize through a running service's map URL; returns (answer, close)."""
    match = _MAP_URL.match(url)
    if match is None:
        raise typer.BadParameter(
            f"{url!r} is not a map URL (http://host:port/v1/maps/<map_id>)", param_hint="MAP"
        )
    client = LidarRelocClient(match["base"], api_key)

    def answer(path: Path, prior: PriorIn | None) -> RelocalizeResponse:
        return client.relocalize(match["map_id"], path, camera, prior)

    return answer, client.close


def relocalize_images(
    answer: Answerer,
    images: list[Path],
    prior: PriorIn | None,
    tum_path: Path,
    log_path: Path,
    track: bool = False,
    progress: Callable[[Iterator[Path]], Iterator[Path]] = iter,
) -> BatchSummary:
    """Localized poses to ``tum_path``, one JSON line per image to ``log_path``; ``track``: each next image
    is tracked from the last localized pose (3 m / 15 deg), back to ``prior`` when lost."""
    localized = errors = 0
    last_pose: np.ndarray | None = None
    tum_path.parent.mkdir(parents=True, exist_ok=True)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with tum_path.open("w") as tum, log_path.open("w") as log:
        for index, path in enumerate(progress(iter(images))):
            timestamp = tum_timestamp(path, index)
            record: dict = {"image": str(path), "timestamp": timestamp}
            try:
                result = None
                if track and last_pose is not None:
                    guess = PriorIn(radius_m=3.0, heading_tolerance_deg=15.0, pose=last_pose.tolist())
                    result = answer(path, guess)
                if result is None or result.status != "localized":
                    result = answer(path, prior)
            except Exception as exc:  # noqa: BLE001 - one bad image must not stop the batch; it is logged
                errors += 1
                last_pose = None
                record["error"] = f"{type(exc).__name__}: {exc}"
            else:
                record.update(result.model_dump(mode="json"))
                last_pose = result.T_map_camera()
                if result.status == "localized":
                    localized += 1
                    tum.write(tum_line(timestamp, result) + "\n")
            log.write(json.dumps(record) + "\n")
    return BatchSummary(len(images), localized, errors)


def _nothing() -> None:
    return None


def _read_json_model(value: str, model, what: str):
    text = Path(value).read_text() if not value.lstrip().startswith("{") and Path(value).is_file() else value
    try:
        return model.model_validate_json(text)
    except ValueError as exc:
        raise typer.BadParameter(f"{what}: {exc}") from None


def relocalize_command(
    map_source: Annotated[
        str,
        typer.Argument(
            metavar="MAP", help="Map database folder, or a service map URL http://host:port/v1/maps/<map_id>."
        ),
    ],
    images: Annotated[
        list[Path],
        typer.Argument(help="Query images (PNG/JPEG), answered in this order.", exists=True, dir_okay=False),
    ],
    camera: Annotated[
        str,
        typer.Option(
            help="Camera intrinsics: JSON or a JSON file (width, height, fx, fy, cx, cy, distortion)."
        ),
    ],
    out: Annotated[Path, typer.Option(help="TUM trajectory of the localized images.")] = Path("poses.tum"),
    log: Annotated[
        Path | None,
        typer.Option(help="JSON lines, one answer per image (default: --out with suffix .jsonl)."),
    ] = None,
    prior: Annotated[
        str | None,
        typer.Option(
            help="Prior for every image: JSON or a JSON file (position, "
            "radius_m, heading_deg, heading_tolerance_deg)."
        ),
    ] = None,
    track: Annotated[
        bool,
        typer.Option(
            "--track",
            metavar="",
            help="Track between consecutive images (the "
            "last answer as a 3 m / 15 deg pose guess; --prior when lost).",
        ),
    ] = False,
    api_key: Annotated[
        str | None, typer.Option(help="Robot key of the service (default LIDAR_RELOC_API_KEY).")
    ] = None,
) -> None:
    """Relocalize images against a map, locally or through a service: a TUM trajectory and a JSON log."""
    camera_in = _read_json_model(camera, CameraIn, "--camera")
    prior_in = None if prior is None else _read_json_model(prior, PriorIn, "--prior")
    log = log or out.with_suffix(".jsonl")
    close: Callable[[], None] = _nothing
    if map_source.startswith(("http://", "https://")):
        answer, close = service_answerer(
            map_source, api_key or os.environ.get("LIDAR_RELOC_API_KEY"), camera_in
        )
    else:
        try:
            answer = local_answerer(Path(map_source), camera_in)
        except MapDatabaseError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from exc
    try:
        with typer.progressbar(length=len(images), label="relocalizing", file=sys.stderr) as bar:

            def advance(paths: Iterator[Path]) -> Iterator[Path]:
                for path in paths:
                    yield path
                    bar.update(1)

            summary = relocalize_images(answer, images, prior_in, out, log, track, advance)
    finally:
        close()
    typer.echo(
        f"{summary.n_localized} of {summary.n_images} localized ({summary.n_errors} errors): {out}, {log}"
    )
    if summary.n_errors:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("relocalize")(relocalize_command)
