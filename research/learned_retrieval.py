"""A retrieval query transform trained on generated towns (issue 14's lever "a retrieval descriptor trained
on the same pairs"), asymmetric: only the camera side changes, the map's VLAD index stays as built.

    PYTHONPATH=. python3 research/learned_retrieval.py collect --seeds 2000:2010 --out R
    PYTHONPATH=. python3 research/learned_retrieval.py train --data R --out T.npz
    PYTHONPATH=. python3 research/learned_retrieval.py evaluate ../shared/data/kitti-odom04 --head T.npz

``collect`` builds each town's map database exactly as the product does (general model, KITTI-like camera
windows) and keeps, per town, every panorama's keypoint descriptors with their window memberships, every
window's heading and position, and each camera query's retrieval descriptors and true pose. ``train``
rebuilds each town's VLAD windows as the product would (its own vocabulary) and fits the query transform
with an InfoNCE loss: a query against all windows of its town (the right windows: a panorama within
``--positive-m`` whose window heading is within ``--positive-deg`` of the camera's). ``evaluate`` runs
lidar-reloc evaluate (retrieval only unless ``--full``) with the transform on every query; window search,
heading votes and covisibility selection stay the product's.

The transform: each unit query descriptor d becomes x = normalize(d + A d) (A starts at zero), is softly
assigned to the map's words (softmax of alpha * x.c, alpha learned), and the residuals go through VLAD's
intra-, power- and L2-normalization: the camera's descriptors are moved towards the map's."""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

HEAD_FORMAT = 1


# ---- the query transform, in numpy (inference) ----------------------------------------------------------
class QueryTransform:
    """Replaces GlobalEncoder.encode_one (the query side only): descriptors d -> normalize(d + A d), then
    VLAD with soft assignment (softmax of alpha * x.c) to the map's own vocabulary; the map side is the
    product's VLAD, unchanged, so a map's stored index serves as it is."""

    def __init__(self, path: Path) -> None:
        data = np.load(path)
        self.A = data["A"].astype(np.float32)
        self.alpha = float(data["alpha"])
        self.soft = bool(data["soft"])

    def encode_query(self, encoder, normalized: np.ndarray) -> np.ndarray:
        x = np.asarray(normalized, np.float32)
        x = x + x @ self.A.T
        x = x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)
        vocabulary = encoder.vocabulary
        if self.soft:
            logits = self.alpha * (x @ vocabulary.T)
            logits -= logits.max(axis=1, keepdims=True)
            weights = np.exp(logits)
            weights /= weights.sum(axis=1, keepdims=True)
        else:
            weights = np.zeros((len(x), len(vocabulary)), np.float32)
            weights[np.arange(len(x)), np.argmin(((x[:, None] - vocabulary[None]) ** 2).sum(2), axis=1)] = 1
        raw = weights.T @ x - weights.sum(axis=0)[:, None] * vocabulary  # (K, D)
        raw = encoder._intra_and_power_normalize(raw.reshape(1, -1).astype(np.float32))
        raw = raw / max(float(np.linalg.norm(raw)), 1e-12)
        if encoder.pca is not None:
            raise ValueError("the query transform is trained without PCA")
        return raw[0].astype(np.float32)


# ---- collect ---------------------------------------------------------------------------------------------
def camera_heading_deg(T_map_camera: np.ndarray, up: np.ndarray) -> float:
    from app.retrieval.selection import headings_about_up_deg

    forward = T_map_camera[:3, 2]
    return float(headings_about_up_deg(forward[None, :], up)[0])


