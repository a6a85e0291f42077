"""``lidar-reloc demo``: a synthetic town ingested as an uploaded map, its queries relocalized and scored."""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import cv2
import numpy as np
import typer

from app.config import MethodConfig, SyntheticTownConfig
from app.evaluation import (
    EvaluationOptions,
    QueryRecord,
    first_correct_rank,
    format_table,
    map_database_config,
    method_config,
    perturbed_prior,
    plot_positions,
    retrieval_config,
    score_result,
    summarize,
    up_direction,
)
from app.geometry import invert_pose, transform_points
from app.io.pointcloud import read_point_cloud
from app.io.trajectory import check_trajectory_fits_cloud, read_trajectory
from app.localization.pipeline import Relocalizer, view_inliers
from app.mapdb import build_map_database
from app.synthetic.camera import SyntheticQuery
from app.synthetic.dataset import read_synthetic_queries, write_synthetic_dataset
from app.types import PosePrior

Log = Callable[[str], None]
CORRECT_MATCH_PX = 4.0


@dataclass(frozen=True)
class DemoOptions:
    """What the demo builds: a town of `map_length_m` with `queries` query images, ingested with `backend`."""

    out_dir: Path = Path("lidar-reloc-demo")
    seed: int = 0
    map_length_m: float = 120.0
    queries: int = 8
    appearance_change: float = 0.3
    backend: str = "xfeat"
    interval_m: float = 1.5  # panorama spacing along the trajectory
    prior_radius_m: float | None = (
        10.0  # GPS-like prior: the truth offset within this radius (None: no prior)
    )
    workers: int = 2  # processes for the LiDAR simulation
    drawings: int = 3  # match visualizations written


def demo_town_config(options: DemoOptions) -> SyntheticTownConfig:
    """The demo's town: 2 x 2 blocks (loops), a KITTI-like camera, a 32-beam LiDAR at 10 m/s."""
    return SyntheticTownConfig(
        seed=options.seed,
        blocks_x=2,
        blocks_y=2,
        map_length_m=options.map_length_m,
        drive_speed_mps=10.0,
        query_count=options.queries,
        appearance_change=options.appearance_change,
    )


def ingest_dataset(
    map_pcd: Path,
    trajectory_tum: Path,
    db_dir: Path,
    method: MethodConfig,
    camera,
    interval_m: float,
    log: Log,
):
    cloud = read_point_cloud(map_pcd)
    trajectory = read_trajectory(trajectory_tum)
    check_trajectory_fits_cloud(trajectory, cloud)
    config = map_database_config(method, camera)
    config = replace(config, projection=replace(config.projection, interval_m=interval_m))
    last = [-1.0]

    def progress(stage: str, fraction: float) -> None:
        if stage == "panoramas" and fraction - last[0] >= 0.25:
            last[0] = fraction
            log(f"  panoramas {fraction:.0%}")

    db = build_map_database(cloud, trajectory, db_dir, config, progress=progress, overwrite=True)
    return db, config, len(cloud)


MAX_PRIOR_DRAWS = 100


def prior_holding_panoramas(
    position: np.ndarray,
    radius_m: float,
    up: np.ndarray,
    rng: np.random.Generator,
    panorama_positions: np.ndarray,
) -> tuple[PosePrior, int]:
    """(prior around ``position`` holding a panorama, draws): a prior off the map cannot be answered."""
    for draws in range(1, MAX_PRIOR_DRAWS + 1):  # noqa: B007  the count is returned
        prior = perturbed_prior(position, radius_m, up, rng)
        if np.any(np.linalg.norm(panorama_positions - prior.position, axis=1) <= prior.radius_m):
            break
    return prior, draws


