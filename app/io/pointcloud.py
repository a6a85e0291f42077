"""Point-cloud readers and writer (PCD, PLY, LAS/LAZ, KITTI .bin, .npy/.npz); errors are PointCloudError."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.errors import PointCloudError
from app.io.types import PointCloud

# Names under which common tools store per-point intensity (PCL, KITTI converters, Ouster, CloudCompare).
INTENSITY_FIELDS = ("intensity", "reflectance", "reflectivity", "i", "scalar_intensity", "remission")
RING_FIELDS = ("ring", "laser_id", "channel")


def _pick_field(names: list[str], candidates: tuple[str, ...]) -> str | None:
    lowered = {name.lower(): name for name in names}
    for candidate in candidates:
        if candidate in lowered:
            return lowered[candidate]
    return None


def _missing_intensity(names: list[str]) -> PointCloudError:
    return PointCloudError(
        f"no intensity field (looked for {', '.join(INTENSITY_FIELDS)}; the file has {', '.join(names)})"
    )


def _from_columns(columns: Callable[[str], np.ndarray], names: list[str], source: str) -> PointCloud:
    axes = [_pick_field(names, (axis,)) for axis in ("x", "y", "z")]
    missing = [axis for axis, name in zip(("x", "y", "z"), axes, strict=True) if name is None]
    if missing:
        raise PointCloudError(f"no {'/'.join(missing)} field (the file has {', '.join(names)})")
    intensity_name = _pick_field(names, INTENSITY_FIELDS)
    if intensity_name is None:
        raise _missing_intensity(names)
    xyz = np.stack([columns(name) for name in axes if name is not None], axis=1)
    ring_name = _pick_field(names, RING_FIELDS)
    ring = None if ring_name is None else columns(ring_name).astype(np.int16)
    scan_name = _pick_field(names, ("scan_id",))
    scan_id = None if scan_name is None else columns(scan_name).astype(np.int32)
    return PointCloud(
        xyz.astype(np.float64), columns(intensity_name).astype(np.float32), ring, scan_id, source
    )


def _read_pcd(path: Path) -> PointCloud:
    import pypcd4

    pcd = pypcd4.PointCloud.from_path(path)
    names = list(pcd.fields)
    return _from_columns(lambda name: np.asarray(pcd.numpy([name]))[:, 0], names, str(path))


def _read_ply(path: Path) -> PointCloud:
    from plyfile import PlyData

    ply = PlyData.read(str(path))
    try:
        vertex = ply["vertex"]
    except KeyError:
        raise PointCloudError("no 'vertex' element") from None
    names = [prop.name for prop in vertex.properties]
    return _from_columns(lambda name: np.asarray(vertex[name]), names, str(path))


def _read_las(path: Path) -> PointCloud:
    import laspy

    las = laspy.read(str(path))
    names = list(las.point_format.dimension_names)
    if "intensity" not in names:
        raise _missing_intensity(names)
    xyz = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1)
    return PointCloud(xyz.astype(np.float64), np.asarray(las.intensity, dtype=np.float32), source=str(path))


def _from_n_by_4(array: np.ndarray, source: str) -> PointCloud:
    if array.ndim != 2 or array.shape[1] != 4:
        raise PointCloudError(f"expected an N×4 array (x, y, z, intensity), got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.number):
        raise PointCloudError(f"expected a numeric array, got dtype {array.dtype}")
    return PointCloud(array[:, :3].astype(np.float64), array[:, 3].astype(np.float32), source=source)


def _read_kitti_bin(path: Path) -> PointCloud:
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise PointCloudError(f"size {raw.size * 4} bytes is not a whole number of float32 x,y,z,i rows")
    return _from_n_by_4(raw.reshape(-1, 4), str(path))


def _read_npy(path: Path) -> PointCloud:
    return _from_n_by_4(np.load(path, allow_pickle=False), str(path))


def _read_npz(path: Path) -> PointCloud:
    with np.load(path, allow_pickle=False) as archive:
        keys = list(archive.keys())
        if "xyz" in keys and "intensity" in keys:
            xyz, intensity = archive["xyz"], archive["intensity"]
            if xyz.ndim != 2 or xyz.shape[1] != 3 or intensity.shape != (xyz.shape[0],):
                raise PointCloudError(f"'xyz' {xyz.shape} and 'intensity' {intensity.shape} do not match")
            ring = archive["ring"].astype(np.int16) if "ring" in keys else None
            return PointCloud(xyz.astype(np.float64), intensity.astype(np.float32), ring, None, str(path))
        key = "points" if "points" in keys else (keys[0] if len(keys) == 1 else None)
        if key is None:
            raise PointCloudError(f"expected one N×4 array, 'points', or 'xyz'+'intensity'; found {keys}")
        return _from_n_by_4(archive[key], str(path))


_READERS: dict[str, Callable[[Path], PointCloud]] = {
    ".pcd": _read_pcd,
    ".ply": _read_ply,
    ".las": _read_las,
    ".laz": _read_las,
    ".bin": _read_kitti_bin,
    ".npy": _read_npy,
    ".npz": _read_npz,
}


def read_point_cloud(path: str | Path) -> PointCloud:
    """A cloud with intensity by extension: .pcd, .ply, .las/.laz, KITTI .bin (float32 x y z reflectance),
    .npy (N×4), .npz (one N×4 array, or 'xyz' + 'intensity' [+ 'ring']); keeps ring/scan_id."""
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise PointCloudError(
            f"unsupported point-cloud format '{path.suffix}' (expected one of {', '.join(_READERS)})",
            source=str(path),
        )
    if not path.is_file():
        raise PointCloudError("file not found", source=str(path))
    try:
        cloud = reader(path)
    except PointCloudError as error:
        raise PointCloudError(str(error), source=str(path)) from error
    except Exception as error:
        raise PointCloudError(
            f"unreadable {path.suffix} file ({type(error).__name__}: {error})", source=str(path)
        ) from error
    return validate_point_cloud(cloud, str(path))


def point_cloud_extent(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(min xyz, max xyz) of a cloud file: LAS/LAZ from the header, .bin/.npy memory-mapped, others read."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in (".las", ".laz"):
            import laspy

            with laspy.open(str(path)) as reader:
                header = reader.header
                if header.point_count == 0:
                    raise PointCloudError("the point cloud is empty")
                low, high = np.asarray(header.mins, np.float64), np.asarray(header.maxs, np.float64)
        elif suffix in (".bin", ".npy"):
            if suffix == ".bin":
                if path.stat().st_size % 16:
                    raise PointCloudError(
                        f"size {path.stat().st_size} bytes is not a whole number of float32 x,y,z,i rows"
                    )
                xyz = np.memmap(path, dtype=np.float32, mode="r").reshape(-1, 4)[:, :3]
            else:
                array = np.load(path, mmap_mode="r", allow_pickle=False)
                if array.ndim != 2 or array.shape[1] != 4 or not np.issubdtype(array.dtype, np.number):
                    raise PointCloudError(f"expected an N×4 numeric array, got {array.shape} {array.dtype}")
                xyz = array[:, :3]
            if len(xyz) == 0:
                raise PointCloudError("the point cloud is empty")
            low, high = np.asarray(xyz.min(axis=0), np.float64), np.asarray(xyz.max(axis=0), np.float64)
        else:
            cloud = read_point_cloud(path)
            return cloud.xyz.min(axis=0), cloud.xyz.max(axis=0)
    except PointCloudError as error:
        raise PointCloudError(str(error), source=str(path)) from error
    except Exception as error:
        raise PointCloudError(
            f"unreadable {path.suffix} file ({type(error).__name__}: {error})", source=str(path)
        ) from error
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise PointCloudError("the point cloud has non-finite coordinates", source=str(path))
    return low, high


def validate_point_cloud(cloud: PointCloud, source: str) -> PointCloud:
    """The cloud with canonical dtypes; PointCloudError if empty, not (N, 3) / (N,), or not finite."""
    xyz = np.asarray(cloud.xyz)
    intensity = np.asarray(cloud.intensity)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise PointCloudError(f"coordinates must be (N, 3), got {xyz.shape}", source=source)
    n_points = xyz.shape[0]
    if n_points == 0:
        raise PointCloudError("the cloud is empty (0 points)", source=source)
    if intensity.shape != (n_points,):
        raise PointCloudError(f"intensity must be ({n_points},), got {intensity.shape}", source=source)
    for name, extra in (("ring", cloud.ring), ("scan_id", cloud.scan_id)):
        if extra is not None and np.shape(extra) != (n_points,):
            raise PointCloudError(f"{name} must be ({n_points},), got {np.shape(extra)}", source=source)
    xyz = xyz.astype(np.float64, copy=False)
    intensity = intensity.astype(np.float32, copy=False)
    for name, values in (("coordinates", xyz), ("intensities", intensity)):
        bad = ~np.isfinite(values)
        if bad.any():
            bad_points = np.flatnonzero(bad.reshape(n_points, -1).any(axis=1))
            raise PointCloudError(
                f"{bad_points.size} point(s) have NaN/Inf {name} (first at index {bad_points[0]})",
                source=source,
            )
    return PointCloud(xyz, intensity, cloud.ring, cloud.scan_id, cloud.source or source)


def write_pcd(path: str | Path, cloud: PointCloud, encoding: str = "binary") -> None:
    """PCD with x y z (float64 keeps georeferenced mm), intensity float32 [ring int16] [scan_id int32]."""
    import pypcd4

    try:
        pcd_encoding = pypcd4.Encoding(encoding)
    except ValueError:
        raise PointCloudError(f"unknown PCD encoding '{encoding}'", source=str(path)) from None
    columns: list[np.ndarray] = [cloud.xyz[:, 0], cloud.xyz[:, 1], cloud.xyz[:, 2], cloud.intensity]
    fields = ["x", "y", "z", "intensity"]
    types: list[type] = [np.float64, np.float64, np.float64, np.float32]
    for name, extra, dtype in (("ring", cloud.ring, np.int16), ("scan_id", cloud.scan_id, np.int32)):
        if extra is not None:
            columns.append(extra)
            fields.append(name)
            types.append(dtype)
    pcd = pypcd4.PointCloud.from_points(
        [np.asarray(c, dtype=t) for c, t in zip(columns, types, strict=True)], fields, types
    )
    pcd.save(Path(path), encoding=pcd_encoding)
