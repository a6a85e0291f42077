"""The on-disk map database: round trip, lifting, covisibility, atomic writes, version and corruption checks.

The map is a constructed street (two textured walls and a textured ground) projected at three poses with
small faces, so a build takes a few seconds with OpenCV SIFT.
"""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from app.config import MapDatabaseConfig, ProjectionConfig, RetrievalConfig
from app.errors import MapDatabaseError, PointCloudError, TrajectoryError
from app.features.classical import OpenCVBackend
from app.io.npyrows import NpyRows
from app.io.types import PinholeCamera, PointCloud, Trajectory
from app.mapdb import (
    FORMAT_VERSION,
    MapDatabase,
    build_map_database,
    distinct_ids,
    histogram_bins,
    map_keypoints_from_arrays,
)
from app.projection import MapProjector
from app.projection.panorama import cell_ordered
from app.retrieval.descriptors import build_encoder
from app.retrieval.index import build_window_index
from app.retrieval.query import preprocess_query
from app.retrieval.retriever import Retriever
from app.retrieval.windows import crop_window, nominal_geometry

FACE = 96
CONFIG = MapDatabaseConfig(
    projection=ProjectionConfig(interval_m=1.0, radius_m=15.0, face_px=FACE),
    retrieval=RetrievalConfig(vocabulary_size=8, kmeans_iterations=5, window_hfov_deg=76.0),
    backend="sift",
    max_keypoints_per_face=200,
)


def textured_street(seed: int = 0) -> PointCloud:
    """Walls at y = +-4 m and ground at z = -1.7 m over x in [-8, 12] m, with blob textures."""
    rng = np.random.default_rng(seed)
    step = 0.06
    s, h = np.meshgrid(np.arange(-8, 12, step), np.arange(-1.7, 2.0, step), indexing="ij")
    gx, gy = np.meshgrid(np.arange(-8, 12, step), np.arange(-4, 4, step), indexing="ij")
    walls = [np.column_stack([s.ravel(), np.full(s.size, y), h.ravel()]) for y in (-4.0, 4.0)]
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.7)])
    xyz = np.concatenate([*walls, ground])
    centres = rng.uniform([-8, -4, -1.7], [12, 4, 2.0], size=(200, 3))
    nearest, _ = cKDTree(centres).query(xyz)
    texture = np.sin(1.7 * xyz[:, 0]) * np.cos(2.3 * xyz[:, 1] + 1.1 * xyz[:, 2]) + (nearest < 0.5)
    return PointCloud(xyz, (texture - texture.min()).astype(np.float32), source="constructed street")


def straight_trajectory(n: int = 3) -> Trajectory:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = np.arange(n, dtype=np.float64)
    return Trajectory(poses, source="constructed trajectory")


@pytest.fixture(scope="module")
def cloud():
    return textured_street()


@pytest.fixture(scope="module")
def built(tmp_path_factory, cloud):
    root = tmp_path_factory.mktemp("maps") / "street"
    stages = []
    db = build_map_database(
        cloud,
        straight_trajectory(),
        root,
        CONFIG,
        progress=lambda s, f: stages.append((s, f)),
        backend=OpenCVBackend("sift"),
    )
    return db, root, stages


