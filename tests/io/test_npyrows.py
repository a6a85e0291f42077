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
