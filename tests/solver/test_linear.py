"""The normal-equation solvers agree with a dense solve on a sparse SPD system."""
import numpy as np
import pytest
from scipy import sparse

from solver.linear import HAVE_CHOLESPY, solve_spd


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
