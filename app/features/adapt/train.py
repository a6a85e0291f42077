"""The adaptation loop: crops of camera/render pairs -> sampled same-pixel correspondences -> loss -> Adam."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from app.config import AdaptationConfig, MapBuildConfig, ProjectionConfig
from app.errors import ModelError
from app.features.adapt.export import BRANCH_WEIGHTS, MAP_BRANCH_WEIGHTS, export_adapted
from app.features.adapt.model import AdaptedXFeat, bundled_xfeat_net, detection_map, losses_from_maps
from app.features.adapt.pairs import (
    CameraView,
    TrainingPair,
    augment_crops,
    kitti_views,
    random_crop,
    shifted_into,
    view_pairs,
)
from app.features.adapt.synthetic import GENERATOR_VERSION, GENERATOR_VERSIONS, synthetic_views, town_config
from app.io.kitti import KittiSequence
from app.projection.panorama import MapProjector

Log = Callable[[str], None]
Progress = Callable[[float], None]  # fraction 0..1 of the training done; may raise to stop it


def _check_config(config: AdaptationConfig) -> None:
    height, width = config.crop_px
    if height % 32 or width % 32 or height < 64 or width < 64:
        raise ModelError(
            f"crop_px must be multiples of 32 of at least 64, got {config.crop_px}",
            source="AdaptationConfig.crop_px",
        )
    if config.iterations < 0 or config.points_per_crop < 8:
        raise ModelError("iterations must be >= 0 and points_per_crop >= 8", source="AdaptationConfig")
    if not 0.0 <= config.augment <= 1.0:
        raise ModelError(
            f"augment must lie in [0, 1], got {config.augment}", source="AdaptationConfig.augment"
        )
    if not config.scales or any(not 0.1 <= s <= 2.0 for s in config.scales):
        raise ModelError(
            f"scales must lie in [0.1, 2], got {config.scales}", source="AdaptationConfig.scales"
        )


def sample_correspondences(
    scores: np.ndarray, valid: np.ndarray, n: int, rng: np.random.Generator
) -> np.ndarray:
    """(M <= n, 2) float32 x, y on map pixels: up to n/2 strongest detections of either image (scores
    (2, H, W)), then uniform map pixels, so the rest of the map stays in the loss."""
    detected = (scores.max(axis=0) > 0) & valid
    flat = np.flatnonzero(detected)
    order = np.argsort(-scores.max(axis=0).ravel()[flat], kind="stable")
    chosen = flat[order[: n // 2]]
    others = np.flatnonzero(valid.ravel())
    others = np.setdiff1d(others, chosen, assume_unique=True)
    extra = rng.choice(others, size=min(n - len(chosen), len(others)), replace=False)
    index = np.concatenate([chosen, extra])
    rows, cols = np.divmod(index, valid.shape[1])
    return np.stack([cols, rows], axis=1).astype(np.float32)


def train_step(
    model: AdaptedXFeat,
    camera: np.ndarray,
    render: np.ndarray,
    valid: np.ndarray,
    offset: np.ndarray | None,
    config: AdaptationConfig,
    rng: np.random.Generator,
) -> dict[str, torch.Tensor] | None:
    """One crop pair's loss (None: too few shared map pixels); camera px = render px + offset, or offset
    (H, W, 2) the camera-crop px of each render-crop px (a render made away from the camera)."""
    offset = np.zeros(2, int) if offset is None else np.asarray(offset)
    mapped = offset.ndim == 3
    if mapped:
        height, width = camera.shape
        x, y = offset[..., 0], offset[..., 1]
        with np.errstate(invalid="ignore"):
            shared = valid & (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    else:
        offset = offset.astype(int)
        # Render pixels on the map whose camera counterpart lies inside the camera crop.
        shared = valid & shifted_into(np.ones(valid.shape, bool), offset, fill=False)
    if int(shared.sum()) < 16:
        return None
    batch = torch.from_numpy(np.stack([camera, render])[:, None].astype(np.float32) / np.float32(255.0))
    adapted, original, logits, reliability = model.maps(batch, n_query=1)
    with torch.no_grad():
        scores = detection_map(logits, reliability)[:, 0].numpy()
    if mapped:  # the camera's detection score at each shared render pixel's camera pixel
        on_render = np.zeros(valid.shape, np.float32)
        rows, cols = np.nonzero(shared)
        on_render[rows, cols] = scores[0][
            np.rint(y[rows, cols]).astype(int), np.rint(x[rows, cols]).astype(int)
        ]
        scores = np.stack([on_render, scores[1]])
    else:
        scores = np.stack([shifted_into(scores[0], offset), scores[1]])  # both on the render crop's pixels
    xy_render = sample_correspondences(scores, shared, config.points_per_crop, rng)
    if mapped:
        rows, cols = xy_render[:, 1].astype(int), xy_render[:, 0].astype(int)
        xy_camera = offset[rows, cols].astype(np.float32)
    else:
        xy_camera = xy_render + offset.astype(np.float32)
    return losses_from_maps(
        adapted,
        original,
        torch.from_numpy(xy_camera),
        camera.shape,
        config.temperature,
        config.negative_radius_px,
        config.keep_weight,
        torch.from_numpy(xy_render),
    )


def train(
    model: AdaptedXFeat,
    pairs: Sequence[TrainingPair],
    config: AdaptationConfig,
    log: Log = print,
    progress: Progress | None = None,
) -> dict:
    """(loss history per ``log_every`` iterations, seconds) of fine-tuning on random crops of the pairs."""
    if not pairs:
        raise ModelError("no training pairs", source="train-features")
    _check_config(config)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    optimizer = torch.optim.Adam(model.trainable_parameters(), lr=config.learning_rate)
    log_every = max(1, min(25, config.iterations // 10 or 1))
    history, window = [], []
    t0 = time.perf_counter()
    for iteration in range(1, config.iterations + 1):
        if progress is not None:
            progress((iteration - 1) / max(config.iterations, 1))
        pair = pairs[int(rng.integers(len(pairs)))]
        crops = random_crop(
            pair, config.crop_px, config.min_valid_fraction, rng, max_shift_frac=config.max_shift_frac
        )
        camera, render, valid, offset = crops
        camera, render = augment_crops(camera, render, valid, config.augment, rng)
        losses = train_step(model, camera, render, valid, offset, config, rng)
        if losses is None:
            continue
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        window.append([losses[k].item() for k in ("loss", "contrastive", "keep")])
        if iteration % log_every == 0 or iteration == config.iterations:
            mean = np.mean(window, axis=0)
            history.append(
                {
                    "iteration": iteration,
                    "loss": round(float(mean[0]), 4),
                    "contrastive": round(float(mean[1]), 4),
                    "keep": round(float(mean[2]), 4),
                }
            )
            window = []
            log(
                f"  iteration {iteration}/{config.iterations}: loss {mean[0]:.3f} "
                f"(contrastive {mean[1]:.3f}, keep {mean[2]:.4f}), {time.perf_counter() - t0:.0f} s"
            )
    return {"history": history, "train_s": round(time.perf_counter() - t0, 1)}


def training_pairs(
    sets: Iterable[tuple[object, Sequence[CameraView]]], scales: Sequence[float], log: Log = print
) -> tuple[list[TrainingPair], int]:
    pairs: list[TrainingPair] = []
    n_views = 0
    for projector, views in sets:
        pairs.extend(view_pairs(views, projector, scales, log))
        n_views += len(views)
    return pairs, n_views


def load_start_model(model: AdaptedXFeat, model_dir: str | Path) -> None:
    """The start model's branch weights; an asymmetric model's map branch from the start model's map branch,
    or from its one branch when it has none."""
    path = Path(model_dir) / BRANCH_WEIGHTS
    if not path.is_file():
        raise ModelError(f"no {BRANCH_WEIGHTS} in the start model folder", source=str(model_dir))
    map_path = Path(model_dir) / MAP_BRANCH_WEIGHTS
    targets = [(model.branch, path)]
    if model.map_branch is not None:
        targets.append((model.map_branch, map_path if map_path.is_file() else path))
    for branch, weights in targets:
        try:
            branch.load_state_dict(torch.load(weights, map_location="cpu", weights_only=True))
        except (RuntimeError, KeyError) as exc:
            raise ModelError(
                f"the start model's branch does not fit the {model.branch_name!r} branch: {exc}",
                source=str(weights),
            ) from exc


def model_is_asymmetric(config: AdaptationConfig, start_model: str | Path | None) -> bool:
    """config.asymmetric, or (None) whether the start model has a map branch: adapting an asymmetric general
    model keeps its two sides."""
    if config.asymmetric is not None:
        return config.asymmetric
    return start_model is not None and (Path(start_model) / MAP_BRANCH_WEIGHTS).is_file()


def adapt_to_maps(
    sets: Iterable[tuple[object, Sequence[CameraView]]],
    out_dir: str | Path,
    config: AdaptationConfig | None = None,
    log: Log = print,
    progress: Progress | None = None,
    start_model: str | Path | None = None,
    training_data: dict | None = None,
) -> dict:
    """Pairs, fine-tuning, export to ``out_dir``; ``training_data`` (manifest) decides whether it may ship."""
    config = config or AdaptationConfig()
    _check_config(config)
    torch.set_num_threads(config.threads)
    t0 = time.perf_counter()
    pairs, n_views = training_pairs(sets, config.scales, log)
    pairs_s = time.perf_counter() - t0
    asymmetric = model_is_asymmetric(config, start_model)
    config = replace(config, asymmetric=asymmetric)  # the manifest records what was trained
    model = AdaptedXFeat(bundled_xfeat_net(), config.branch, asymmetric=asymmetric)
    if start_model is not None:
        load_start_model(model, start_model)
    copies = " (query and map copies)" if config.asymmetric else ""
    n_parameters = sum(p.numel() for p in model.trainable_parameters())
    log(
        f"training the {config.branch!r} branch{copies} ({n_parameters} "
        f"parameters) for {config.iterations} iterations on {len(pairs)} pairs"
        + (f", starting from {start_model}" if start_model is not None else "")
    )
    result = train(model, pairs, config, log, progress)
    report = {
        "views": n_views,
        "pairs": len(pairs),
        "pairs_s": round(pairs_s, 1),
        **result,
        "start_model": None if start_model is None else str(start_model),
        "training_data": training_data or {"kind": "map", "shippable": False},
    }
    export_adapted(model, Path(out_dir), config, report, log)
    return report


def adapt_to_map(
    projector,
    views: Sequence[CameraView],
    out_dir: str | Path,
    config: AdaptationConfig | None = None,
    log: Log = print,
    progress: Progress | None = None,
    start_model: str | Path | None = None,
) -> dict:
    """adapt_to_maps on one map's views: what the service's adaptation job runs."""
    return adapt_to_maps([(projector, views)], out_dir, config, log, progress, start_model)


@dataclass(frozen=True)
class KittiSource:
    """One KITTI sequence to train on: its mapping frames (None: the even ones), de-skewed or not."""

    root: Path
    frames: tuple[int, ...] | None = None
    deskew: bool = False


def _kitti_sets(sources: Sequence[KittiSource], camera_index: int, config: AdaptationConfig, log: Log):
    for source in sources:
        t0 = time.perf_counter()
        sequence = KittiSequence(source.root, deskew=source.deskew)
        frames = list(source.frames) if source.frames is not None else sequence.frames[::2]
        cloud, _ = sequence.build_map(frames, MapBuildConfig())
        projector = MapProjector(cloud, ProjectionConfig())
        log(
            f"map {source.root}: {len(cloud)} points from {len(frames)} scans "
            f"({time.perf_counter() - t0:.0f} s)"
        )
        yield projector, kitti_views(sequence, frames, camera_index, config.camera_input)


def _synthetic_sets(seeds: Sequence[int], views_per_town: int, version: int, log: Log):
    for seed in seeds:
        t0 = time.perf_counter()
        projector, views = synthetic_views(town_config(seed, views_per_town, version=version))
        log(f"synthetic town {seed}: {len(views)} views ({time.perf_counter() - t0:.0f} s)")
        yield projector, views


def train_features(
    sources: Sequence[KittiSource],
    camera_index: int,
    out_dir: str | Path,
    config: AdaptationConfig | None = None,
    log: Log = print,
    synthetic_seeds: Sequence[int] = (),
    views_per_town: int = 24,
    start_model: str | Path | None = None,
    generator_version: int | None = None,
) -> dict:
    """``lidar-reloc train-features``: KITTI sources and ``synthetic_seeds`` towns, then adapt_to_maps."""
    config = config or AdaptationConfig()
    _check_config(config)
    if not sources and not synthetic_seeds:
        raise ModelError(
            "nothing to train on: give KITTI sequences or synthetic towns", source="train-features"
        )

    version = GENERATOR_VERSION if generator_version is None else generator_version
    if version not in GENERATOR_VERSIONS:
        raise ModelError(
            f"unknown town generator version {version} (known: {GENERATOR_VERSIONS})", source="train-features"
        )
    t0 = time.perf_counter()
    sets = itertools.chain(
        _kitti_sets(sources, camera_index, config, log),
        _synthetic_sets(synthetic_seeds, views_per_town, version, log),
    )
    training_data = {
        "kitti": [
            {
                "sequence": str(s.root),
                "frames": None if s.frames is None else list(s.frames),
                "deskew": s.deskew,
                "camera": camera_index,
            }
            for s in sources
        ],
        "synthetic_towns": {
            "seeds": list(synthetic_seeds),
            "views_per_town": views_per_town,
            "generator_version": version,
        }
        if synthetic_seeds
        else None,
        # KITTI is CC BY-NC-SA 3.0: a model trained on any of it must never be committed or shipped.
        "licence": "CC BY-NC-SA 3.0 (KITTI)" if sources else "Apache-2.0 (generated by lidar-reloc)",
        "shippable": not sources,
    }
    report = adapt_to_maps(sets, out_dir, config, log, start_model=start_model, training_data=training_data)
    log(f"done in {time.perf_counter() - t0:.0f} s")
    return report
