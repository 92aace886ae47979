"""Solving the normal equations (JᵀJ + μD) δ = -Jᵀr, a sparse symmetric positive-definite system.

Backends, chosen by measurement (see the solver issue's note and bench/):
- "cholespy": a sparse Cholesky factorization (CHOLMOD-style supernodal, from the
  cholespy package) when it is installed;
- "splu": scipy's SuperLU with a COLAMD ordering, always available.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as splinalg

from .energies.operator import as_matrix

try:  # optional: a real sparse Cholesky
    from cholespy import CholeskySolverD, MatrixType  # type: ignore

    HAVE_CHOLESPY = True
except ImportError:  # pragma: no cover - depends on the environment
    HAVE_CHOLESPY = False


def cholesky(matrix: sparse.spmatrix):
    """cholespy's sparse Cholesky factorization of a symmetric positive-definite matrix (n, n), given its lower
    triangle: the factorization reads that triangle only (the same factor as from the whole matrix, bit for bit),
    so the upper one is not converted and copied."""
    coo = sparse.coo_matrix(matrix)
    lower = coo.row >= coo.col
    return CholeskySolverD(matrix.shape[0], coo.row[lower].astype(np.int32), coo.col[lower].astype(np.int32),
                           coo.data[lower].astype(np.float64), MatrixType.COO)


def solve_spd(matrix: sparse.spmatrix, rhs: np.ndarray, backend: str = "auto") -> np.ndarray:
    """x with matrix @ x = rhs, for a symmetric positive-definite sparse matrix (n, n) (or a
    solver.energies.NormalOperator, assembled here)."""
    matrix = as_matrix(matrix)
    if backend == "auto":
        backend = "cholespy" if HAVE_CHOLESPY else "splu"
    if backend == "cholespy":
        x = np.zeros_like(rhs)
        cholesky(matrix).solve(np.ascontiguousarray(rhs, dtype=np.float64), x)
        return x
    if backend == "splu":
        return splinalg.splu(sparse.csc_matrix(matrix), permc_spec="COLAMD").solve(rhs)
    if backend == "spsolve":
        return splinalg.spsolve(sparse.csc_matrix(matrix), rhs)
    raise ValueError(f"unknown linear solver backend {backend!r}")
