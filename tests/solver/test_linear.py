"""The normal-equation solvers agree with a dense solve on a sparse SPD system."""
import numpy as np
import pytest
from scipy import sparse

from solver.linear import HAVE_CHOLESPY, cholesky, solve_spd


@pytest.mark.parametrize("backend", ["splu", "spsolve", "auto"] + (["cholespy"] if HAVE_CHOLESPY else []))
def test_backends_match_dense(backend):
    rng = np.random.default_rng(0)
    a = sparse.random(300, 300, density=0.02, random_state=1)
    spd = (a @ a.T + sparse.eye(300) * 0.5).tocsr()
    rhs = rng.normal(size=300)
    np.testing.assert_allclose(solve_spd(spd, rhs, backend), np.linalg.solve(spd.toarray(), rhs), atol=1e-9)


def test_unknown_backend():
    with pytest.raises(ValueError):
        solve_spd(sparse.eye(3).tocsr(), np.ones(3), "magic")


@pytest.mark.skipif(not HAVE_CHOLESPY, reason="cholespy not installed")
def test_cholesky_reads_the_lower_triangle_only():
    """The factor of the lower triangle alone (what solver.linear.cholesky passes) is the whole matrix's, bit for
    bit; the upper triangle is ignored."""
    from cholespy import CholeskySolverD, MatrixType

    rng = np.random.default_rng(4)
    a = sparse.random(60, 60, density=0.1, random_state=5, format="csr")
    matrix = (a @ a.T + sparse.eye(60)).tocsr()
    coo = matrix.tocoo()
    whole = CholeskySolverD(60, coo.row.astype(np.int32), coo.col.astype(np.int32), coo.data, MatrixType.COO)
    b = rng.normal(size=60)
    x_whole, x_lower = np.zeros(60), np.zeros(60)
    whole.solve(b, x_whole)
    cholesky(matrix).solve(b, x_lower)
    np.testing.assert_array_equal(x_lower, x_whole)
    np.testing.assert_allclose(matrix @ x_lower, b, atol=1e-10)