def relocalize_queries(
    db, db_config, queries: list[SyntheticQuery], options: EvaluationOptions, log: Log
) -> tuple[list[QueryRecord], list]:
    """The evaluation's per-query records (with ``prior_draws``) and the traces for drawing."""
    method = method_config(options)
    relocalizer = Relocalizer(db, db_config.backend, method.localization, retrieval_config(method, db_config))
    up = up_direction(np.asarray(db.panorama_poses))
    positions = np.asarray(db.panorama_poses[:, :3, 3], np.float64)
    rng = np.random.default_rng(options.seed)
    records, traces = [], []
    for number, query in enumerate(queries):
        truth = query.T_world_camera
        prior, draws = None, 0
        if options.prior_radius_m:
            prior, draws = prior_holding_panoramas(truth[:3, 3], options.prior_radius_m, up, rng, positions)
        tic = time.perf_counter()
        result, retrieval, trace = relocalizer.relocalize_detailed(query.image_bgr, query.camera, prior)
        latency_ms = round((time.perf_counter() - tic) * 1e3, 1)
        answer = score_result(result, truth)
        record = QueryRecord(
            frame=number,
            gt_position=truth[:3, 3].round(4).tolist(),
            prior_position=None if prior is None else prior.position.round(4).tolist(),
            first_correct_rank=first_correct_rank(retrieval.ranked, truth[:3, 3]),
            answer=answer,
            latency_ms=latency_ms,
            prior_draws=draws,
        )
        records.append(record)
        traces.append(trace)
        status = answer.status + (
            f" {answer.t_err_m:.2f} m {answer.r_err_deg:.2f} deg"
            if answer.t_err_m is not None
            else f" ({answer.reason})"
        )
        log(f"[{number + 1}/{len(queries)}] rank {record.first_correct_rank}, {status}, {latency_ms:.0f} ms")
    return records, traces


