"""Per-map adaptation through the service on real data: kitti-odom04 relocalized before and after
POST /v1/maps/{id}/adaptation with the mapping run's own camera images.

    python3 tests/benchmarks/bench_adaptation.py [--map-frames 0:51:2] [--query-frames 1:51:2]
        [--prior-radius 10] [--params '{"iterations": 2500}'] [--min-match-score S]
        [--poses answers|drive [--stream-frames 5] [--min-inliers 150] [--rounds 1]]

Builds the map files with `lidar-reloc ingest-kitti` (the even frames' scans), uploads them (xfeat), then
relocalizes camera 2 of the odd frames over HTTP with a pose prior drawn like `evaluate`'s (uniform in a
disc of --prior-radius around the truth, seeded). Then it uploads camera 2 of the mapping frames with their
ground-truth poses as the adaptation, waits for the job, and relocalizes the same queries again. The query
images are never uploaded for adaptation. Prints both runs (RR at 0.5 m/1 deg, 1 m/3 deg, 3 m/5 deg, wrong
poses, p50 latency) and the job's timings; one JSON object on the last line.

``--poses answers`` adapts without ground truth, as an operator of a LiDAR-only map can: the mapping frames'
images are streamed through the service first (FrameStream, ``--stream-frames`` per query, odometry the true
motion with wheel-odometry noise, the same prior), and the answers localized with ``--min-inliers`` or more
are uploaded with the poses the service answered; the truth only scores those labels. With ``--rounds N``
the adapted map answers the drive again and is adapted again (a re-adaptation starts from the map's model).

``--poses drive`` is the same through the service's own self-labelled adaptation: the mapping frames'
images are uploaded once with the same odometry as their poses and the same priors' centres, params
``{"poses": "odometry", "label_frames": --stream-frames, "label_min_inliers": --min-inliers}``; the job
localizes them and trains on its answers (the labels are scored from the job's label positions).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO_ROOT / "tests" / "api"))
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(REPO_ROOT / "tests" / "benchmarks"))

from bench_stream import drive_inputs, streamed_answers
from service_server import OPERATOR_KEY, ROBOT_KEY, ServerProcess, service_env

from app.client import LidarRelocClient
from app.evaluation import perturbed_prior, up_direction
from app.geometry import pose_error
from app.io.kitti import KittiSequence, parse_frames
from app.io.trajectory import read_trajectory

DEFAULT_DATA = REPO_ROOT.parent / "shared" / "data" / "kitti-odom04"
THRESHOLDS = ((0.5, 1.0), (1.0, 3.0), (3.0, 5.0))


def relocalize_all(url: str, map_id: str, queries: list, camera) -> dict:
    rows = []
    with LidarRelocClient(url, ROBOT_KEY, timeout_s=600) as client:
        for frame, data, truth, prior in queries:
            started = time.perf_counter()
            result = client.relocalize(map_id, data, camera, prior=prior)
            latency = (time.perf_counter() - started) * 1000.0
            t_err, r_err = pose_error(result.T_map_camera(), truth) if result.pose else (None, None)
            rows.append(
                {
                    "frame": frame,
                    "status": result.status,
                    "reason": result.reason,
                    "inliers": result.inliers,
                    "t_err_m": None if t_err is None else round(float(t_err), 3),
                    "r_err_deg": None if r_err is None else round(float(r_err), 2),
                    "latency_ms": round(latency),
                }
            )
    n = len(rows)
    located = [r for r in rows if r["t_err_m"] is not None]
    rr = {
        f"{t}m_{d:g}deg": round(sum(r["t_err_m"] < t and r["r_err_deg"] < d for r in located) / n, 3)
        for t, d in THRESHOLDS
    }
    return {
        "n_queries": n,
        "localized": len(located),
        "wrong": [
            (r["frame"], r["t_err_m"]) for r in located if not (r["t_err_m"] < 3 and r["r_err_deg"] < 5)
        ],
        "rr": rr,
        "p50_ms": float(np.median([r["latency_ms"] for r in rows])),
        "queries": rows,
    }


def answered_labels(url: str, map_id: str, sequence, frames: list, args, camera, up) -> tuple:
    """(images, answered T_map_camera, their true errors) of the streamed mapping frames whose answer was
    localized with at least ``args.min_inliers`` inliers."""
    drive = [
        (sequence.image_path(f, args.camera).read_bytes(), sequence.T_world_camera(f, args.camera))
        for f in frames
    ]
    images, poses, errors = [], [], []
    with LidarRelocClient(url, ROBOT_KEY, timeout_s=600) as client:
        answers = streamed_answers(
            client,
            map_id,
            camera,
            drive,
            args.stream_frames,
            args.prior_radius,
            up,
            seeds=(args.seed + 1, args.seed + 2),
            stream_id="self-training",
        )
        for (data, _), (answer, truth, _) in zip(drive, answers, strict=True):
            if answer.status == "localized" and answer.inliers >= args.min_inliers:
                images.append(data)
                poses.append(answer.T_map_camera())
                errors.append([round(float(e), 3) for e in pose_error(answer.T_map_camera(), truth)])
    return images, np.stack(poses) if poses else np.zeros((0, 4, 4)), errors


def drive_upload(sequence, frames: list, args, up) -> tuple:
    """(images, odometry poses, prior centres or None, params, true poses) of ``--poses drive``: the inputs
    that answered_labels streams, drawn with the same seeds, for the service to label itself. With
    ``--drive-cameras 2,0`` each position gives an image of each camera (the samples here carry cameras 0,
    gray, and 2, colour, with one intrinsics)."""
    shots = [(f, c) for f in frames for c in args.drive_cameras]
    truths = [sequence.T_world_camera(f, c) for f, c in shots]
    inputs = list(drive_inputs(truths, args.prior_radius, up, seeds=(args.seed + 1, args.seed + 2)))
    images = [sequence.image_path(f, c).read_bytes() for f, c in shots]
    odometry = np.stack([T for T, _ in inputs])
    priors = np.stack([p.position for _, p in inputs]) if args.prior_radius > 0 else None
    params = {
        **json.loads(args.params),
        "poses": "odometry",
        "label_frames": args.stream_frames,
        "label_min_inliers": args.min_inliers,
        **({"label_prior_radius_m": args.prior_radius} if args.prior_radius > 0 else {}),
    }
    return images, odometry, priors, params, truths


def self_label_scores(model: dict, truths: list) -> dict:
    """The job's labels scored against the truth (position error; the summary carries no rotations)."""
    labels = model["labels"]
    errors = [
        float(np.linalg.norm(np.asarray(p) - truths[k][:3, 3]))
        for k, p in zip(labels["indices"], labels["positions"], strict=True)
    ]
    return {
        "n": labels["labelled"],
        "of": labels["images"],
        "median_t_err_m": float(np.median(errors)) if errors else None,
        "max_t_err_m": round(max(errors), 3) if errors else None,
        "beyond_3m": sum(e >= 3 for e in errors),
    }