def collect_town(seed: int, views: int, out: Path, generator: int) -> dict:
    from scipy import sparse

    from app.evaluation.runner import EvaluationOptions, map_database_config, method_config, retrieval_config
    from app.features import GENERAL_MODEL_DIR, get_backend
    from app.features.adapt.synthetic import simulated_map, town_config
    from app.mapdb import build_map_database
    from app.retrieval.descriptors import normalize_local_descriptors
    from app.retrieval.index import panorama_memberships
    from app.retrieval.query import preprocess_query
    from app.retrieval.retriever import Retriever
    from app.retrieval.windows import geometry_for_camera
    from app.synthetic import generate_town, simulate_queries

    tic = time.perf_counter()
    config = town_config(seed, views, version=generator)
    town = generate_town(config)
    cloud, trajectory = simulated_map(town, config, workers=2)
    queries = simulate_queries(town, config)
    method = method_config(EvaluationOptions())
    db_config = map_database_config(method, queries[0].camera)
    backend = get_backend("xfeat", model_dir=GENERAL_MODEL_DIR)
    with tempfile.TemporaryDirectory() as tmp:
        db = build_map_database(cloud, trajectory, Path(tmp) / "map", db_config, backend=backend)
        retriever = Retriever(db, backend, retrieval_config(method, db_config))
        first = preprocess_query(queries[0].image_bgr, queries[0].camera, face_px=db.face_px, hec=db.hec)
        geometry = geometry_for_camera(first.camera_scaled, db.face_px, db.hec, retriever.config)
        keypoints = db.map_keypoints()
        descriptors, window_rows, window_cols, offsets = [], [], [], [0]
        n_windows = None
        for k in range(db.n_panoramas):
            _, _, local = keypoints.of_panorama(k)
            membership = sparse.csr_matrix(panorama_memberships(keypoints, geometry, k))
            n_windows = membership.shape[0]
            coo = membership.tocoo()
            window_rows.append(coo.row + k * n_windows)
            window_cols.append(coo.col + offsets[-1])
            descriptors.append(normalize_local_descriptors(local).astype(np.float16))
            offsets.append(offsets[-1] + len(local))
        headings = retriever.window_headings(geometry)
        # The product's VLAD ranking of each query (its top-50 windows), for comparison and hard negatives.
        index = retriever.window_index(geometry)
        query_descriptors, query_offsets, poses, baseline = [], [0], [], []
        for q in queries:
            query = preprocess_query(q.image_bgr, q.camera, face_px=db.face_px, hec=db.hec)
            encoded = retriever._encode(query, retriever.extract(query))
            query_descriptors.append(encoded.descriptors.astype(np.float16))
            query_offsets.append(query_offsets[-1] + len(encoded.descriptors))
            poses.append(q.T_world_camera)
            allowed = np.ones(headings.shape, bool)
            hits = index.search(index.encoder.encode_one(encoded.descriptors), allowed, 50)
            baseline.append([p * headings.shape[1] + w for p, w, _ in hits] + [-1] * (50 - len(hits)))
        np.savez_compressed(
            out / f"town_{seed}.npz",
            descriptors=np.concatenate(descriptors),
            offsets=np.asarray(offsets),
            window_rows=np.concatenate(window_rows),
            window_cols=np.concatenate(window_cols),
            n_windows=np.asarray(n_windows),
            window_headings=headings.astype(np.float32),
            positions=retriever.positions.astype(np.float32),
            up=retriever.up.astype(np.float32),
            query_descriptors=np.concatenate(query_descriptors),
            query_offsets=np.asarray(query_offsets),
            query_poses=np.asarray(poses),
            baseline_top50=np.asarray(baseline),
        )
        return {
            "seed": seed,
            "panoramas": db.n_panoramas,
            "queries": len(queries),
            "s": time.perf_counter() - tic,
        }


# ---- train -----------------------------------------------------------------------------------------------
def load_town(path: Path) -> dict:
    data = dict(np.load(path))
    data["name"] = path.stem
    return data


def positives(town: dict, positive_m: float, positive_deg: float) -> list[np.ndarray]:
    """Per query: the flat window ids (panorama * n_windows + window) that count as the right place."""
    n_windows = int(town["n_windows"])
    out = []
    for pose in town["query_poses"]:
        distance = np.linalg.norm(town["positions"] - pose[:3, 3], axis=1)
        heading = camera_heading_deg(pose, town["up"])
        difference = np.abs(np.mod(town["window_headings"] - heading + 180.0, 360.0) - 180.0)
        good = (distance[:, None] <= positive_m) & (difference <= positive_deg)
        out.append(np.flatnonzero(good.reshape(-1)))
        assert good.shape[1] == n_windows
    return out


