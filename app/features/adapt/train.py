"""The adaptation loop: crops of camera/render pairs -> sampled same-pixel correspondences -> loss -> Adam."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from app.config import AdaptationConfig, MapBuildConfig, ProjectionConfig
from app.errors import ModelError
from app.features.adapt.model import AdaptedXFeat, bundled_xfeat_net, detection_map, losses_from_maps
from app.features.adapt.pairs import (
    CameraView,
    TrainingPair,
    kitti_views,
    random_crop,
    shifted_into,
    view_pairs,
)

Log = Callable[[str], None]
Progress = Callable[[float], None]  # fraction 0..1 of the training done; may raise to stop it


def _check_config(config: AdaptationConfig) -> None:
    height, width = config.crop_px
    if height % 32 or width % 32 or height < 64 or width < 64:
        raise ModelError(f"crop_px must be multiples of 32 of at least 64, got {config.crop_px}",
                         source="AdaptationConfig.crop_px")
    if config.iterations < 0 or config.points_per_crop < 8:
        raise ModelError("iterations must be >= 0 and points_per_crop >= 8", source="AdaptationConfig")
    if not config.scales or any(not 0.1 <= s <= 2.0 for s in config.scales):
        raise ModelError(f"scales must lie in [0.1, 2], got {config.scales}", source="AdaptationConfig.scales")


def sample_correspondences(scores: np.ndarray, valid: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(M, 2) float32 pixel positions (x, y), M <= n, all on map pixels: the detections of either image
    (scores (2, H, W), > 0 at a detection), strongest first, up to half of n, then uniform map pixels.

    Descriptors matter where the extractor puts keypoints; the uniform share keeps the rest of the map in the
    loss (a render keypoint matched to any camera pixel)."""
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


def train_step(model: AdaptedXFeat, camera: np.ndarray, render: np.ndarray, valid: np.ndarray,
               offset: np.ndarray | None, config: AdaptationConfig,
               rng: np.random.Generator) -> dict[str, torch.Tensor] | None:
    """Forward one crop pair and its loss (None when the crops share too few map pixels to sample).
    offset: camera-crop pixel = render-crop pixel + offset (random_crop); None: the same pixels."""
    offset = np.zeros(2, int) if offset is None else np.asarray(offset, int)
    # Render pixels on the map whose camera counterpart lies inside the camera crop.
    shared = valid & shifted_into(np.ones(valid.shape, bool), offset, fill=False)
    if int(shared.sum()) < 16:
        return None
    batch = torch.from_numpy(np.stack([camera, render])[:, None].astype(np.float32) / np.float32(255.0))
    adapted, original, logits, reliability = model.maps(batch)
    with torch.no_grad():
        scores = detection_map(logits, reliability)[:, 0].numpy()
    scores = np.stack([shifted_into(scores[0], offset), scores[1]])  # both on the render crop's pixels
    xy_render = sample_correspondences(scores, shared, config.points_per_crop, rng)
    xy_camera = xy_render + offset.astype(np.float32)
    return losses_from_maps(adapted, original, torch.from_numpy(xy_camera), camera.shape, config.temperature,
                            config.negative_radius_px, config.keep_weight, torch.from_numpy(xy_render))


def train(model: AdaptedXFeat, pairs: Sequence[TrainingPair], config: AdaptationConfig,
          log: Log = print, progress: Progress | None = None) -> dict:
    """Fine-tune the model's branch on random crops of the pairs; returns the loss history (means per
    ``log_every`` iterations) and the time taken. ``progress`` is called after every iteration."""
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
        crops = random_crop(pair, config.crop_px, config.min_valid_fraction, rng, max_shift_frac=config.max_shift_frac)
        losses = train_step(model, *crops, config, rng)
        if losses is None:
            continue
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
        window.append([losses[k].item() for k in ("loss", "contrastive", "keep")])
        if iteration % log_every == 0 or iteration == config.iterations:
            mean = np.mean(window, axis=0)
            history.append({"iteration": iteration, "loss": round(float(mean[0]), 4),
                            "contrastive": round(float(mean[1]), 4), "keep": round(float(mean[2]), 4)})
            window = []
            log(f"  iteration {iteration}/{config.iterations}: loss {mean[0]:.3f} (contrastive {mean[1]:.3f}, "
                f"keep {mean[2]:.4f}), {time.perf_counter() - t0:.0f} s")
    return {"history": history, "train_s": round(time.perf_counter() - t0, 1)}


def adapt_to_map(projector, views: Sequence[CameraView], out_dir: str | Path,
                 config: AdaptationConfig | None = None, log: Log = print,
                 progress: Progress | None = None) -> dict:
    """Pairs of the views with the map's renders at their poses, fine-tuning, export to ``out_dir``; returns
    the training report (also written into the folder's manifest). What the service's adaptation job runs."""
    from app.features.adapt.export import export_adapted

    config = config or AdaptationConfig()
    _check_config(config)
    torch.set_num_threads(config.threads)
    t0 = time.perf_counter()
    pairs = view_pairs(views, projector, config.scales, log)
    pairs_s = time.perf_counter() - t0
    model = AdaptedXFeat(bundled_xfeat_net(), config.branch)
    log(f"training the {config.branch!r} branch ({sum(p.numel() for p in model.trainable_parameters())} "
        f"parameters) for {config.iterations} iterations")
    result = train(model, pairs, config, log, progress)
    report = {"views": len(views), "pairs": len(pairs), "pairs_s": round(pairs_s, 1), **result}
    export_adapted(model, Path(out_dir), config, report, log)
    return report


def train_features(kitti_dir: str | Path, frames: Sequence[int], camera_index: int, out_dir: str | Path,
                   config: AdaptationConfig | None = None, log: Log = print) -> dict:
    """``lidar-reloc train-features``: map of ``frames``' scans, views from their camera images, then
    adapt_to_map; returns the report written into the folder's manifest."""
    from app.io.kitti import KittiSequence
    from app.projection.panorama import MapProjector

    config = config or AdaptationConfig()
    _check_config(config)
    frames = list(frames)
    t0 = time.perf_counter()
    sequence = KittiSequence(kitti_dir)
    cloud, _ = sequence.build_map(frames, MapBuildConfig())
    projector = MapProjector(cloud, ProjectionConfig())
    log(f"map: {len(cloud)} points from {len(frames)} scans ({time.perf_counter() - t0:.0f} s)")
    views = kitti_views(sequence, frames, camera_index, config.camera_input)
    report = {"sequence": str(kitti_dir), "frames": frames, "camera": camera_index,
              **adapt_to_map(projector, views, out_dir, config, log)}
    log(f"done in {time.perf_counter() - t0:.0f} s")
    return report
