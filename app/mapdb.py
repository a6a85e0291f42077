"""The map database on disk: one versioned directory per map, staged in a hidden sibling, renamed into place.

Layout (format_version 2; version 1 maps, whose panoramas are zlib .npz files, are still read)::

    manifest.json            format_version, configs, backend, counts, extent, created, files (bytes, sha256)
    points/xyz.npy           (N, 3) float64 map points, in the renderer's cell order (older maps keep
                             their input order; nothing depends on it)
    points/intensity.npy     (N,) float32 raw intensity (the projector equalizes it again)
    points/covisibility.npy  (N,) int32 number of panoramas each point is visible in
    points/cells.npz,        maps with map.store_panoramas = false: the points' cell index and equalized
      render_intensity.npy   intensities (StoredMapProjector reads each render's rows)
    panoramas/poses.npy      (M, 4, 4) T_map_pano
    panoramas/NNNNNN.npz.zst image u8 (H, 4H), point_index int32 (H, 4H): an uncompressed .npz in one
                             zstd frame (absent with map.store_panoramas = false)
    panoramas/coverage.npz   valid-pixel fraction per 1-degree elevation bin
    features/*.npy           per (panorama, face): keypoints (face px), scores, descriptors, point_ids;
                             offsets (M * 4 + 1,) into them
    retrieval/               window index of the nominal camera (FAISS), vocabulary, optional PCA
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import shutil
import threading
import time
import uuid
import zipfile
from collections import deque
from collections.abc import Callable, Generator, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import zstandard

from app.caching import RecentCache
from app.checksums import file_sha256
from app.config import MapDatabaseConfig, ProjectionConfig, RetrievalConfig
from app.errors import MapDatabaseError, PointCloudError, TrajectoryError
from app.features import get_backend
from app.features.base import FeatureBackend, Features
from app.features.runtime import MANIFEST_NAME, default_threads
from app.features.runtime import MODELS_DIR as BUNDLED_DIR
from app.io.npyrows import NpyRows
from app.io.types import PointCloud, Trajectory
from app.localization.lifting import lift_to_3d
from app.projection import MapProjector, sample_poses_by_distance
from app.projection.hec import N_FACES
from app.projection.panorama import (
    PREPARED_CELLS,
    PREPARED_INTENSITY,
    StoredMapProjector,
    cell_ordered,
    exact_render_span,
)
from app.retrieval.descriptors import build_encoder, normalize_local_descriptors
from app.retrieval.index import (
    MapKeypoints,
    WindowIndex,
    build_window_index,
    load_window_index,
    sample_rows,
    save_window_index,
)
from app.retrieval.windows import crop_window, nominal_geometry, pixel_elevations_deg

FORMAT_VERSION = 2
READABLE_FORMAT_VERSIONS = (1, 2)
# Panorama files by format version: zstd reads and writes them ~2.5x faster than zlib at the same size.
PANORAMA_SUFFIX = {1: ".npz", 2: ".npz.zst"}
PANORAMA_ZSTD_LEVEL = 3


def panorama_file(k: int, format_version: int = FORMAT_VERSION) -> str:
    """Panorama k's file, relative to the database root, in a format version's naming."""
    return f"panoramas/{k:06d}{PANORAMA_SUFFIX[format_version]}"


Progress = Callable[[str, float], None]


def _no_progress(_stage: str, _fraction: float) -> None:
    return None


ELEVATION_BIN_DEG = 1.0
PANORAMA_CACHE = 16  # image and point index of the 16 most recent panoramas (~75 MB at 480 px)
WINDOW_CACHE = 48  # rendered windows of maps without stored panoramas (~1 MB each at 480 px)
KEYPOINT_CACHE_PANORAMAS = 64  # retrieval keypoints of the 64 most recent candidates (~1 MB each at 4x1024)
# Candidates' retrieval keypoints not cached yet are read this many at a time: a cold read waits on the
# disk (pread and NumPy release the GIL); 30 cold candidates 71 -> 42 ms on the 10 km map (docs/results.md).
KEYPOINT_READ_THREADS = 4

_FEATURE_ARRAYS = ("keypoints", "scores", "descriptors", "point_ids")


# ---- configs in the manifest --------------------------------------------------------------------------
def config_to_dict(config: Any) -> dict:
    return dataclasses.asdict(config)


def config_from_dict(cls: type, values: dict) -> Any:
    """Rebuild a (nested) frozen config dataclass; unknown keys are ignored, missing ones take defaults."""
    kwargs = {}
    for field in dataclasses.fields(cls):
        if field.name not in values:
            continue
        value = values[field.name]
        default = getattr(cls(), field.name)
        if dataclasses.is_dataclass(default):
            value = config_from_dict(type(default), value)
        elif isinstance(default, tuple):
            value = tuple(value)
        kwargs[field.name] = value
    return cls(**kwargs)


# ---- atomic directory writing ---------------------------------------------------------------------------
def _fsync_path(path: Path) -> None:
    flags = os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() else 0)
    descriptor = os.open(path, flags)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def publish_directory(staging: Path, out_dir: Path, overwrite: bool, fsync_staged: bool = True) -> None:
    """fsync the staged tree and rename it to out_dir; with overwrite an old one is first renamed to
    ``.<name>.old-<hex>`` and removed after (out_dir is always missing or complete)."""
    if fsync_staged:
        for path in sorted(staging.rglob("*"), key=lambda p: len(p.parts), reverse=True):
            _fsync_path(path)
        _fsync_path(staging)
    old = None
    if out_dir.exists():
        if not overwrite:
            raise MapDatabaseError("already exists (pass overwrite=True to replace it)", source=str(out_dir))
        old = out_dir.parent / f".{out_dir.name}.old-{uuid.uuid4().hex[:8]}"
        os.rename(out_dir, old)
    os.rename(staging, out_dir)
    _fsync_path(out_dir.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# ---- build ------------------------------------------------------------------------------------------------
def _check_inputs(cloud: PointCloud, trajectory: Trajectory) -> None:
    xyz = np.asarray(cloud.xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or len(xyz) == 0:
        raise PointCloudError(
            f"map cloud must be a non-empty (N, 3) array, got shape {xyz.shape}", source=cloud.source
        )
    if not np.all(np.isfinite(xyz)):
        raise PointCloudError("map cloud has NaN or infinite coordinates", source=cloud.source)
    if np.asarray(cloud.intensity).shape != (len(xyz),):
        raise PointCloudError(
            f"intensity must be ({len(xyz)},), got {np.asarray(cloud.intensity).shape}", source=cloud.source
        )
    poses = np.asarray(trajectory.poses)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) == 0:
        raise TrajectoryError(
            f"trajectory must be non-empty (N, 4, 4), got {poses.shape}", source=trajectory.source
        )
    if not np.all(np.isfinite(poses)):
        raise TrajectoryError("trajectory has NaN or infinite poses", source=trajectory.source)


def resolve_backend(name: str) -> FeatureBackend:
    """A feature backend by name (app.features.get_backend); MapDatabaseError for an unknown name."""
    try:
        return get_backend(name)
    except ValueError as error:  # unknown name
        raise MapDatabaseError(str(error), source="backend") from error


def projection_poses(trajectory: Trajectory, interval_m: float) -> np.ndarray:
    """(M, 4, 4) panorama poses: trajectory poses sampled every interval_m of travelled distance."""
    sampled = sample_poses_by_distance(trajectory, interval_m)
    return np.asarray(getattr(sampled, "poses", sampled), np.float64).reshape(-1, 4, 4)


def _elevation_grid(face_px: int, hec: bool) -> np.ndarray:
    """(H, 4H) viewing elevation of every panorama pixel centre."""
    rows, columns = np.mgrid[0:face_px, 0 : N_FACES * face_px]
    return pixel_elevations_deg(columns.ravel(), rows.ravel(), face_px, hec).reshape(rows.shape)


def _face_features(
    backend: FeatureBackend, image: np.ndarray, point_index: np.ndarray, config: MapDatabaseConfig
) -> list[tuple[Features, np.ndarray]]:
    """Features of each face with their map-point ids; keypoints that do not lift to 3D are dropped."""
    face_px = image.shape[0]
    out = []
    for face in range(N_FACES):  # four extractions per panorama
        crop = np.ascontiguousarray(image[:, face * face_px : (face + 1) * face_px])
        features = backend.extract_map(crop, config.max_keypoints_per_face)
        panorama_xy = features.keypoints.astype(np.float64) + np.array([face * face_px, 0.0])
        # Lift in panorama coordinates with wrap-around: the nearest valid pixel may be on the next face.
        ids = lift_to_3d(panorama_xy, point_index, config.lift_radius_px, wrap_x=True)
        keep = ids >= 0
        out.append((features.subset(keep), ids[keep]))
    return out


@dataclasses.dataclass(frozen=True)
class FeatureSummary:
    n_keypoints: int
    descriptor_dim: int  # stored columns (bytes for packed binary descriptors)
    descriptor_dtype: str


class _FeatureWriter:
    """Per-face features appended to raw files as they are extracted (ingest memory stays at one panorama),
    turned into ``features/*.npy`` and ``offsets.npy`` by finish()."""

    def __init__(self, directory: Path, descriptor_precision: str = "float32") -> None:
        self.directory = directory
        self._float_descriptors = np.dtype(descriptor_precision)
        directory.mkdir(parents=True, exist_ok=True)
        self._files = {name: open(directory / f"{name}.raw", "wb") for name in _FEATURE_ARRAYS}  # noqa: SIM115
        self._row_shapes: dict[str, tuple[int, ...]] = {}
        self._dtypes: dict[str, np.dtype] = {}
        self.counts: list[int] = []

    def _append(self, name: str, array: np.ndarray) -> None:
        array = np.ascontiguousarray(array)
        if len(array) == 0:  # an empty face's arrays may come without their row shape
            return
        if name not in self._dtypes:
            self._dtypes[name], self._row_shapes[name] = array.dtype, array.shape[1:]
        elif array.dtype != self._dtypes[name] or array.shape[1:] != self._row_shapes[name]:
            raise MapDatabaseError(f"feature {name} changed from {self._dtypes[name]} to {array.dtype}")
        self._files[name].write(array.tobytes())

    def add(self, faces: list[tuple[Features, np.ndarray]]) -> None:
        for features, ids in faces:
            self._append("keypoints", features.keypoints.astype(np.float32).reshape(-1, 2))
            self._append("scores", features.scores.astype(np.float32).reshape(-1))
            descriptors = features.descriptors
            if descriptors.dtype.kind == "f":  # packed binary (uint8) descriptors stay as they are
                descriptors = descriptors.astype(self._float_descriptors)
            self._append("descriptors", descriptors)
            self._append("point_ids", ids.astype(np.int64).reshape(-1))
            self.counts.append(len(features))

    def finish(self) -> FeatureSummary:
        n = int(sum(self.counts))
        for name, handle in self._files.items():
            handle.close()
            raw = self.directory / f"{name}.raw"
            if n == 0:
                raw.unlink()
                continue
            header = {
                "descr": np.lib.format.dtype_to_descr(self._dtypes[name]),
                "fortran_order": False,
                "shape": (n, *self._row_shapes[name]),
            }
            with open(self.directory / f"{name}.npy", "wb") as out, open(raw, "rb") as source:
                np.lib.format.write_array_header_1_0(out, header)
                shutil.copyfileobj(source, out, 16 * 2**20)
            raw.unlink()
        np.save(
            self.directory / "offsets.npy", np.concatenate([[0], np.cumsum(self.counts)]).astype(np.int64)
        )
        if n == 0:
            return FeatureSummary(0, 0, "none")
        return FeatureSummary(n, int(self._row_shapes["descriptors"][0]), str(self._dtypes["descriptors"]))


def _feature_readers(directory: Path) -> dict[str, NpyRows]:
    return {name: NpyRows(directory / f"{name}.npy") for name in _FEATURE_ARRAYS}


def _build_retrieval_index(features_dir: Path, n_panoramas: int, config: MapDatabaseConfig) -> WindowIndex:
    """The stored window index, encoded panorama by panorama from the written feature files."""
    readers = _feature_readers(features_dir)
    try:
        keypoints = StoredMapKeypoints(
            readers,
            np.load(features_dir / "offsets.npy"),
            n_panoramas,
            config.projection.face_px,
            config.projection.hec,
        )
        descriptors = readers["descriptors"]
        retrieval = config.retrieval
        # The vocabulary's sample as train_vocabulary draws it (raw rows: build_encoder normalizes them once).
        sample = descriptors.take(
            sample_rows(len(descriptors), retrieval.kmeans_max_training_points, retrieval.seed)
        )
        encoder = build_encoder(retrieval.descriptor, retrieval, sample)
        geometry = nominal_geometry(config.projection.face_px, config.projection.hec, retrieval)
        return build_window_index(keypoints, geometry, encoder, retrieval.pca_dim, retrieval.index_precision)
    finally:
        for reader in readers.values():
            reader.close()


def panorama_file_bytes(**arrays: np.ndarray) -> bytes:
    """Arrays as an uncompressed .npz compressed whole by zstd: a panorama file's bytes (format 2)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
        for name, array in arrays.items():
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
    return zstandard.ZstdCompressor(level=PANORAMA_ZSTD_LEVEL).compress(buffer.getbuffer())


def save_panorama_arrays(path: Path, **arrays: np.ndarray) -> None:
    """A panorama file (``NNNNNN.npz.zst``, format 2) of the arrays."""
    Path(path).write_bytes(panorama_file_bytes(**arrays))


def load_panorama_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of a panorama file (format 2 ``.npz.zst`` or format 1 ``.npz``), read-only."""
    path = Path(path)
    if path.name.endswith(".zst"):
        source: Any = io.BytesIO(zstandard.ZstdDecompressor().decompress(path.read_bytes()))
    else:
        source = path
    with np.load(source) as data:
        arrays = {name: data[name] for name in data.files}
    for array in arrays.values():
        array.setflags(write=False)  # shared between callers
    return arrays


def histogram_bins(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """The bin np.histogram(values, edges) counts each value in (last edge inclusive), -1 outside: counting
    a fixed grid's values per frame is then one bincount instead of a search per value."""
    values = np.asarray(values)
    out = np.searchsorted(edges, values, side="right") - 1
    out[values == edges[-1]] = len(edges) - 2
    out[(values < edges[0]) | (values > edges[-1]) | np.isnan(values)] = -1
    return out


def distinct_ids(ids: np.ndarray, slot: np.ndarray) -> np.ndarray:
    """The distinct values of ``ids`` (non-negative, < len(slot)), in no particular order, without a sort.

    ``slot`` is scratch space reused across calls: each id's entry ends up holding one position it occurs
    at (whichever write lands last), and exactly that position keeps the id."""
    positions = np.arange(len(ids), dtype=slot.dtype)
    slot[ids] = positions
    return ids[slot[ids] == positions]


class _Staging:
    def __init__(
        self,
        root: Path,
        n_points: int,
        face_px: int,
        hec: bool,
        descriptor_precision: str = "float32",
    ) -> None:
        self.root = root
        self.covisibility = np.zeros(n_points, np.int64)
        # The last pixel slot that wrote each point: a panorama's distinct points without sorting its ids.
        self._slot = np.zeros(n_points, np.int32)
        self.bins = np.arange(-90.0, 90.0 + ELEVATION_BIN_DEG, ELEVATION_BIN_DEG)
        self._pixel_bin = histogram_bins(_elevation_grid(face_px, hec), self.bins)
        self.pixels_per_bin = self._bin_counts(np.ones(self._pixel_bin.shape, bool))
        self.valid_per_bin = np.zeros(len(self.bins) - 1, np.float64)
        (root / "panoramas").mkdir(parents=True)
        self.features = _FeatureWriter(root / "features", descriptor_precision)

    def add(self, k: int, record: IngestedPanorama) -> None:
        if record.file_bytes is not None:
            (self.root / panorama_file(k)).write_bytes(record.file_bytes)
        valid = record.point_index >= 0
        self.covisibility[distinct_ids(record.point_index[valid], self._slot)] += 1
        self.valid_per_bin += self._bin_counts(valid)
        self.features.add(record.faces)

    def _bin_counts(self, mask: np.ndarray) -> np.ndarray:
        bins = self._pixel_bin[mask]
        return np.bincount(bins[bins >= 0], minlength=len(self.bins) - 1).astype(np.float64)

    def coverage(self) -> tuple[np.ndarray, np.ndarray]:
        n_panoramas = max(1, len(self.features.counts) // N_FACES)
        with np.errstate(invalid="ignore", divide="ignore"):
            fraction = np.where(
                self.pixels_per_bin > 0, self.valid_per_bin / (self.pixels_per_bin * n_panoramas), 0.0
            )
        return self.bins, fraction


def map_keypoints_from_arrays(
    keypoints: np.ndarray, descriptors: np.ndarray, offsets: np.ndarray, face_px: int, hec: bool
) -> MapKeypoints:
    """Panorama-coordinate keypoints (column = face * face_px + x) of stored per-face features."""
    n_slices = len(offsets) - 1
    face = np.repeat(np.arange(n_slices) % N_FACES, np.diff(offsets))
    columns = keypoints[:, 0].astype(np.float64) + face * face_px
    rows = keypoints[:, 1].astype(np.float64)
    elevations = pixel_elevations_deg(columns, rows, face_px, hec)
    return MapKeypoints(
        columns, elevations, normalize_local_descriptors(descriptors), offsets[::N_FACES].copy()
    )


@dataclasses.dataclass(frozen=True)
class IngestedPanorama:
    """What ingest keeps of one panorama, made in the ingest thread that renders it."""

    image: np.ndarray  # uint8 (H, 4H)
    point_index: np.ndarray  # int32 (H, 4H), -1 empty
    file_bytes: bytes | None  # the panorama's file; None where the map renders its panoramas
    faces: list[tuple[Features, np.ndarray]]  # per face: features and their map-point ids


@dataclasses.dataclass
class PanoramaMaker:
    """Renders, describes and encodes the panorama at a pose: ingest's work per panorama."""

    projector: MapProjector
    backend: FeatureBackend
    config: MapDatabaseConfig

    def __call__(self, pose: np.ndarray) -> IngestedPanorama:
        panorama = self.projector.project_panorama(pose)
        point_index = panorama.point_index.astype(np.int32)
        faces = _face_features(self.backend, panorama.image, panorama.point_index, self.config)
        file_bytes = None
        if self.config.store_panoramas:
            file_bytes = panorama_file_bytes(image=panorama.image, point_index=point_index)
        return IngestedPanorama(panorama.image, point_index, file_bytes, faces)


def ordered_map(
    function: Callable[[Any], Any], items: Iterable[Any], threads: int
) -> Generator[Any, None, None]:
    """function(item) for each item, in order, with up to ``threads`` computed ahead of the one consumed
    (threads: the extractor, zlib, zstd, OpenCV and the large NumPy operations release the GIL)."""
    if threads <= 1:
        yield from map(function, items)
        return
    with ThreadPoolExecutor(threads, thread_name_prefix="ingest") as pool:
        pending: deque[Future] = deque()
        for item in items:
            pending.append(pool.submit(function, item))
            if len(pending) > threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def default_panorama_threads() -> int:
    return min(default_threads(), 4)


def build_map_database(
    cloud: PointCloud,
    trajectory: Trajectory,
    out_dir: Path,
    config: MapDatabaseConfig | None = None,
    progress: Progress | None = None,
    *,
    backend: FeatureBackend | None = None,
    overwrite: bool = False,
    panorama_threads: int | None = None,
    on_panorama: Callable[[int, np.ndarray], None] | None = None,
) -> MapDatabase:
    """Project the map into panoramas along the trajectory, extract and lift features, index them, and
    write it all atomically to out_dir, calling progress(stage, fraction) as it goes. ``panorama_threads``
    panoramas are projected and extracted at once (None: the cores, at most 4); the files are the same.
    ``on_panorama(k, image)`` sees each panorama image as it is made (previews without reading it back)."""
    config = config or MapDatabaseConfig()
    out_dir = Path(out_dir)
    report = progress or _no_progress
    _check_inputs(cloud, trajectory)
    if out_dir.exists() and not overwrite:
        raise MapDatabaseError("already exists (pass overwrite=True to replace it)", source=str(out_dir))
    backend = backend or resolve_backend(config.backend)

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging_dir = out_dir.parent / f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    staging_dir.mkdir()
    try:
        report("sampling", 0.0)
        poses = projection_poses(trajectory, config.projection.interval_m)
        # Points are stored in the renderer's cell order: a view's points then lie in a few runs of rows
        # (cold lifting reads) and a map that renders its panoramas reads a few runs per render.
        renders = not config.store_panoramas
        cloud = cell_ordered(cloud)
        projector = MapProjector(cloud, config.projection)
        staging = _Staging(
            staging_dir,
            len(cloud),
            config.projection.face_px,
            config.projection.hec,
            config.descriptor_precision,
        )
        maker = PanoramaMaker(projector, backend, config)
        records = ordered_map(maker, poses, panorama_threads or default_panorama_threads())
        with contextlib.closing(records):  # a failure stops the workers before the staging is removed
            for k, record in enumerate(records):
                staging.add(k, record)
                if on_panorama is not None:
                    on_panorama(k, record.image)
                report("panoramas", (k + 1) / len(poses))
        summary = staging.features.finish()
        if summary.n_keypoints == 0:
            raise MapDatabaseError("no feature of any panorama lifts to a map point", source=cloud.source)
        report("retrieval_index", 0.0)
        index = _build_retrieval_index(staging_dir / "features", len(poses), config)
        report("retrieval_index", 1.0)
        report("writing", 0.0)
        _write_arrays(staging_dir, cloud, staging, poses, index)
        if renders:
            projector.save_prepared(staging_dir / "points")
        feature_model = carry_model_folder(staging_dir, getattr(backend, "model_dir", None))
        points = _PointsSummary.of_cloud(cloud)
        manifest = _manifest(staging_dir, config, backend, points, poses, summary, feature_model)
        (staging_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))
        publish_directory(staging_dir, out_dir, overwrite)
    except BaseException:
        shutil.rmtree(staging_dir, ignore_errors=True)
        raise
    report("done", 1.0)
    return MapDatabase.load(out_dir, verify=False)


def _write_arrays(root: Path, cloud: PointCloud, staging: _Staging, poses: np.ndarray, index) -> None:
    """Everything but the features (written as they were extracted) and the manifest."""
    (root / "points").mkdir()
    np.save(root / "points" / "xyz.npy", np.asarray(cloud.xyz, np.float64))
    np.save(root / "points" / "intensity.npy", np.asarray(cloud.intensity, np.float32))
    np.save(root / "points" / "covisibility.npy", staging.covisibility.astype(np.int32))
    np.save(root / "panoramas" / "poses.npy", poses)
    edges, coverage = staging.coverage()
    np.savez(root / "panoramas" / "coverage.npz", edges=edges, coverage=coverage)
    save_window_index(index, root / "retrieval")


@dataclasses.dataclass(frozen=True)
class _PointsSummary:
    n_points: int
    extent: dict
    source: str

    @classmethod
    def of_cloud(cls, cloud: PointCloud) -> _PointsSummary:
        xyz = np.asarray(cloud.xyz)
        return cls(len(xyz), {"min": xyz.min(axis=0).tolist(), "max": xyz.max(axis=0).tolist()}, cloud.source)


def _manifest(
    root: Path,
    config: MapDatabaseConfig,
    backend: FeatureBackend,
    points: _PointsSummary,
    poses,
    features: FeatureSummary,
    feature_model: dict | None = None,
) -> dict:
    files = {}
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        files[path.relative_to(root).as_posix()] = {"bytes": path.stat().st_size, "sha256": file_sha256(path)}
    return {
        "format_version": FORMAT_VERSION,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "configs": {"map_database": config_to_dict(config)},
        "backend": backend.name,
        "descriptor_dim": features.descriptor_dim,
        "descriptor_dtype": features.descriptor_dtype,
        "n_points": points.n_points,
        "n_panoramas": len(poses),
        "n_keypoints": features.n_keypoints,
        "extent": points.extent,
        "source": points.source,
        "files": files,
        **({"feature_model": feature_model} if feature_model else {}),
    }


# ---- re-extraction with another model ---------------------------------------------------------------------
MODELS_DIR = "models"


def _link_or_copy(source: Path, target: Path) -> None:
    """Hard link (map files are written once and never changed in place, so sharing the inode is safe)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def carry_model_folder(staging_dir: Path, model_dir: Path | None) -> dict | None:
    """Copy a non-bundled model folder to ``models/<manifest SHA-256[:12]>/`` of the staged database; its
    ``feature_model`` entry (None: bundled). Content-named, so a cached session's path is never reused."""
    if model_dir is None or Path(model_dir).resolve() == BUNDLED_DIR.resolve():
        return None
    model_dir = Path(model_dir)
    model_sha = file_sha256(model_dir / MANIFEST_NAME)
    relative = f"{MODELS_DIR}/{model_sha[:12]}"
    shutil.copytree(model_dir, staging_dir / relative)
    return {"path": relative, "manifest_sha256": model_sha}


def _carry_panorama(database: MapDatabase, k: int, staging_dir: Path) -> None:
    """Panorama k's file into the staged database: linked, or rewritten when it is an older format's."""
    source = database.panorama_path(k)
    target = staging_dir / panorama_file(k)
    if database.format_version == FORMAT_VERSION:
        _link_or_copy(source, target)
    else:
        save_panorama_arrays(target, **load_panorama_arrays(source))


def refeature_map_database(
    database: MapDatabase,
    out_dir: Path,
    backend: FeatureBackend,
    model_dir: Path | None = None,
    progress: Progress | None = None,
) -> MapDatabase:
    """A new database at ``out_dir``: ``database``'s points and panoramas, features and index from
    ``backend``, carrying ``model_dir`` (carry_model_folder)."""
    out_dir = Path(out_dir)
    report = progress or _no_progress
    if out_dir.exists():
        raise MapDatabaseError("already exists", source=str(out_dir))
    config = database.config
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging_dir = out_dir.parent / f".{out_dir.name}.tmp-{uuid.uuid4().hex[:8]}"
    staging_dir.mkdir()
    try:
        for name in (
            "points/xyz.npy",
            "points/intensity.npy",
            "points/covisibility.npy",
            "panoramas/poses.npy",
            "panoramas/coverage.npz",
            f"points/{PREPARED_CELLS}",
            f"points/{PREPARED_INTENSITY}",
        ):
            if (database.root / name).is_file():  # the prepared-render files: maps that render only
                _link_or_copy(database.root / name, staging_dir / name)
        writer = _FeatureWriter(staging_dir / "features", config.descriptor_precision)

        def describe(k: int) -> list[tuple[Features, np.ndarray]]:
            image, point_index = database.panorama_image(k), database.panorama_point_index(k)
            return _face_features(backend, image, point_index, config)

        described = ordered_map(describe, range(database.n_panoramas), default_panorama_threads())
        for k, faces in enumerate(described):
            if config.store_panoramas:
                _carry_panorama(database, k, staging_dir)
            writer.add(faces)
            report("panoramas", (k + 1) / database.n_panoramas)
        summary = writer.finish()
        if summary.n_keypoints == 0:
            raise MapDatabaseError(
                "no feature of any panorama lifts to a map point", source=str(database.root)
            )
        report("retrieval_index", 0.0)
        index = _build_retrieval_index(staging_dir / "features", database.n_panoramas, config)
        report("retrieval_index", 1.0)
        report("writing", 0.0)
        save_window_index(index, staging_dir / "retrieval")
        feature_model = carry_model_folder(staging_dir, model_dir)
        points = _PointsSummary(
            database.manifest["n_points"],
            database.manifest["extent"],
            str(database.manifest.get("source", database.root)),
        )
        manifest = _manifest(
            staging_dir, config, backend, points, database.panorama_poses, summary, feature_model
        )
        (staging_dir / "manifest.json").write_text(json.dumps(manifest, indent=2))
        publish_directory(staging_dir, out_dir, overwrite=False)
    except BaseException:
        shutil.rmtree(staging_dir, ignore_errors=True)
        raise
    report("done", 1.0)
    return MapDatabase.load(out_dir, verify=False)


# ---- load -------------------------------------------------------------------------------------------------
_read_pool: ThreadPoolExecutor | None = None
_read_pool_lock = threading.Lock()


def keypoint_read_pool() -> ThreadPoolExecutor:
    """The process's pool for candidate reads (shared by every map and request: a bounded number of reads)."""
    global _read_pool
    with _read_pool_lock:
        if _read_pool is None:
            _read_pool = ThreadPoolExecutor(KEYPOINT_READ_THREADS, thread_name_prefix="keypoint-read")
        return _read_pool


class MapDatabase:
    """A map database opened from disk: poses, offsets and the window index resident; points, features and
    panoramas read per request (NpyRows, npz) into small bounded caches."""

    def __init__(self, root: Path, manifest: dict) -> None:
        self.root = Path(root)
        self.manifest = manifest
        self.config: MapDatabaseConfig = config_from_dict(
            MapDatabaseConfig, manifest["configs"]["map_database"]
        )
        self._lock = threading.Lock()
        self._map_keypoints: StoredMapKeypoints | None = None
        self._stored_index: WindowIndex | None = None
        self._projector = None
        self._panorama_cache = RecentCache(PANORAMA_CACHE)
        self._window_cache = RecentCache(WINDOW_CACHE)
        self._keypoint_points_cache = RecentCache(KEYPOINT_CACHE_PANORAMAS)
        try:
            # Arrays that grow with the map are read per request (NpyRows): serving memory follows use.
            self.points_xyz = NpyRows(self.root / "points" / "xyz.npy")
            self.points_intensity = NpyRows(self.root / "points" / "intensity.npy")
            self.covisibility = NpyRows(self.root / "points" / "covisibility.npy")
            self.panorama_poses = np.load(self.root / "panoramas" / "poses.npy")
            with np.load(self.root / "panoramas" / "coverage.npz") as coverage:
                self.elevation_coverage = (coverage["edges"], coverage["coverage"])
            self._features = _feature_readers(self.root / "features")
            self._offsets = np.load(self.root / "features" / "offsets.npy")
        except (OSError, ValueError, KeyError) as error:
            raise MapDatabaseError(f"corrupt map database: {error}", source=str(root)) from error
        self._check_consistency()

    @classmethod
    def load(cls, root: Path, verify: bool = True) -> MapDatabase:
        """Open a map database (MapDatabaseError: missing, unknown version, corrupt); verify: SHA-256s too."""
        root = Path(root)
        manifest_path = root / "manifest.json"
        if not manifest_path.is_file():
            raise MapDatabaseError("no manifest.json: not a map database", source=str(root))
        try:
            manifest = json.loads(manifest_path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise MapDatabaseError(f"manifest.json is unreadable: {error}", source=str(root)) from error
        version = manifest.get("format_version") if isinstance(manifest, dict) else None
        if version not in READABLE_FORMAT_VERSIONS:
            readable = ", ".join(map(str, READABLE_FORMAT_VERSIONS))
            raise MapDatabaseError(
                f"unsupported format_version {version!r} (this build reads {readable})", source=str(root)
            )
        for name, entry in manifest.get("files", {}).items():
            path = root / name  # each file's error names the file itself (the service shows it relative)
            if not path.is_file():
                raise MapDatabaseError("missing (manifest.json lists it)", source=str(path))
            if path.stat().st_size != entry["bytes"]:
                raise MapDatabaseError(
                    f"has {path.stat().st_size} bytes, manifest.json records {entry['bytes']}",
                    source=str(path),
                )
            if verify and file_sha256(path) != entry["sha256"]:
                raise MapDatabaseError("does not match its checksum in manifest.json", source=str(path))
        return cls(root, manifest)

    def _check_consistency(self) -> None:
        n_points, n_panoramas = self.manifest["n_points"], self.manifest["n_panoramas"]
        problems = []
        if self.points_xyz.shape != (n_points, 3) or self.covisibility.shape != (n_points,):
            problems.append(f"points arrays do not hold {n_points} points")
        if self.panorama_poses.shape != (n_panoramas, 4, 4):
            problems.append(f"poses are {self.panorama_poses.shape}, expected ({n_panoramas}, 4, 4)")
        offsets = self._offsets
        n_keypoints = len(self._features["keypoints"])
        if len(offsets) != n_panoramas * N_FACES + 1 or offsets[-1] != n_keypoints:
            problems.append("feature offsets do not match the feature arrays")
        if any(len(array) != n_keypoints for array in self._features.values()):
            problems.append("feature arrays differ in length")
        if problems:
            raise MapDatabaseError("corrupt map database: " + "; ".join(problems), source=str(self.root))

    # ---- contract accessors ------------------------------------------------------------------------------
    @property
    def n_panoramas(self) -> int:
        return int(self.manifest["n_panoramas"])

    @property
    def face_px(self) -> int:
        return int(self.config.projection.face_px)

    @property
    def hec(self) -> bool:
        return bool(self.config.projection.hec)

    @property
    def projection_config(self) -> ProjectionConfig:
        return self.config.projection

    @property
    def retrieval_config(self) -> RetrievalConfig:
        return self.config.retrieval

    @property
    def backend_name(self) -> str:
        return str(self.manifest["backend"])

    @property
    def feature_model_dir(self) -> Path | None:
        """The model folder the features were extracted with, when it is not the bundled one."""
        entry = self.manifest.get("feature_model")
        return None if not entry else self.root / str(entry["path"])

    def _check_panorama(self, k: int) -> int:
        if not 0 <= int(k) < self.n_panoramas:
            raise MapDatabaseError(f"panorama {k} outside 0..{self.n_panoramas - 1}", source=str(self.root))
        return int(k)

    @property
    def format_version(self) -> int:
        return int(self.manifest["format_version"])

    def panorama_path(self, k: int) -> Path:
        """Panorama k's file (maps with map.store_panoramas = false have none)."""
        return self.root / panorama_file(self._check_panorama(k), self.format_version)

    def _panorama_file(self, k: int, name: str) -> np.ndarray:
        """One array of panorama k, from a small LRU cache (queries keep coming back to the same few)."""
        k = self._check_panorama(k)
        read = self._read_panorama if self.config.store_panoramas else self._render_panorama
        return self._panorama_cache.get(k, lambda: read(k))[name]

    def _render_panorama(self, k: int) -> dict[str, np.ndarray]:
        """Panorama k of a map without stored panoramas: rendered as at ingest, from the stored points."""
        panorama = self.projector().project_panorama(self.panorama_poses[k])
        arrays = {"image": panorama.image, "point_index": panorama.point_index.astype(np.int32)}
        for array in arrays.values():
            array.setflags(write=False)  # shared between callers
        return arrays

    def _read_panorama(self, k: int) -> dict[str, np.ndarray]:
        path = self.panorama_path(k)
        try:
            arrays = load_panorama_arrays(path)
            return {name: arrays[name] for name in ("image", "point_index")}
        except (OSError, ValueError, KeyError, EOFError, zstandard.ZstdError) as error:
            raise MapDatabaseError(f"panorama {k} is unreadable: {error}", source=str(path)) from error

    def panorama_window(self, k: int, x0: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """(image, point_index) of columns [x0, x0 + width) of panorama k (mod its width), all rows. A map
        that renders its panoramas renders only the window (the full render's pixels, ~1/3 of the work)
        unless the whole panorama is cached."""
        k = self._check_panorama(k)
        whole = exact_render_span((x0, width), self.config.projection) is None  # costs a whole render
        if self.config.store_panoramas or whole or not self._panorama_cache.missing([k]):
            return (
                crop_window(self.panorama_image(k), x0, width),
                crop_window(self.panorama_point_index(k), x0, width),
            )
        x0 = int(x0) % (N_FACES * self.face_px)
        arrays = self._window_cache.get((k, x0, int(width)), lambda: self._render_window(k, x0, int(width)))
        return arrays["image"], arrays["point_index"]

    def _render_window(self, k: int, x0: int, width: int) -> dict[str, np.ndarray]:
        panorama = self.projector().project_panorama(self.panorama_poses[k], (x0, width))
        arrays = {
            "image": crop_window(panorama.image, x0, width),
            "point_index": crop_window(panorama.point_index, x0, width).astype(np.int32),
        }
        for array in arrays.values():
            array.setflags(write=False)  # shared between callers
        return arrays

    def panorama_image(self, k: int) -> np.ndarray:
        """uint8 (H, 4H) panorama k."""
        return self._panorama_file(k, "image")

    def panorama_point_index(self, k: int) -> np.ndarray:
        """int32 (H, 4H) map-point index of every pixel of panorama k (-1 empty)."""
        return self._panorama_file(k, "point_index")

    def face_features(self, k: int, face: int) -> tuple[Features, np.ndarray]:
        """(Features in face pixel coordinates, point_ids int64) of face 0..3 of panorama k."""
        if not 0 <= int(face) < N_FACES:
            raise MapDatabaseError(f"face {face} outside 0..{N_FACES - 1}", source=str(self.root))
        slot = self._check_panorama(k) * N_FACES + int(face)
        return self._feature_rows(int(self._offsets[slot]), int(self._offsets[slot + 1]))

    def _feature_rows(self, start: int, stop: int) -> tuple[Features, np.ndarray]:
        f = self._features
        try:
            descriptors = f["descriptors"].rows(start, stop)
            if descriptors.dtype == np.float16:  # stored at half precision; backends take float32
                descriptors = descriptors.astype(np.float32)
            features = Features(f["keypoints"].rows(start, stop), f["scores"].rows(start, stop), descriptors)
            return features, f["point_ids"].rows(start, stop)
        except OSError as error:
            raise MapDatabaseError(
                f"feature arrays are unreadable: {error}", source=str(self.root)
            ) from error

    def panorama_features(self, k: int) -> tuple[Features, np.ndarray]:
        """All four faces' features of panorama k in panorama pixel coordinates, with point ids."""
        k = self._check_panorama(k)
        offsets = self._offsets[k * N_FACES : (k + 1) * N_FACES + 1]
        features, point_ids = self._feature_rows(int(offsets[0]), int(offsets[-1]))
        keypoints = features.keypoints.astype(np.float32)
        keypoints[:, 0] += np.repeat(np.arange(N_FACES), np.diff(offsets)) * self.face_px
        return Features(keypoints, features.scores, features.descriptors), point_ids

    def panorama_keypoint_points(self, k: int, rows: np.ndarray | None = None) -> np.ndarray:
        """(n, 3) float64 map point of each stored keypoint of panorama k, in the row order of
        ``map_keypoints().of_panorama(k)``, or of those ``rows`` of it (NaN where a keypoint has no point);
        the most recent KEYPOINT_CACHE_PANORAMAS panoramas' kept (their point rows are scattered reads)."""
        k = self._check_panorama(k)
        points = self._keypoint_points_cache.get(k, lambda: self._read_keypoint_points(k))
        return points if rows is None else points[np.asarray(rows, np.int64)]

    def _read_keypoint_points(self, k: int) -> np.ndarray:
        start, stop = int(self._offsets[k * N_FACES]), int(self._offsets[(k + 1) * N_FACES])
        try:
            point_ids = np.asarray(self._features["point_ids"].rows(start, stop), np.int64)
            points = np.full((len(point_ids), 3), np.nan)
            valid = point_ids >= 0
            if np.any(valid):
                points[valid] = self.points_xyz.take(point_ids[valid])
        except OSError as error:
            raise MapDatabaseError(
                f"feature arrays are unreadable: {error}", source=str(self.root)
            ) from error
        points.setflags(write=False)  # shared between callers
        return points

    def projector(self):
        """MapProjector over the stored cloud (built once): reading each render's points from the files
        where the map was stored for it (StoredMapProjector), else holding the whole cloud."""
        with self._lock:
            if self._projector is None and (self.root / "points" / PREPARED_CELLS).is_file():
                self._projector = StoredMapProjector(
                    self.points_xyz, self.root / "points", self.config.projection
                )
            if self._projector is None:
                cloud = PointCloud(
                    np.asarray(self.points_xyz), np.asarray(self.points_intensity), source=str(self.root)
                )
                self._projector = MapProjector(cloud, self.config.projection)
            return self._projector

    # ---- what app.retrieval reads --------------------------------------------------------------------------
    def map_keypoints(self) -> StoredMapKeypoints:
        with self._lock:
            if self._map_keypoints is None:
                self._map_keypoints = StoredMapKeypoints(
                    self._features, self._offsets, self.n_panoramas, self.face_px, self.hec
                )
            return self._map_keypoints

    def stored_window_index(self) -> WindowIndex:
        with self._lock:
            if self._stored_index is None:
                self._stored_index = load_window_index(self.root / "retrieval")
            return self._stored_index

    @property
    def retrieval_index(self) -> WindowIndex:
        """The stored window index (nominal camera); Retriever derives others from the features."""
        return self.stored_window_index()


class StoredMapKeypoints:
    """Retrieval's per-panorama keypoints (app.retrieval.index.PanoramaKeypoints) read from the feature
    files on demand, the most recent KEYPOINT_CACHE_PANORAMAS kept (a query asks for <= top_k of them)."""

    def __init__(
        self, rows: dict[str, NpyRows], offsets: np.ndarray, n_panoramas: int, face_px: int, hec: bool
    ) -> None:
        self._rows = rows
        self._offsets = offsets
        self._n_panoramas = int(n_panoramas)
        self._face_px, self._hec = int(face_px), bool(hec)
        self._cache = RecentCache(KEYPOINT_CACHE_PANORAMAS)

    @property
    def n_panoramas(self) -> int:
        return self._n_panoramas

    @property
    def descriptor_dim(self) -> int:
        stored = self._rows["descriptors"]
        return int(stored.shape[1]) * (8 if stored.dtype == np.uint8 else 1)  # packed binary: one bit each

    def of_panorama(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not 0 <= int(k) < self._n_panoramas:
            raise MapDatabaseError(f"panorama {k} outside 0..{self._n_panoramas - 1}")
        return self._cache.get(int(k), lambda: self._read(int(k)))

    def prefetch(self, ks: Iterable[int]) -> None:
        """Read the panoramas of ks that are not cached, KEYPOINT_READ_THREADS at a time, into the cache."""
        wanted = [int(k) for k in ks]
        for k in wanted:
            if not 0 <= k < self._n_panoramas:
                raise MapDatabaseError(f"panorama {k} outside 0..{self._n_panoramas - 1}")
        missing = self._cache.missing(wanted)[: self._cache.capacity]
        if len(missing) < 2:
            return  # nothing to overlap
        for k, entry in zip(missing, keypoint_read_pool().map(self._read, missing), strict=True):
            self._cache.put(k, entry)

    def _read(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        offsets = self._offsets[k * N_FACES : (k + 1) * N_FACES + 1]
        start, stop = int(offsets[0]), int(offsets[-1])
        one = map_keypoints_from_arrays(
            self._rows["keypoints"].rows(start, stop),
            self._rows["descriptors"].rows(start, stop),
            offsets - offsets[0],
            self._face_px,
            self._hec,
        )
        entry = (one.columns, one.elevations_deg, one.descriptors)
        for array in entry:
            array.setflags(write=False)  # shared between callers
        return entry

    def descriptor_sample(self, max_count: int, seed: int) -> np.ndarray:
        stored = self._rows["descriptors"]
        return normalize_local_descriptors(stored.take(sample_rows(len(stored), max_count, seed)))