def test_round_trip_keeps_points_poses_panoramas_and_config(built, cloud):
    _, root, _ = built
    loaded = MapDatabase.load(root)
    assert loaded.manifest["format_version"] == FORMAT_VERSION
    assert loaded.n_panoramas == 3 and loaded.manifest["n_points"] == len(cloud)
    assert loaded.config == CONFIG
    assert loaded.manifest["backend"] == "sift"
    # The points are stored in the renderer's cell order: the same points, other ids.
    ordered = cell_ordered(cloud)
    np.testing.assert_array_equal(loaded.points_xyz, ordered.xyz)
    np.testing.assert_allclose(loaded.panorama_poses[:, 0, 3], [0.0, 1.0, 2.0])
    # The stored panorama is what the projector renders at that pose, and each pixel shows the same 3D
    # point as a render of the cloud in its input order.
    panorama = MapProjector(ordered, CONFIG.projection).project_panorama(loaded.panorama_poses[1])
    np.testing.assert_array_equal(loaded.panorama_image(1), panorama.image)
    np.testing.assert_array_equal(loaded.panorama_point_index(1), panorama.point_index)
    in_input_order = MapProjector(cloud, CONFIG.projection).project_panorama(loaded.panorama_poses[1])
    np.testing.assert_array_equal(in_input_order.image, panorama.image)
    shown = panorama.point_index >= 0
    np.testing.assert_array_equal(shown, in_input_order.point_index >= 0)
    np.testing.assert_array_equal(
        loaded.points_xyz[panorama.point_index[shown]], cloud.xyz[in_input_order.point_index[shown]]
    )
    assert loaded.panorama_image(0).shape == (FACE, 4 * FACE)
    assert loaded.panorama_image(1) is loaded.panorama_image(1)  # served from the cache, read-only
    assert not loaded.panorama_image(1).flags.writeable
    with pytest.raises(MapDatabaseError):
        loaded.panorama_image(3)


def test_face_features_lift_to_points_drawn_near_their_keypoints(built):
    db, _, _ = built
    radius = int(np.ceil(CONFIG.lift_radius_px))
    n_features = 0
    for k in range(db.n_panoramas):
        index = db.panorama_point_index(k)
        for face in range(4):
            features, point_ids = db.face_features(k, face)
            n_features += len(features)
            assert len(point_ids) == len(features) and np.all(point_ids >= 0)
            for (x, y), pid in zip(features.keypoints[:20], point_ids[:20], strict=True):
                col, row = round(float(x)) + face * FACE, round(float(y))
                patch = crop_window(
                    index[max(row - radius, 0) : row + radius + 1], col - radius, 2 * radius + 1
                )
                assert pid in patch
    assert n_features > 100


def test_covisibility_counts_the_panoramas_that_see_each_point(built):
    db, _, _ = built
    expected = np.zeros(len(db.covisibility), np.int64)
    for k in range(db.n_panoramas):
        seen = np.zeros(len(expected), bool)
        index = db.panorama_point_index(k)
        seen[index[index >= 0]] = True
        expected += seen
    np.testing.assert_array_equal(db.covisibility, expected)
    assert np.asarray(db.covisibility).max() == 3


def test_progress_reports_every_stage_and_ends_done(built):
    _, _, stages = built
    names = [s for s, _ in stages]
    assert names[-1] == "done" and stages[-1][1] == 1.0
    assert [f for s, f in stages if s == "panoramas"] == pytest.approx([1 / 3, 2 / 3, 1.0])
    assert {"retrieval_index", "writing"} <= set(names)


