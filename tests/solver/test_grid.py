"""solver.grid: the int64 cell keys and the first of each distinct row, against numpy's row-wise unique."""
import numpy as np
import pytest

from solver.grid import cell_keys, first_of_each, fits_keys


@pytest.mark.parametrize("count", [0, 1, 7, 5000])
def test_first_of_each_is_the_row_wise_unique(count):
    """Float rows with repeats (and 0.0 beside -0.0, which compare equal), as np.unique(axis=0) picks them."""
    rng = np.random.default_rng(count)
    rows = rng.random((count, 3)).round(2)                          # rounded: many repeats
    if count > 2:
        rows[1] = -0.0
        rows[2] = 0.0
    expected = np.sort(np.unique(rows, axis=0, return_index=True)[1]) if count else np.zeros(0, dtype=np.int64)
    np.testing.assert_array_equal(first_of_each(rows), expected)


def test_cell_keys_number_every_cell_once():
    dims = np.array([3, 4, 5])
    cells = np.stack(np.meshgrid(*[np.arange(d) for d in dims], indexing="ij"), axis=-1).reshape(-1, 3)
    keys = cell_keys(cells, dims)
    assert sorted(keys.tolist()) == list(range(60))
    assert fits_keys(dims) and not fits_keys(np.array([2**21, 2**21, 2**21]))
