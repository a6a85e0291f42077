"""Service commands of the ``lidar-reloc`` CLI: serve, db upgrade, ingest-kitti, openapi."""

from __future__ import annotations

import ipaddress
import json
import logging
from pathlib import Path
from typing import Annotated

import typer

DEFAULT_OPENAPI_PATH = Path(__file__).resolve().parents[2] / "openapi" / "openapi.json"

FLAG = ""  # metavar of bool flags: typer's rich help would show "<bool>" as if they took a value

DataDirOption = Annotated[
    Path | None, typer.Option(help="Data directory (default LIDAR_RELOC_DATA_DIR or ./data).")
]

db_app = typer.Typer(no_args_is_help=True, help="Service database (Alembic migrations).")


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def listen_error(host: str, port: int) -> str | None:
    """Why uvicorn could not listen on host:port (e.g. "address already in use"), or None.

    Binds every address as asyncio's create_server would, so a busy port is found before start-up work."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        return str(exc.strerror or exc).lower()
    for family, kind, proto, _name, address in dict.fromkeys(infos):
        try:
            with socket.socket(family, kind, proto) as sock:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                if family == socket.AF_INET6:
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
                sock.bind(address)
        except OSError as exc:
            reason = exc.strerror or str(exc)
            return reason[:1].lower() + reason[1:]
    return None


def serve(
    host: Annotated[
        str, typer.Option(help="Address to bind; anything but loopback needs API keys.")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="TCP port.")] = 8000,
    data_dir: DataDirOption = None,
    preload: Annotated[
        bool, typer.Option(help="Load the ready maps into memory at start-up.", metavar=FLAG)
    ] = False,
    log_level: Annotated[str, typer.Option(help="uvicorn log level.")] = "info",
    no_worker: Annotated[
        bool,
        typer.Option(
            "--no-worker",
            help="API only: map jobs go to the PostgreSQL job queue run by `lidar-reloc worker`; many such "
            "replicas may share one database and map store.",
            metavar=FLAG,
        ),
    ] = False,
) -> None:
    """Run the REST service (one process; N relocalizations in threads, ingest jobs in the background)."""
    import uvicorn

    from app.api.app import create_app
    from app.api.auth import KeyConfigError, KeyStore
    from app.settings import load_settings
    from app.storage.queue import is_postgresql

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = load_settings(data_dir=data_dir, **({"no_worker": True} if no_worker else {}))
    if settings.no_worker and not is_postgresql(settings.resolved_database_url):
        typer.echo(_NEEDS_POSTGRESQL.format(what="--no-worker"), err=True)
        raise typer.Exit(2)
    try:
        keys = KeyStore.from_config(settings.api_keys, settings.api_keys_file)
    except KeyConfigError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if not keys.enabled and not is_loopback(host):
        typer.echo(
            f"error: refusing to listen on {host} without API keys; set LIDAR_RELOC_API_KEYS "
            '("operator:<key>,robot:<key>") or LIDAR_RELOC_API_KEYS_FILE, or bind to 127.0.0.1',
            err=True,
        )
        raise typer.Exit(2)
    problem = listen_error(host, port)
    if problem is not None:
        where = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
        typer.echo(f"error: cannot listen on {where}: {problem}", err=True)
        raise typer.Exit(1)
    if not keys.enabled:
        logging.getLogger("lidar_reloc").warning(
            "no API keys configured: authentication is off; listening on %s only", host
        )
    from app.api.slow_clients import DeadlineH11Protocol

    protocol = DeadlineH11Protocol.with_timeouts(settings.header_timeout_s, settings.body_idle_timeout_s)
    uvicorn.run(
        create_app(settings, preload_maps=preload),
        host=host,
        port=port,
        log_level=log_level,
        workers=1,
        http=protocol,
    )


_NEEDS_POSTGRESQL = (
    "error: {what} needs LIDAR_RELOC_DATABASE_URL on PostgreSQL (postgresql+psycopg://...): "
    "the job queue lives in that database"
)


def worker(
    data_dir: DataDirOption = None,
    log_level: Annotated[str, typer.Option(help="Log level.")] = "info",
) -> None:
    """Run map jobs (ingest, adaptation) from the PostgreSQL job queue until SIGTERM; no HTTP."""
    from app.settings import load_settings

    logging.basicConfig(level=log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not run_queue_worker(load_settings(data_dir=data_dir, no_worker=True)):
        typer.echo(_NEEDS_POSTGRESQL.format(what="lidar-reloc worker"), err=True)
        raise typer.Exit(2)


def run_queue_worker(settings, adapt_features=None) -> bool:
    """Claim and run map jobs from the settings' PostgreSQL queue until SIGTERM (False: not PostgreSQL).
    ``adapt_features``: the adaptation trainer (None: the real one; tests pass a stand-in)."""
    from app.features import get_backend
    from app.storage.db import make_engine, upgrade_database
    from app.storage.jobs import IngestWorker
    from app.storage.mapstore import open_map_store
    from app.storage.queue import WorkerTiming, ensure_queue_schema, is_postgresql, make_queue_app, run_worker
    from app.storage.repository import Repository

    if not is_postgresql(settings.resolved_database_url):
        return False
    settings.maps_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.resolved_database_url)
    upgrade_database(engine)
    ensure_queue_schema(engine, make_queue_app(settings.resolved_database_url))
    store = open_map_store(settings.map_store, settings.map_store_endpoint_url)
    jobs = IngestWorker(
        Repository(engine),
        settings.data_dir,
        backend_for=lambda name: get_backend(
            name, threads=settings.threads, model_dir=settings.new_map_model_dir(name)
        ),
        store=store,
    )
    if adapt_features is not None:
        jobs.adapt_features = adapt_features
    timing = WorkerTiming(settings.worker_heartbeat_s, settings.worker_stalled_after_s)
    logging.getLogger("lidar_reloc").info("worker on %s", settings.data_dir)
    try:
        run_worker(settings.resolved_database_url, jobs.run_now, timing, settings.data_dir)
    finally:
        engine.dispose()
    return True


@db_app.command("upgrade")
def db_upgrade(
    data_dir: DataDirOption = None,
    revision: Annotated[str, typer.Option(help="Alembic revision to upgrade to.")] = "head",
) -> None:
    """Create or upgrade the service database schema (also done at every start-up)."""
    from app.settings import load_settings
    from app.storage.db import make_engine, upgrade_database

    settings = load_settings(data_dir=data_dir)
    url = settings.resolved_database_url
    if url.startswith("sqlite"):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(url)
    upgrade_database(engine, revision)
    engine.dispose()
    typer.echo(f"database at {engine.url.render_as_string(hide_password=True)}: upgraded to {revision}")


def ingest_kitti(
    directory: Annotated[
        Path, typer.Argument(help="KITTI odometry sequence directory (velodyne/, poses.txt, calib.txt).")
    ],
    out: Annotated[Path, typer.Option(help="Output directory for cloud.pcd, trajectory.tum, camera.json.")],
    frames: Annotated[
        str, typer.Option(help="Scans to build the map from: start:stop[:step] or a,b,c.")
    ] = "0:51:2",
    camera: Annotated[int, typer.Option(help="Camera whose intrinsics go to camera.json.")] = 2,
) -> None:
    """Build a map cloud + LiDAR trajectory from a KITTI sequence, as files POST /v1/maps accepts."""
    from app.config import MapBuildConfig
    from app.errors import LidarRelocError
    from app.io.kitti import KittiSequence, parse_frames
    from app.io.pointcloud import write_pcd
    from app.io.trajectory import write_tum

    try:
        sequence = KittiSequence(directory)
        cloud, trajectory = sequence.build_map(parse_frames(frames), MapBuildConfig())
        intrinsics = sequence.camera_intrinsics(camera)
    except LidarRelocError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    out.mkdir(parents=True, exist_ok=True)
    write_pcd(out / "cloud.pcd", cloud)
    write_tum(out / "trajectory.tum", trajectory)
    camera_json = {
        "width": intrinsics.width,
        "height": intrinsics.height,
        "fx": intrinsics.fx,
        "fy": intrinsics.fy,
        "cx": intrinsics.cx,
        "cy": intrinsics.cy,
        "distortion": list(intrinsics.distortion),
    }
    (out / "camera.json").write_text(json.dumps(camera_json) + "\n")
    typer.echo(
        f"{out / 'cloud.pcd'}: {len(cloud)} points; {out / 'trajectory.tum'}: {len(trajectory)} poses; "
        f"{out / 'camera.json'}: image_{camera} intrinsics"
    )


def openapi_document() -> dict:
    """The service's OpenAPI document (what openapi/openapi.json holds)."""
    from app.api.app import create_app
    from app.settings import Settings

    return create_app(
        Settings(data_dir=Path("unused"), backend="sift", api_keys="", api_keys_file=None)
    ).openapi()


def render_openapi() -> str:
    return json.dumps(openapi_document(), indent=2, sort_keys=True) + "\n"


def openapi(
    out: Annotated[Path, typer.Option(help="Where to write the document.")] = DEFAULT_OPENAPI_PATH,
    check: Annotated[
        bool, typer.Option(help="Only check that the file is up to date (exit 1 if stale).", metavar=FLAG)
    ] = False,
) -> None:
    """Write (or --check) openapi/openapi.json from the app."""
    text = render_openapi()
    if check:
        current = out.read_text() if out.is_file() else ""
        if current != text:
            typer.echo(f"{out} is stale: run `lidar-reloc openapi`", err=True)
            raise typer.Exit(1)
        typer.echo(f"{out} is up to date")
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
    app.command("worker")(worker)
    app.command("ingest-kitti")(ingest_kitti)
    app.command("openapi")(openapi)
    app.add_typer(db_app, name="db")