def test_a_loaded_database_serves_retrieval(built):
    db, _, _ = built
    loaded = MapDatabase.load(db.root)
    # A query that is panorama 2's front window, seen by a camera with the faces' angular resolution.
    focal = 2 * FACE / np.pi
    camera = PinholeCamera(FACE, FACE, focal, focal, FACE / 2 - 0.5, FACE / 2 - 0.5)
    image = crop_window(loaded.panorama_image(2), -FACE // 2, FACE)
    query = preprocess_query(image, camera, face_px=FACE, clahe=False)
    result = Retriever(loaded, OpenCVBackend("sift")).retrieve(query)
    assert result.ranked[0].panorama_id == 2
    assert loaded.stored_window_index().geometry.width_px == result.geometry.width_px


def test_failure_mid_build_leaves_no_directory(tmp_path, cloud):
    def fail_on_second_panorama(stage, fraction):
        if stage == "panoramas" and fraction > 0.5:
            raise RuntimeError("simulated crash")

    root = tmp_path / "broken"
    with pytest.raises(RuntimeError, match="simulated crash"):
        build_map_database(
            cloud, straight_trajectory(), root, CONFIG, fail_on_second_panorama, backend=OpenCVBackend("sift")
        )
    assert list(tmp_path.iterdir()) == []  # neither the map nor its temporary directory


def test_existing_directory_needs_overwrite(tmp_path, cloud):
    root = tmp_path / "map"
    root.mkdir()
    (root / "keep.txt").write_text("x")
    with pytest.raises(MapDatabaseError, match="already exists"):
        build_map_database(cloud, straight_trajectory(2), root, CONFIG, backend=OpenCVBackend("sift"))
    db = build_map_database(
        cloud, straight_trajectory(2), root, CONFIG, backend=OpenCVBackend("sift"), overwrite=True
    )
    assert db.n_panoramas == 2 and not (root / "keep.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map"]


def _copy(root: Path, tmp_path: Path) -> Path:
    import shutil

    target = tmp_path / "copy"
    shutil.copytree(root, target)
    return target


def test_unknown_version_missing_manifest_and_corrupt_files_are_rejected(built, tmp_path):
    _, root, _ = built
    copy = _copy(root, tmp_path)
    manifest = json.loads((copy / "manifest.json").read_text())
    (copy / "manifest.json").write_text(json.dumps({**manifest, "format_version": FORMAT_VERSION + 1}))
    with pytest.raises(MapDatabaseError, match="format_version"):
        MapDatabase.load(copy)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert MapDatabase.load(copy).n_panoramas == 3
    # Same size, one byte changed: only the checksum can tell.
    path = copy / "points" / "covisibility.npy"
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(MapDatabaseError, match="checksum"):
        MapDatabase.load(copy)
    path.write_bytes(bytes(data[:-8]))
    with pytest.raises(MapDatabaseError, match="bytes"):
        MapDatabase.load(copy)
    (copy / "manifest.json").unlink()
    with pytest.raises(MapDatabaseError, match="manifest"):
        MapDatabase.load(copy)
    with pytest.raises(MapDatabaseError):
        MapDatabase.load(tmp_path / "nowhere")


def test_bad_inputs_are_typed_errors(tmp_path, cloud):
    empty = PointCloud(np.zeros((0, 3)), np.zeros((0,), np.float32))
    with pytest.raises(PointCloudError):
        build_map_database(
            empty, straight_trajectory(), tmp_path / "a", CONFIG, backend=OpenCVBackend("sift")
        )
    bad = straight_trajectory()
    bad.poses[1, 0, 3] = np.nan
    with pytest.raises(TrajectoryError):
        build_map_database(cloud, bad, tmp_path / "b", CONFIG, backend=OpenCVBackend("sift"))
    assert list(tmp_path.iterdir()) == []


def test_refeature_keeps_points_and_panoramas_and_recomputes_features_with_the_new_model(built, tmp_path):
    from app.features.runtime import MANIFEST_NAME
    from app.mapdb import refeature_map_database

    db, _root, _ = built
    model_dir = tmp_path / "model"  # any folder with a manifest stands for the backend's model here
    model_dir.mkdir()
    (model_dir / MANIFEST_NAME).write_text('{"format": 1, "note": "stand-in model folder"}')
    (model_dir / "weights.bin").write_bytes(b"\x01" * 100)
    stages = []
    new = refeature_map_database(
        db, tmp_path / "db", OpenCVBackend("orb"), model_dir, progress=lambda s, _f: stages.append(s)
    )
    assert new.backend_name == "orb" and db.backend_name == "sift"
    assert new.n_panoramas == db.n_panoramas
    np.testing.assert_array_equal(new.points_xyz, db.points_xyz)
    np.testing.assert_array_equal(new.covisibility, db.covisibility)
    np.testing.assert_array_equal(new.panorama_poses, db.panorama_poses)
    for k in range(db.n_panoramas):
        np.testing.assert_array_equal(new.panorama_image(k), db.panorama_image(k))
    # ORB descriptors (32 bytes) replace SIFT's (128 floats), and they still lift to the points under them.
    features, _ids = new.face_features(0, 0)
    assert features.descriptors.shape[1] == 32 and len(features) > 20
    assert new.retrieval_index is not None and {"panoramas", "retrieval_index", "done"} <= set(stages)
    assert new.feature_model_dir.name == new.manifest["feature_model"]["manifest_sha256"][:12]
    assert (new.feature_model_dir / "weights.bin").read_bytes() == b"\x01" * 100
    assert "models/" + new.feature_model_dir.name + "/weights.bin" in new.manifest["files"]
    MapDatabase.load(tmp_path / "db", verify=True)  # every file, the model's included, matches the manifest
    assert db.feature_model_dir is None
    with pytest.raises(MapDatabaseError, match="already exists"):
        refeature_map_database(db, tmp_path / "db", OpenCVBackend("orb"))


def test_a_failed_refeature_leaves_nothing(built, tmp_path):
    from app.mapdb import refeature_map_database

    db, _, _ = built

    def fail(stage, fraction):
        if stage == "panoramas" and fraction > 0.5:
            raise RuntimeError("simulated crash")

    with pytest.raises(RuntimeError, match="simulated crash"):
        refeature_map_database(db, tmp_path / "db", OpenCVBackend("orb"), progress=fail)
    assert list(tmp_path.iterdir()) == []


def keypoints_of_whole_arrays(root: Path, loaded: MapDatabase):
    """Retrieval keypoints built from the feature files loaded whole: what per-panorama reads must give."""
    return map_keypoints_from_arrays(
        np.load(root / "features" / "keypoints.npy"),
        np.load(root / "features" / "descriptors.npy"),
        np.load(root / "features" / "offsets.npy"),
        loaded.face_px,
        loaded.hec,
    )


def test_retrieval_keypoints_are_read_per_panorama_as_the_whole_arrays_give_them(built):
    db, root, _ = built
    loaded = MapDatabase.load(root)
    whole = keypoints_of_whole_arrays(root, loaded)
    stored = loaded.map_keypoints()
    assert stored.n_panoramas == whole.n_panoramas == 3
    assert stored.descriptor_dim == whole.descriptor_dim
    for k in (2, 0, 1, 2):
        for got, expected in zip(stored.of_panorama(k), whole.of_panorama(k), strict=True):
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    np.testing.assert_allclose(
        stored.descriptor_sample(50, seed=4), whole.descriptor_sample(50, seed=4), atol=1e-6
    )
    assert len(stored.descriptor_sample(10**9, seed=0)) == len(whole.descriptors)


def test_prefetched_retrieval_keypoints_are_the_whole_arrays_and_later_reads_touch_no_file(
    built, monkeypatch
):
    _, root, _ = built
    loaded = MapDatabase.load(root)
    whole = keypoints_of_whole_arrays(root, loaded)
    stored = loaded.map_keypoints()
    stored.prefetch(iter([2, 0, 2, 1]))  # a generator, with a repeat, as the retriever passes them
    with pytest.raises(MapDatabaseError, match="outside"):
        stored.prefetch([0, loaded.n_panoramas])

    def no_read(*_args):
        raise AssertionError("a prefetched panorama was read again")

    monkeypatch.setattr(NpyRows, "rows", no_read)
    for k in (0, 1, 2):
        for got, expected in zip(stored.of_panorama(k), whole.of_panorama(k), strict=True):
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
            assert not got.flags.writeable


def test_keypoint_points_are_the_map_points_of_the_stored_keypoints_in_their_order(built):
    db, root, _ = built
    loaded = MapDatabase.load(root)
    for k in range(loaded.n_panoramas):
        _, point_ids = loaded.panorama_features(k)
        columns, _, _ = loaded.map_keypoints().of_panorama(k)
        points = loaded.panorama_keypoint_points(k)
        assert points.shape == (len(columns), 3) == (len(point_ids), 3)
        np.testing.assert_array_equal(points, np.asarray(loaded.points_xyz)[point_ids])
        rows = np.array([len(point_ids) - 1, 0, 3])
        np.testing.assert_array_equal(loaded.panorama_keypoint_points(k, rows), points[rows])
    with pytest.raises(MapDatabaseError):
        loaded.panorama_keypoint_points(loaded.n_panoramas)


def test_the_stored_index_is_what_the_whole_feature_arrays_encode(built):
    """Features are streamed to disk at ingest and the index is encoded panorama by panorama from the files;
    encoding the whole arrays in memory at once gives the same window descriptors."""
    db, root, _ = built
    config = db.config
    descriptors = np.load(root / "features" / "descriptors.npy")
    whole = map_keypoints_from_arrays(
        np.load(root / "features" / "keypoints.npy"),
        descriptors,
        np.load(root / "features" / "offsets.npy"),
        db.face_px,
        db.hec,
    )
    encoder = build_encoder(config.retrieval.descriptor, config.retrieval, descriptors)
    geometry = nominal_geometry(db.face_px, db.hec, config.retrieval)
    expected = build_window_index(
        whole, geometry, encoder, config.retrieval.pca_dim, config.retrieval.index_precision
    )
    stored = MapDatabase.load(root).stored_window_index()
    np.testing.assert_array_equal(stored.encoder.vocabulary, expected.encoder.vocabulary)
    np.testing.assert_allclose(stored.descriptors, expected.descriptors, atol=1e-6)
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["n_keypoints"] == len(descriptors) and manifest["descriptor_dim"] == descriptors.shape[1]
    assert not list((root / "features").glob("*.raw"))


def test_float16_descriptors_halve_the_feature_file_and_read_back_as_float32(built, cloud, tmp_path):
    db, root, _ = built
    config = dataclasses.replace(CONFIG, descriptor_precision="float16")
    half = build_map_database(
        cloud, straight_trajectory(), tmp_path / "half", config, backend=OpenCVBackend("sift")
    )
    full_bytes = (root / "features" / "descriptors.npy").stat().st_size
    half_bytes = (half.root / "features" / "descriptors.npy").stat().st_size
    assert half_bytes < 0.55 * full_bytes and half.manifest["descriptor_dtype"] == "float16"
    for k, face in ((0, 0), (2, 3)):
        (full, full_ids), (read, read_ids) = db.face_features(k, face), half.face_features(k, face)
        assert read.descriptors.dtype == np.float32
        np.testing.assert_array_equal(read_ids, full_ids)
        np.testing.assert_allclose(read.descriptors, full.descriptors, rtol=1e-3, atol=1e-2)  # SIFT: 0..255
    # The half-precision map still retrieves panorama 2 for its own front window (as the float32 one does).
    focal = 2 * FACE / np.pi
    camera = PinholeCamera(FACE, FACE, focal, focal, FACE / 2 - 0.5, FACE / 2 - 0.5)
    image = crop_window(half.panorama_image(2), -FACE // 2, FACE)
    query = preprocess_query(image, camera, face_px=FACE, clahe=False)
    assert Retriever(half, OpenCVBackend("sift")).retrieve(query).ranked[0].panorama_id == 2


class _MapSideSift(OpenCVBackend):
    """SIFT whose map-side descriptors are the camera side's negated: which side described a feature shows."""

    def extract_map(self, image_gray_u8, max_keypoints=2048):
        features = self.extract(image_gray_u8, max_keypoints)
        return dataclasses.replace(features, descriptors=-features.descriptors)


def test_map_images_are_described_by_the_map_side_extractor(built, cloud, tmp_path):
    """An asymmetric model describes map panoramas with its map extractor (the query side stays for camera
    images): the stored face features are the map side's."""
    db, _, _ = built
    two_sided = build_map_database(
        cloud, straight_trajectory(), tmp_path / "two_sided", CONFIG, backend=_MapSideSift("sift")
    )
    for k, face in ((0, 1), (2, 2)):
        (camera_side, ids), (map_side, map_ids) = db.face_features(k, face), two_sided.face_features(k, face)
        np.testing.assert_array_equal(map_ids, ids)
        np.testing.assert_array_equal(map_side.descriptors, -camera_side.descriptors)


def test_panoramas_computed_in_parallel_give_the_same_files(built, cloud, tmp_path):
    _, root, _ = built
    one = build_map_database(
        cloud,
        straight_trajectory(),
        tmp_path / "one",
        CONFIG,
        backend=OpenCVBackend("sift"),
        panorama_threads=1,
    )
    three = build_map_database(
        cloud,
        straight_trajectory(),
        tmp_path / "three",
        CONFIG,
        backend=OpenCVBackend("sift"),
        panorama_threads=3,
    )
    reference = json.loads((root / "manifest.json").read_text())["files"]
    assert one.manifest["files"] == reference and three.manifest["files"] == reference
    assert len(reference) > 5


def test_histogram_bins_are_the_bins_numpy_counts_in():
    rng = np.random.default_rng(3)
    edges = np.arange(-90.0, 91.0, 1.0)
    values = np.concatenate([rng.uniform(-95, 95, 5000), edges, [np.nan, -90.0, 90.0, 90.5, -90.5]])
    bins = histogram_bins(values, edges)
    counted = np.bincount(bins[bins >= 0], minlength=len(edges) - 1)
    np.testing.assert_array_equal(counted, np.histogram(values[np.isfinite(values)], edges)[0])
    assert bins[-1] == -1 and bins[-2] == -1 and bins[np.flatnonzero(values == 90.0)[0]] == len(edges) - 2


def test_distinct_ids_are_the_unique_ids_whatever_the_scratch_holds():
    rng = np.random.default_rng(4)
    slot = rng.integers(0, 10**6, 1000).astype(np.int32)  # stale values of earlier calls
    for _ in range(3):
        ids = rng.integers(0, 1000, 5000)
        np.testing.assert_array_equal(np.sort(distinct_ids(ids, slot)), np.unique(ids))
    assert distinct_ids(np.zeros(0, np.int64), slot).size == 0


def test_a_map_without_stored_panoramas_renders_them_from_its_points_in_cell_order(built, cloud, tmp_path):
    from app.io.types import PinholeCamera
    from app.mapdb import refeature_map_database
    from app.projection.panorama import CELL_M, StoredMapProjector
    from app.projection.spatial import CellIndex

    db, _root, _ = built
    config = dataclasses.replace(CONFIG, store_panoramas=False)
    lean = build_map_database(
        cloud, straight_trajectory(), tmp_path / "lean", config, backend=OpenCVBackend("sift")
    )
    assert not list((tmp_path / "lean" / "panoramas").glob("0*.npz*"))
    assert {"points/cells.npz", "points/render_intensity.npy"} <= set(lean.manifest["files"])
    # The same points as the map that stores its panoramas, in the renderer's cell order (both maps).
    order = CellIndex(cloud.xyz, CELL_M).order
    np.testing.assert_array_equal(np.asarray(lean.points_xyz), cloud.xyz[order])
    np.testing.assert_array_equal(np.asarray(lean.points_xyz), np.asarray(db.points_xyz))
    np.testing.assert_array_equal(np.asarray(lean.covisibility), np.asarray(db.covisibility))
    reopened = MapDatabase.load(tmp_path / "lean", verify=True)
    projector = reopened.projector()
    assert isinstance(projector, StoredMapProjector) and not hasattr(projector, "cloud")
    in_memory = MapProjector(cell_ordered(cloud), config.projection)
    for k in range(db.n_panoramas):
        expected = in_memory.project_panorama(db.panorama_poses[k])
        np.testing.assert_array_equal(reopened.panorama_image(k), expected.image)
        np.testing.assert_array_equal(reopened.panorama_point_index(k), expected.point_index)
        # ... and what the map that stores its panoramas shows, point for point.
        np.testing.assert_array_equal(reopened.panorama_image(k), db.panorama_image(k))
        index = reopened.panorama_point_index(k)
        np.testing.assert_array_equal(index, db.panorama_point_index(k))
    assert reopened.panorama_image(1) is reopened.panorama_image(1)  # cached, not rendered per call
    # A window of a panorama not cached is rendered alone, with the stored map's pixels.
    fresh = MapDatabase.load(tmp_path / "lean", verify=False)
    for k, x0, n in [(0, 10, 100), (2, 4 * db.face_px - 30, 90), (2, 50, 100)]:
        image, index = fresh.panorama_window(k, x0, n)
        np.testing.assert_array_equal(image, crop_window(db.panorama_image(k), x0, n))
        np.testing.assert_array_equal(index, crop_window(db.panorama_point_index(k), x0, n))
        assert index.shape == (db.face_px, n) and not index.flags.writeable
    assert len(fresh._panorama_cache) == 0 and len(fresh._window_cache) == 3  # no whole render
    assert fresh.panorama_window(0, 10, 100)[0] is fresh.panorama_window(0, 10, 100)[0]
    wide = fresh.panorama_window(1, 5, 3 * db.face_px)  # over half the panorama: rendered and cached whole
    np.testing.assert_array_equal(wide[1], crop_window(db.panorama_point_index(1), 5, 3 * db.face_px))
    assert len(fresh._panorama_cache) == 1 and len(fresh._window_cache) == 3
    assert not reopened.panorama_point_index(0).flags.writeable
    camera = PinholeCamera(width=320, height=120, fx=200.0, fy=200.0, cx=160.0, cy=60.0)
    T = db.panorama_poses[1] @ np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1.0]])
    render, expected = projector.render_perspective(T, camera), in_memory.render_perspective(T, camera)
    assert (render.point_index >= 0).mean() > 0.05  # the camera sees the street
    np.testing.assert_array_equal(render.image, expected.image)
    np.testing.assert_array_equal(render.point_index, expected.point_index)
    np.testing.assert_array_equal(projector.points_xyz(np.array([3, -1]))[0], cloud.xyz[order][3])
    sharper = projector.with_config(dataclasses.replace(config.projection, clahe_clip=4.0))
    assert isinstance(sharper, StoredMapProjector) and sharper.config.clahe_clip == 4.0
    with pytest.raises(ValueError, match="intensity normalization"):
        projector.with_config(dataclasses.replace(config.projection, equalization=False))
    again = refeature_map_database(reopened, tmp_path / "lean-orb", OpenCVBackend("orb"))
    assert not list((tmp_path / "lean-orb" / "panoramas").glob("0*.npz*"))
    assert isinstance(again.projector(), StoredMapProjector)
    np.testing.assert_array_equal(again.panorama_image(2), db.panorama_image(2))


