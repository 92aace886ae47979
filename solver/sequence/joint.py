"""The joint linear system of all frames, and one Levenberg-Marquardt step on it.

The matrix A = JᵀJ + μ(diag + ε) is block-banded in time (frame-major unknowns, 6M per frame; blocks
(t, s) with |t - s| ≤ 2 from the trajectory terms). Two solvers, on the same system:

- "direct": one sparse Cholesky of A (solver.linear.solve_spd). Exact, but the factor fills in:
  the per-frame blocks of a deformation graph are nearly dense after elimination, so the cost grows
  like T (2·6M)³ and memory like T (2·6M)²: fine for short sequences and small graphs.
- "pcg": conjugate gradients on A, preconditioned by the per-frame diagonal blocks A_tt (each a
  sparse Cholesky, as in a pair registration). Linear in T: the trajectory coupling is weak next
  to each frame's data and ARAP terms, so few iterations are needed.

"auto" takes "direct" up to DIRECT_MAX_UNKNOWNS unknowns, else "pcg".
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from ..gauss_newton import LMState, lm_step
from ..linear import HAVE_CHOLESPY, solve_spd

DIRECT_MAX_UNKNOWNS = 3000
"""Above this many unknowns (all frames) "auto" solves the joint system by block-preconditioned CG."""
PCG_TOLERANCE = 1e-8
"""CG stops when ‖r‖ ≤ this x ‖b‖."""
PCG_MAX_ITERATIONS = 300


class BlockJacobi:
    """Solves with the diagonal blocks (size `block`) of a sparse SPD matrix, each factored once."""

    def __init__(self, matrix: sparse.csr_matrix, block: int):
        self.block = block
        self.count = matrix.shape[0] // block
        self.solvers = []
        for t in range(self.count):
            sl = slice(t * block, (t + 1) * block)
            self.solvers.append(_factor(matrix[sl, sl]))

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        out = np.empty_like(rhs)
        for t, solve in enumerate(self.solvers):
            sl = slice(t * self.block, (t + 1) * self.block)
            out[sl] = solve(rhs[sl])
        return out


def _factor(matrix):
    if HAVE_CHOLESPY:
        from cholespy import CholeskySolverD, MatrixType  # type: ignore
        coo = sparse.coo_matrix(matrix)
        chol = CholeskySolverD(matrix.shape[0], coo.row.astype(np.int32), coo.col.astype(np.int32),
                               coo.data.astype(np.float64), MatrixType.COO)

        def solve(b):
            x = np.zeros_like(b)
            chol.solve(np.ascontiguousarray(b, dtype=np.float64), x)
            return x
        return solve
    from scipy.sparse import linalg as splinalg
    return splinalg.splu(sparse.csc_matrix(matrix), permc_spec="COLAMD").solve


def pcg(matrix: sparse.csr_matrix, rhs: np.ndarray, block: int, tolerance: float = PCG_TOLERANCE,
        max_iterations: int = PCG_MAX_ITERATIONS):
    """x with matrix @ x ≈ rhs by block-Jacobi preconditioned CG. Returns x and the iterations taken."""
    pre = BlockJacobi(matrix, block)
    x = pre.solve(rhs)
    r = rhs - matrix @ x
    target = tolerance * max(float(np.linalg.norm(rhs)), 1e-300)
    z = pre.solve(r)
    p = z.copy()
    rz = float(r @ z)
    it = 0
    for it in range(1, max_iterations + 1):
        if np.linalg.norm(r) <= target:
            return x, it - 1
        q = matrix @ p
        alpha = rz / float(p @ q)
        x += alpha * p
        r -= alpha * q
        z = pre.solve(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, it


def solve_joint(matrix, rhs, block: int, method: str = "auto"):
    """The joint system, by `method` ("auto", "direct" or "pcg"). Returns x and CG iterations (0 if direct)."""
    if method == "auto":
        method = "direct" if matrix.shape[0] <= DIRECT_MAX_UNKNOWNS else "pcg"
    if method == "direct":
        return solve_spd(matrix, rhs), 0
    if method == "pcg":
        return pcg(matrix, rhs, block)
    raise ValueError(f"unknown joint solver {method!r}")


def joint_lm_step(terms, transforms, state: LMState, block: int, method: str = "auto"):
    """solver.gauss_newton.lm_step on the joint system, with its solver chosen by `method`.

    Returns (new transforms, energy before, energy after); state.timings also gets "cg_iterations".
    """
    def solve(matrix, rhs):
        step, iterations = solve_joint(matrix.tocsr(), rhs, block, method)
        state.timings["cg_iterations"] = state.timings.get("cg_iterations", 0) + iterations
        return step

    return lm_step(terms, transforms, state, solve=solve)
