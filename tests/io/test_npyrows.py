"""NpyRows answers row reads of a .npy file exactly as the loaded array would, and rejects bad files."""

import numpy as np
import pytest

from app.io.npyrows import NpyRows


@pytest.fixture
def stored(tmp_path):
    array = np.random.default_rng(3).normal(size=(257, 3, 2)).astype(np.float32)
    path = tmp_path / "a.npy"
    np.save(path, array)
    return array, NpyRows(path)


def test_slices_rows_and_single_rows_match_the_array(stored):
    array, rows = stored
    assert rows.shape == array.shape and rows.dtype == array.dtype and len(rows) == 257
    np.testing.assert_array_equal(rows[10:20], array[10:20])
    np.testing.assert_array_equal(rows[250:400], array[250:])  # clipped like numpy
    np.testing.assert_array_equal(rows[5], array[5])
    np.testing.assert_array_equal(rows[-1], array[-1])
    np.testing.assert_array_equal(np.asarray(rows), array)
    assert rows[30:30].shape == (0, 3, 2)


def test_index_arrays_keep_their_order_duplicates_and_shape(stored):
    array, rows = stored
    index = np.array([[7, 3, 4, 5], [256, 3, 0, 8]])
    np.testing.assert_array_equal(rows[index], array[index])
    assert rows[np.array([], np.int64)].shape == (0, 3, 2)
    with pytest.raises(IndexError):
        rows[np.array([257])]
    with pytest.raises(IndexError):
        rows[np.array([0.5])]


def test_a_truncated_or_fortran_ordered_file_is_refused(tmp_path):
    path = tmp_path / "b.npy"
    np.save(path, np.zeros((100, 4)))
    path.write_bytes(path.read_bytes()[:-16])
    with pytest.raises(ValueError, match="truncated"):
        NpyRows(path)
    np.save(path, np.asfortranarray(np.zeros((10, 4))))
    with pytest.raises(ValueError, match="C-ordered"):
        NpyRows(path)


def test_reads_after_close_fail_clearly(stored):
    _, rows = stored
    rows.close()
    with pytest.raises(ValueError, match="closed"):
        rows[0:2]


class _CountingRows(NpyRows):
    """NpyRows that records the row span of every read it makes."""

    def __init__(self, path):
        super().__init__(path)
        self.reads: list[tuple[int, int]] = []

    def rows(self, start, stop):
        self.reads.append((int(start), int(stop)))
        return super().rows(start, stop)


def test_scattered_rows_are_read_in_few_bounded_spans(tmp_path, monkeypatch):
    import app.io.npyrows as npyrows

    array = np.random.default_rng(5).normal(size=(5000, 3)).astype(np.float64)  # 24-byte rows
    path = tmp_path / "c.npy"
    np.save(path, array)
    monkeypatch.setattr(npyrows, "MAX_GAP_BYTES", 24 * 10)  # rows up to 10 apart share a read
    monkeypatch.setattr(npyrows, "MAX_SPAN_BYTES", 24 * 100)  # no read longer than 100 rows
    rows = _CountingRows(path)
    index = np.random.default_rng(6).permutation(np.arange(0, 5000, 3))  # every third row, shuffled
    index = np.concatenate([index, index[:50], [4999]])  # duplicates and the last row
    np.testing.assert_array_equal(rows[index], array[index])
    assert all(stop - start <= 100 for start, stop in rows.reads)
    covered = sum(stop - start for start, stop in rows.reads)
    spans = sorted(rows.reads)
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False))  # no row read twice
    assert covered <= 5000
    assert len(rows.reads) <= 5000 // 100 + 1  # against 1668 reads, one per wanted row, before
    # Rows further apart than the gap are separate reads: nothing between them is read.
    far = _CountingRows(path)
    np.testing.assert_array_equal(far[np.array([4000, 10, 2000])], array[[4000, 10, 2000]])
    assert sorted(far.reads) == [(10, 11), (2000, 2001), (4000, 4001)]