def adapt_and_wait(
    server, map_id: str, images: list, poses: np.ndarray, camera, args, params=None, priors=None
) -> tuple:
    """(seconds, seconds per job stage, the map's new feature model) of one adaptation job."""
    with LidarRelocClient(server.url, OPERATOR_KEY, timeout_s=600) as client:
        started = time.perf_counter()
        params = json.loads(args.params) if params is None else params
        job = client.adapt_map(map_id, images, poses, camera, params=params, priors=priors)
        stages: dict[str, float] = {}
        last, last_t = None, time.perf_counter()
        while True:
            info = client.get_job(job.job_id)
            now = time.perf_counter()
            if last is not None:
                stages[last] = stages.get(last, 0.0) + now - last_t
            last, last_t = info.stage, now
            if info.state in ("succeeded", "failed"):
                break
            time.sleep(1.0)
        if info.state == "failed":
            raise SystemExit(f"adaptation failed: {info.message}\n{server.log()}")
        return time.perf_counter() - started, stages, client.get_map(map_id).feature_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--map-frames", default="0:51:2")
    parser.add_argument("--query-frames", default="1:51:2")
    parser.add_argument("--camera", type=int, default=2)
    parser.add_argument("--prior-radius", type=float, default=10.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--params", default="{}", help='adaptation params JSON, e.g. {"iterations": 300}')
    parser.add_argument("--poses", choices=("truth", "answers", "drive"), default="truth")
    parser.add_argument("--stream-frames", type=int, default=5, help="frames per query (answers, drive)")
    parser.add_argument(
        "--drive-cameras",
        type=lambda text: [int(c) for c in text.split(",")],
        default=None,
        help="--poses drive: the cameras of each position, in order (default: --camera); one intrinsics",
    )
    parser.add_argument("--min-inliers", type=int, default=150, help="labels' inlier floor (answers, drive)")
    parser.add_argument(
        "--rounds", type=int, default=1, help="answers, drive: answer the drive and adapt this many times"
    )
    args = parser.parse_args()
    args.drive_cameras = args.drive_cameras or [args.camera]
    if not (args.data / "poses.txt").is_file():
        print(json.dumps({"skipped": f"{args.data} not found (see ../shared/data/README.md)"}))
        return
    map_frames, query_frames = list(parse_frames(args.map_frames)), list(parse_frames(args.query_frames))
    if set(map_frames) & set(query_frames):
        raise SystemExit(
            "the query frames must not be among the mapping frames (their images are trained on)"
        )
    cores = os.cpu_count() or 1
    work = Path(tempfile.mkdtemp(prefix="bench-adaptation-"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "app.cli",
            "ingest-kitti",
            str(args.data),
            "--frames",
            args.map_frames,
            "--out",
            str(work / "map"),
        ],
        cwd=REPO_ROOT,
        check=True,
    )
    sequence = KittiSequence(args.data)
    camera = sequence.camera_intrinsics(args.camera)
    up = up_direction(np.asarray(read_trajectory(work / "map" / "trajectory.tum").poses))
    rng = np.random.default_rng(args.seed)
    queries = []
    for frame in query_frames:
        truth = sequence.T_world_camera(frame, args.camera)
        prior = perturbed_prior(truth[:3, 3], args.prior_radius, up, rng) if args.prior_radius else None
        queries.append((frame, sequence.image_path(frame, args.camera).read_bytes(), truth, prior))
    env = service_env(backend="xfeat", threads=cores, max_concurrent_relocalizations=1)
    server = ServerProcess(work / "data", env).start()
    try:
        with LidarRelocClient(server.url, OPERATOR_KEY, timeout_s=600) as client:
            started = time.perf_counter()
            created = client.create_map(
                work / "map" / "cloud.pcd",
                work / "map" / "trajectory.tum",
                "kitti-odom04",
                {"backend": "xfeat"},
            )
            client.wait_for_job(created.job_id, timeout_s=3600)
            ingest_s = time.perf_counter() - started
        before = relocalize_all(server.url, created.map_id, queries, camera)
        print(
            f"before: RR {before['rr']}, localized {before['localized']}, wrong {before['wrong']}, "
            f"p50 {before['p50_ms']:.0f} ms",
            file=sys.stderr,
        )
        rounds = []
        for round_number in range(1, (args.rounds if args.poses != "truth" else 1) + 1):
            labels, params, priors = None, None, None
            if args.poses == "drive":
                images, poses, priors, params, truths = drive_upload(sequence, map_frames, args, up)
            elif args.poses == "answers":  # this round's labels: the map's current model answers the drive
                images, poses, errors = answered_labels(
                    server.url, created.map_id, sequence, map_frames, args, camera, up
                )
                if not images:
                    raise SystemExit("no mapping frame was localized: nothing to adapt on")
                labels = {
                    "n": len(images),
                    "of": len(map_frames),
                    "median_t_err_m": float(np.median([e[0] for e in errors])),
                    "max_t_err_m": max(e[0] for e in errors),
                    "beyond_3m_5deg": sum(not (e[0] < 3 and e[1] < 5) for e in errors),
                }
                print(f"round {round_number} labels from the service's answers: {labels}", file=sys.stderr)
            else:
                images = [sequence.image_path(f, args.camera).read_bytes() for f in map_frames]
                poses = np.stack([sequence.T_world_camera(f, args.camera) for f in map_frames])
            adaptation_s, stages, model = adapt_and_wait(
                server, created.map_id, images, poses, camera, args, params, priors
            )
            if args.poses == "drive":
                labels = self_label_scores(model, truths)
                print(f"round {round_number} labels from the job's own answers: {labels}", file=sys.stderr)
            after = relocalize_all(server.url, created.map_id, queries, camera)
            print(
                f"after round {round_number}: RR {after['rr']}, localized {after['localized']}, "
                f"wrong {after['wrong']}, p50 {after['p50_ms']:.0f} ms",
                file=sys.stderr,
            )
            rounds.append(
                {
                    "labels": labels,
                    "adaptation_s": round(adaptation_s, 1),
                    "adaptation_stage_s": {k: round(v, 1) for k, v in stages.items()},
                    "feature_model": model,
                    "after": after,
                }
            )
    finally:
        server.stop()
    print(
        json.dumps(
            {
                "benchmark": "adaptation",
                "cores": cores,
                "map_frames": args.map_frames,
                "query_frames": args.query_frames,
                "prior_radius_m": args.prior_radius,
                "poses": args.poses,
                "ingest_s": round(ingest_s, 1),
                "before": before,
                **rounds[-1],  # the last round's labels, adaptation and after
                "rounds": rounds if len(rounds) > 1 else None,
            }
        )
    )


if __name__ == "__main__":
    main()