def draw_matches(query: SyntheticQuery, trace, path: Path, record: QueryRecord | None = None) -> Path | None:
    """Query above its best map view: green within CORRECT_MATCH_PX of the truth, else red; inliers thick."""
    views = [v for v in (trace.rounds[-1] if trace.rounds else []) if v.kept.any()]  # the final PnP's round
    if not views:
        return None
    best = max(views, key=lambda v: int(v.kept.sum()))
    q_xy = best.matches.query_xy[best.kept]
    m_xy = best.matches.map_xy[best.kept]
    local = transform_points(invert_pose(query.T_world_camera), best.positions[best.kept])
    cam = query.camera
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = local[:, :2] / local[:, 2:3] * [cam.fx, cam.fy] + [cam.cx, cam.cy]
    correct = (local[:, 2] > 0) & (np.linalg.norm(proj - q_xy, axis=1) < CORRECT_MATCH_PX)
    inlier = view_inliers(trace.rounds[-1], best, trace.pnp[-1] if trace.pnp else None)[best.kept]
    top = query.image_bgr
    map_image = best.view.image
    scale = top.shape[1] / map_image.shape[1]
    bottom = cv2.cvtColor(cv2.resize(map_image, None, fx=scale, fy=scale), cv2.COLOR_GRAY2BGR)
    band = 34
    canvas = np.vstack([np.zeros((band, top.shape[1], 3), np.uint8), top, bottom])
    offset = band + top.shape[0]
    for (qx, qy), (mx, my), ok, used in zip(q_xy, m_xy, correct, inlier, strict=True):
        colour = (60, 200, 60) if ok else (60, 60, 230)
        start, end = (int(qx), int(band + qy)), (int(mx * scale), int(offset + my * scale))
        cv2.line(canvas, start, end, colour, 2 if used else 1, cv2.LINE_AA)
        if used:
            cv2.circle(canvas, start, 3, colour, -1, cv2.LINE_AA)
    answer = ""
    if record is not None and record.answer is not None:
        scored = record.answer
        answer = f"query {record.frame}: {scored.status}"
        answer += (
            f" {scored.t_err_m:.2f} m / {scored.r_err_deg:.2f} deg"
            if scored.t_err_m is not None
            else f" ({scored.reason})"
        )
        answer += "; "
    label = (
        f"{answer}{int(correct.sum())}/{len(correct)} matches agree with the truth, {int(inlier.sum())} PnP "
        f"inliers (thick); {best.view.label or 'map'}"
    )
    cv2.putText(canvas, label, (8, 23), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.imwrite(str(path), canvas)
    return path


def matches_file_name(record: QueryRecord) -> str:
    return f"matches_q{record.frame:03d}_{record.status}.png"


def run_demo(options: DemoOptions, log: Log | None = None) -> dict:
    """Generate, ingest, relocalize, score; returns the report (also written to out_dir/report.json)."""
    log = log or (lambda line: print(line, file=sys.stderr))
    out = Path(options.out_dir)
    town_config = demo_town_config(options)
    log(f"generating a {options.map_length_m:g} m synthetic town (seed {options.seed}) ...")
    tic = time.perf_counter()
    paths = write_synthetic_dataset(out / "dataset", town_config, workers=options.workers)
    generate_s = time.perf_counter() - tic
    log(f"  {paths.map_pcd} and {paths.trajectory_tum} in {generate_s:.1f} s")
    queries = read_synthetic_queries(paths.queries_json)
    if not queries:
        raise typer.BadParameter("the demo needs at least one query", param_hint="--queries")
    eval_options = EvaluationOptions(
        map_frames="synthetic mapping drive",
        query_frames=f"{len(queries)} synthetic queries",
        camera=0,
        prior_radius_m=options.prior_radius_m,
        seed=options.seed,
        overrides=(f"map.backend={options.backend}",),
    )
    log("ingesting the map (panoramas, features, retrieval index) ...")
    tic = time.perf_counter()
    db, db_config, n_points = ingest_dataset(
        paths.map_pcd,
        paths.trajectory_tum,
        out / "map_db",
        method_config(eval_options),
        queries[0].camera,
        options.interval_m,
        log,
    )
    ingest_s = time.perf_counter() - tic
    log(f"  {db.n_panoramas} panoramas from {n_points} points in {ingest_s:.1f} s")
    log("relocalizing the queries ...")
    records, traces = relocalize_queries(db, db_config, queries, eval_options, log)
    report = summarize(records, retrieval_only=False)
    report["settings"] = {
        "sequence": str(paths.root),
        "options": {
            k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(eval_options).items()
        },
        "backend": options.backend,
        "map_database": {"n_panoramas": db.n_panoramas, "n_points": n_points},
        "town": dataclasses.asdict(town_config),
        "timings_s": {"generate": round(generate_s, 2), "ingest": round(ingest_s, 2)},
    }
    report["map_positions"] = np.asarray(db.panorama_poses[:, :3, 3]).round(3).tolist()
    report["up"] = up_direction(np.asarray(db.panorama_poses)).tolist()
    report["queries"] = [r.to_dict() for r in records]
    report["priors_redrawn"] = sum(
        1 for r in records if (r.prior_draws or 0) > 1
    )  # first draw held no panorama
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default))
    plot_positions(report, out / "trajectory.png")
    drawn = [
        draw_matches(q, t, out / matches_file_name(r), r)
        for k, (q, t, r) in enumerate(zip(queries, traces, records, strict=True))
        if k < options.drawings
    ]
    report["outputs"] = [str(out / "report.json"), str(out / "trajectory.png")] + [str(p) for p in drawn if p]
    return report


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def demo_command(
    out: Annotated[Path, typer.Option("--out", help="output folder")] = DemoOptions.out_dir,
    seed: Annotated[int, typer.Option(help="town seed")] = DemoOptions.seed,
    length: Annotated[
        float, typer.Option("--length", help="mapping drive length (m)")
    ] = DemoOptions.map_length_m,
    queries: Annotated[int, typer.Option(help="number of query images")] = DemoOptions.queries,
    appearance: Annotated[
        float, typer.Option(help="appearance change 0..1 between map and query day")
    ] = DemoOptions.appearance_change,
    backend: Annotated[
        str, typer.Option(help="feature backend: xfeat, aliked, sift, orb")
    ] = DemoOptions.backend,
    interval: Annotated[float, typer.Option(help="panorama spacing (m)")] = DemoOptions.interval_m,
    prior: Annotated[
        float, typer.Option("--prior-radius", help="pose prior radius in m (0: search the whole map)")
    ] = 10.0,
    workers: Annotated[int, typer.Option(help="processes for the LiDAR simulation")] = DemoOptions.workers,
) -> None:
    """Generate a synthetic town, ingest it as a real map, relocalize its queries, print the metrics."""
    options = DemoOptions(out, seed, length, queries, appearance, backend, interval, prior or None, workers)
    report = run_demo(options)
    print(format_table(report))
    timings = report["settings"]["timings_s"]
    print(f"\ngenerate {timings['generate']:.1f} s, ingest {timings['ingest']:.1f} s")
    if report["priors_redrawn"]:
        print(f"{report['priors_redrawn']} prior(s) were drawn again: their first draw held no panorama")
    for path in report["outputs"]:
        print(f"wrote {path}")


def register(app: typer.Typer) -> None:
    app.command("demo")(demo_command)


__all__ = ["DemoOptions", "demo_town_config", "register", "run_demo"]
