"""The window index: exact inner-product ranking over the allowed windows, one copy, float16 storage."""

import numpy as np
import pytest

from app.errors import MapDatabaseError
from app.retrieval.descriptors import GlobalEncoder, l2_normalize_rows
from app.retrieval.index import WindowIndex, load_window_index, save_window_index
from app.retrieval.windows import WindowGeometry

GEOMETRY = WindowGeometry(face_px=64, width_px=64, stride_px=32, elevation_deg=(-10.0, 10.0))
N_PANORAMAS = 40


def brute_force(descriptors, query, allowed, n):
    """Best window of each allowed panorama by inner product, best panoramas first."""
    scores = np.where(allowed.ravel(), descriptors @ query, -np.inf).reshape(N_PANORAMAS, -1)
    best = scores.max(axis=1)
    order = [p for p in np.argsort(-best, kind="stable") if np.isfinite(best[p])][:n]
    return [(int(p), int(np.argmax(scores[p])), float(best[p])) for p in order]


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(11)
    n_windows = GEOMETRY.n_windows
    descriptors = l2_normalize_rows(rng.normal(size=(N_PANORAMAS * n_windows, 16)))
    query = l2_normalize_rows(
        descriptors[7 * n_windows + 3 : 7 * n_windows + 4] + 0.1 * rng.normal(size=(1, 16))
    )[0]
    return descriptors, query


@pytest.mark.parametrize("subset", [False, True])
def test_search_ranks_the_allowed_windows_by_inner_product(data, subset):
    descriptors, query = data
    index = WindowIndex.from_descriptors(GEOMETRY, GlobalEncoder("mean", 16), descriptors, N_PANORAMAS)
    allowed = np.ones((N_PANORAMAS, GEOMETRY.n_windows), bool)
    if subset:  # a prior: panoramas 5..14 only, and not the true window of panorama 7
        allowed[:] = False
        allowed[5:15] = True
        allowed[7, 3] = False
    hits = index.search(query, allowed, 6)
    expected = brute_force(descriptors, query, allowed, 6)
    assert [(p, w) for p, w, _ in hits] == [(p, w) for p, w, _ in expected]
    np.testing.assert_allclose([s for *_, s in hits], [s for *_, s in expected], atol=1e-5)
    assert all(allowed[p, w] for p, w, _ in hits)
    if not subset:
        assert hits[0][:2] == (7, 3)  # the window the query was drawn from
    assert index.search(query, np.zeros_like(allowed), 6) == []


def test_a_flat_index_holds_one_copy_of_its_descriptors(data):
    descriptors, _ = data
    index = WindowIndex.from_descriptors(GEOMETRY, GlobalEncoder("mean", 16), descriptors, N_PANORAMAS)
    view = index.descriptors
    np.testing.assert_array_equal(view, descriptors)
    assert not view.flags.owndata and np.shares_memory(view, index.descriptors)


def test_float16_storage_halves_the_file_and_keeps_the_ranking(data, tmp_path):
    descriptors, query = data
    allowed = np.ones((N_PANORAMAS, GEOMETRY.n_windows), bool)
    sizes, rankings = {}, {}
    for precision in ("float32", "float16"):
        index = WindowIndex.from_descriptors(
            GEOMETRY, GlobalEncoder("mean", 16), descriptors, N_PANORAMAS, precision
        )
        save_window_index(index, tmp_path / precision)
        loaded = load_window_index(tmp_path / precision)
        assert loaded.precision == precision
        np.testing.assert_allclose(loaded.descriptors, descriptors, atol=1e-3)  # fp16: ~3 decimal digits
        sizes[precision] = (tmp_path / precision / "windows.faiss").stat().st_size
        rankings[precision] = [p for p, _, _ in loaded.search(query, allowed, 5)]
    assert sizes["float16"] < 0.6 * sizes["float32"]
    assert rankings["float16"] == rankings["float32"]
    with pytest.raises(MapDatabaseError, match="precision"):
        WindowIndex.from_descriptors(GEOMETRY, GlobalEncoder("mean", 16), descriptors, N_PANORAMAS, "int4")