def recall_at_1(town: dict, ranking: np.ndarray, max_m: float = 5.0) -> float:
    """Fraction of queries whose first window's panorama is within max_m of the camera (evaluate's R@1)."""
    n_windows = int(town["n_windows"])
    hits = 0
    for pose, top in zip(town["query_poses"], ranking, strict=True):
        if top < 0:
            continue
        hits += np.linalg.norm(town["positions"][top // n_windows] - pose[:3, 3]) < max_m
    return hits / len(ranking)


def town_vlad(town: dict, seed: int = 0):
    """The product's VLAD over this town's map: (encoder, (P * n_windows, dim) window descriptors)."""
    from scipy import sparse

    from app.config import RetrievalConfig
    from app.retrieval.descriptors import build_encoder
    from app.retrieval.index import sample_rows

    config = RetrievalConfig()
    descriptors = town["descriptors"].astype(np.float32)
    sample = descriptors[sample_rows(len(descriptors), config.kmeans_max_training_points, config.seed + seed)]
    encoder = build_encoder("vlad", config, sample)
    n_windows = int(town["n_windows"])
    offsets, rows, cols = town["offsets"], town["window_rows"], town["window_cols"]
    starts = np.searchsorted(rows, np.arange(len(offsets)) * n_windows)
    blocks = []
    for p in range(len(offsets) - 1):
        lo, hi = offsets[p], offsets[p + 1]
        sel = slice(starts[p], starts[p + 1])
        membership = sparse.csr_matrix(
            (np.ones(sel.stop - sel.start, np.float32), (rows[sel] - p * n_windows, cols[sel] - lo)),
            shape=(n_windows, hi - lo),
        )
        blocks.append(encoder.encode(descriptors[lo:hi], membership))
    return encoder, np.concatenate(blocks)


def train(args: argparse.Namespace) -> None:
    import torch

    torch.manual_seed(args.seed)
    torch.set_num_threads(2)
    paths = sorted(Path(args.data).glob("town_*.npz"))
    held_out = (
        {p.stem for p in paths[len(paths) - args.validation_towns :]} if args.validation_towns else set()
    )
    towns = []
    for path in paths:
        town = load_town(path)
        encoder, windows = town_vlad(town)
        town["vocabulary"] = torch.from_numpy(encoder.vocabulary.copy())
        town["windows"] = torch.from_numpy(windows)
        town["encoder"] = encoder
        town["positives"] = positives(town, args.positive_m, args.positive_deg)
        towns.append(town)
        print(json.dumps({"town": town["name"], "windows": len(windows)}), flush=True)
    dim = towns[0]["descriptors"].shape[1]
    A = torch.nn.Parameter(torch.zeros(dim, dim))
    log_alpha = torch.nn.Parameter(torch.tensor(float(np.log(args.alpha))))
    optimizer = torch.optim.Adam([A, log_alpha], lr=args.lr, weight_decay=0.0)

    def encode(x: torch.Tensor, vocabulary: torch.Tensor) -> torch.Tensor:
        x = torch.nn.functional.normalize(x + x @ A.T, dim=1)
        weights = torch.softmax(log_alpha.exp() * (x @ vocabulary.T), dim=1)
        raw = weights.T @ x - weights.sum(0)[:, None] * vocabulary
        raw = torch.nn.functional.normalize(raw, dim=1).reshape(-1)
        raw = torch.sign(raw) * (raw.abs() + 1e-8) ** 0.5
        return torch.nn.functional.normalize(raw, dim=0)

    def query(town: dict, q: int) -> torch.Tensor:
        qo = town["query_offsets"]
        return torch.from_numpy(town["query_descriptors"][qo[q] : qo[q + 1]].astype(np.float32))

    def recall(selected: list[dict]) -> dict:
        out = {}
        with torch.no_grad():
            for town in selected:
                tops = [
                    int((town["windows"] @ encode(query(town, q), town["vocabulary"])).argmax())
                    for q in range(len(town["query_poses"]))
                ]
                out[town["name"]] = {
                    "learned_r1": round(recall_at_1(town, np.asarray(tops)), 3),
                    "vlad_r1": round(recall_at_1(town, town["baseline_top50"][:, 0]), 3),
                }
        return out

    train_towns = [t for t in towns if t["name"] not in held_out]
    val_towns = [t for t in towns if t["name"] in held_out]
    print(json.dumps({"before": {"held_out": recall(val_towns), "train": recall(train_towns)}}), flush=True)
    rng = np.random.default_rng(args.seed)
    items = [(t, q) for t in train_towns for q in range(len(t["query_poses"])) if len(t["positives"][q])]
    tic = time.perf_counter()
    for step in range(args.steps):
        batch = rng.choice(len(items), size=min(args.batch, len(items)), replace=False)
        loss = torch.zeros(())
        for b in batch:
            town, q = items[b]
            logits = (town["windows"] @ encode(query(town, q), town["vocabulary"])) / args.temperature
            good = torch.from_numpy(town["positives"][q])
            loss = loss + torch.logsumexp(logits, 0) - torch.logsumexp(logits[good], 0)
        loss = loss / len(batch) + args.l2 * (A**2).sum()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if (step + 1) % args.log_every == 0:
            print(
                json.dumps(
                    {
                        "step": step + 1,
                        "loss": round(float(loss.detach()), 4),
                        "alpha": round(float(log_alpha.exp()), 2),
                        "s": round(time.perf_counter() - tic),
                    }
                ),
                flush=True,
            )
    print(json.dumps({"after": {"held_out": recall(val_towns), "train": recall(train_towns)}}), flush=True)
    np.savez(
        args.out,
        format=HEAD_FORMAT,
        A=A.detach().numpy(),
        alpha=float(log_alpha.exp()),
        soft=True,
        training=json.dumps(vars(args), default=str),
    )


# ---- evaluate on KITTI -----------------------------------------------------------------------------------
def patch_retriever(head: Path) -> None:
    """Every query descriptor is encoded through the trained transform (the map side stays as built)."""
    from app.retrieval.descriptors import GlobalEncoder

    transform = QueryTransform(head)
    GlobalEncoder.encode_one = lambda self, normalized: transform.encode_query(self, normalized)  # type: ignore[method-assign]


class VocabularyEnsemble:
    """n VLAD encoders (vocabularies of seeds seed..seed+n-1) as one: their unit descriptors side by side,
    each over sqrt(n), so an inner product is the mean of the n cosines (a vocabulary's draw moves R@1 by
    up to 0.08 on these streets)."""

    kind = "vlad-ensemble"
    pca = None

    def __init__(self, encoders: list) -> None:
        self.encoders = encoders
        self.local_dim = encoders[0].local_dim
        self.vocabulary = encoders[0].vocabulary

    @property
    def raw_dim(self) -> int:
        return sum(e.dim for e in self.encoders)

    @property
    def dim(self) -> int:
        return self.raw_dim

    def encode(self, normalized: np.ndarray, membership) -> np.ndarray:
        scale = 1.0 / np.sqrt(len(self.encoders))
        return np.concatenate([e.encode(normalized, membership) * scale for e in self.encoders], axis=1)

    def encode_one(self, normalized: np.ndarray) -> np.ndarray:
        scale = 1.0 / np.sqrt(len(self.encoders))
        return np.concatenate([e.encode_one(normalized) * scale for e in self.encoders])


def patch_ensemble(n: int) -> None:
    """Every Retriever searches an ensemble of n vocabularies (seeds from its config's seed)."""
    from dataclasses import replace

    from app.retrieval import retriever as module
    from app.retrieval.descriptors import build_encoder

    def ensemble(self, _stored):
        keypoints = self.db.map_keypoints()
        encoders = []
        for k in range(n):
            config = replace(self.config, seed=self.config.seed + k)
            sample = keypoints.descriptor_sample(config.kmeans_max_training_points, config.seed)
            encoders.append(build_encoder("vlad", config, sample))
        return VocabularyEnsemble(encoders)

    module.Retriever._encoder = ensemble  # type: ignore[method-assign]
    original_window_index = module.Retriever.window_index

    def window_index(self, geometry):
        self.db = _NoStoredIndex(self.db)
        try:
            return original_window_index(self, geometry)
        finally:
            self.db = self.db.inner

    module.Retriever.window_index = window_index  # type: ignore[method-assign]


class _NoStoredIndex:
    def __init__(self, inner) -> None:
        self.inner = inner

    def stored_window_index(self):
        return None

    def __getattr__(self, name):
        return getattr(self.inner, name)


def evaluate(args: argparse.Namespace) -> None:
    from app.evaluation import (
        EvaluationOptions,
        default_cache_dir,
        evaluate_kitti,
        format_table,
        write_report,
    )

    if args.head is not None:
        patch_retriever(args.head)
    if args.ensemble > 1:
        patch_ensemble(args.ensemble)
    options = EvaluationOptions(
        map_frames=args.map_frames,
        query_frames=args.query_frames,
        prior_radius_m=args.prior_radius,
        retrieval_only=not args.full,
        overrides=tuple(args.set),
        cache_dir=default_cache_dir(),
    )
    report = evaluate_kitti(Path(args.directory), options, log=lambda _line: None)
    report["research"] = {"head": str(args.head)}
    print(format_table(report))
    if args.json is not None:
        write_report(report, args.json)


def main() -> None:
    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command", required=True)
    collect = commands.add_parser("collect")
    collect.add_argument("--seeds", default="2000:2008")
    collect.add_argument("--views", type=int, default=60)
    collect.add_argument("--generator", type=int, default=1)
    collect.add_argument("--out", type=Path, required=True)
    fit = commands.add_parser("train")
    fit.add_argument("--data", type=Path, required=True)
    fit.add_argument("--out", type=Path, required=True)
    fit.add_argument("--alpha", type=float, default=30.0)
    fit.add_argument("--temperature", type=float, default=0.05)
    fit.add_argument("--lr", type=float, default=3e-3)
    fit.add_argument("--steps", type=int, default=300)
    fit.add_argument("--batch", type=int, default=16)
    fit.add_argument("--positive-m", type=float, default=3.0)
    fit.add_argument("--positive-deg", type=float, default=25.0)
    fit.add_argument("--validation-towns", type=int, default=1)
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument("--l2", type=float, default=0.0)
    fit.add_argument("--log-every", type=int, default=25)
    run = commands.add_parser("evaluate")
    run.add_argument("directory")
    run.add_argument("--head", type=Path, default=None)
    run.add_argument("--map-frames", default="0:51:2")
    run.add_argument("--query-frames", default="1:51:2")
    run.add_argument("--prior-radius", type=float, default=None)
    run.add_argument("--full", action="store_true")
    run.add_argument("--ensemble", type=int, default=1, help="n > 1: VLAD over n vocabularies at once")
    run.add_argument("--json", type=Path, default=None)
    run.add_argument("--set", action="append", default=[], help="section.field=value, as evaluate's --set")
    args = parser.parse_args()
    if args.command == "collect":
        args.out.mkdir(parents=True, exist_ok=True)
        start, stop = (int(s) for s in args.seeds.split(":"))
        for seed in range(start, stop):
            if not (args.out / f"town_{seed}.npz").exists():
                print(json.dumps(collect_town(seed, args.views, args.out, args.generator)), flush=True)
    elif args.command == "train":
        train(args)
    else:
        evaluate(args)


if __name__ == "__main__":
    main()