def test_a_format_1_map_with_zlib_panoramas_is_read_and_refeatured_into_the_current_format(built, tmp_path):
    from app.checksums import file_sha256
    from app.mapdb import panorama_file, refeature_map_database

    db, root, _ = built
    old = _copy(root, tmp_path)  # rewritten as format 1 wrote it: np.savez_compressed .npz panoramas
    manifest = json.loads((old / "manifest.json").read_text())
    for k in range(db.n_panoramas):
        name = panorama_file(k)
        (old / name).unlink()
        del manifest["files"][name]
        v1 = f"panoramas/{k:06d}.npz"
        np.savez_compressed(old / v1, image=db.panorama_image(k), point_index=db.panorama_point_index(k))
        manifest["files"][v1] = {"bytes": (old / v1).stat().st_size, "sha256": file_sha256(old / v1)}
    (old / "manifest.json").write_text(json.dumps({**manifest, "format_version": 1}))
    loaded = MapDatabase.load(old, verify=True)
    for k in range(db.n_panoramas):
        np.testing.assert_array_equal(loaded.panorama_image(k), db.panorama_image(k))
        np.testing.assert_array_equal(loaded.panorama_point_index(k), db.panorama_point_index(k))
    again = refeature_map_database(loaded, tmp_path / "again", OpenCVBackend("sift"))
    assert again.format_version == FORMAT_VERSION == 2
    assert sorted(p.name for p in (tmp_path / "again" / "panoramas").glob("0*")) == [
        f"{k:06d}.npz.zst" for k in range(db.n_panoramas)
    ]
    MapDatabase.load(tmp_path / "again", verify=True)
    np.testing.assert_array_equal(again.panorama_point_index(1), db.panorama_point_index(1))


def test_an_unreadable_panorama_file_is_a_map_error_naming_it(built, tmp_path):
    from app.mapdb import panorama_file

    _, root, _ = built
    copy = _copy(root, tmp_path)
    path = copy / panorama_file(1)
    path.write_bytes(b"\x00" * path.stat().st_size)  # same size: only a checksum or a read can tell
    damaged = MapDatabase.load(copy, verify=False)
    with pytest.raises(MapDatabaseError, match="panorama 1 is unreadable") as error:
        damaged.panorama_point_index(1)
    assert str(path) in str(error.value)
    assert damaged.panorama_image(0).shape == (FACE, 4 * FACE)
