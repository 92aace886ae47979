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
from ..linear import solve_spd
from ..reused_factor import factor_spd, pcg_with

DIRECT_MAX_UNKNOWNS = 3000
"""Above this many unknowns (all frames) "auto" solves the joint system by block-preconditioned CG."""
PCG_TOLERANCE = 1e-8
"""CG stops when ‖r‖ ≤ this x ‖b‖."""
PCG_MAX_ITERATIONS = 300
REFINE_TOLERANCE = 1e-4
"""CG of the refinement's joint step (JointPreconditioner) stops at ‖r‖ ≤ this x ‖b‖: a Gauss-Newton step needs no
more (measured against 1e-8: errors the same to the digit on the crane, gallop and cow; the noisy crane's step
converges on the shared factor, without the 16 block factorizations). 1e-5 -> 1e-4 with the robust refinement
(whose edge weights change every pass, so the kept block factors go stale more often): noisy cow 665 -> 573 CG
iterations and 8 -> 5 rounds of block factorizations (linear solves 5.3 -> 3.9 s), noisy crane 102 -> 82
iterations, gallop 310 -> 262; errors the same to 0.001 % (the tracking's REUSE_TOLERANCE is 1e-4 too)."""
SHARED_MAX_ITERATIONS = 60
"""CG preconditioned by one shared factor, or by block factors kept from an earlier pass, gives up after this many
iterations (then the blocks are factored), until a fresh factorization has shown what it costs (REFACTOR_ITERATIONS)."""
REFACTOR_ITERATIONS = 25
"""Factoring the blocks costs about as much as this many CG iterations on the joint system (measured: 0.35 s against
12.5 ms per iteration on the noisy cow, 0.18 s against 8.3 ms on the gallop). So once fresh factors have shown how
many iterations they need (counted from the kept one's iterate when CG went on from one), a kept preconditioner gets
that many plus this many before the blocks are factored again; and one that failed is not tried again for the next
1, 2, 4, ... solves (doubling while it keeps failing, back to 1 when it succeeds): the robust refinement's edge
weights change every pass, and on the noisy cow the kept factors failed all 60 iterations on 7 of 9 passes, where
fresh ones converge in 11-14. After giving up, CG on the fresh factors goes on from the kept one's iterate (from
the fresh factors' own start if that iterate is not finite)."""


class BlockJacobi:
    """Solves with the diagonal blocks (size `block`) of a sparse SPD matrix, each factored once."""

    def __init__(self, matrix: sparse.csr_matrix, block: int):
        self.block = block
        self.count = matrix.shape[0] // block
        self.solvers = []
        for t in range(self.count):
            sl = slice(t * block, (t + 1) * block)
            self.solvers.append(factor_spd(matrix[sl, sl]))

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        out = np.empty_like(rhs)
        for t, solve in enumerate(self.solvers):
            sl = slice(t * self.block, (t + 1) * self.block)
            out[sl] = solve(rhs[sl])
        return out


class SharedBlock:
    """One factor (of a matrix like every frame's block, e.g. the tracking's last) applied to all blocks."""

    def __init__(self, factor, block: int):
        self.factor = factor
        self.block = block

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        per_frame = np.ascontiguousarray(rhs.reshape(-1, self.block).T)                   # (6M, T)
        return np.ascontiguousarray(self.factor(per_frame).T).ravel()


def pcg(matrix: sparse.csr_matrix, rhs: np.ndarray, block: int, tolerance: float = PCG_TOLERANCE,
        max_iterations: int = PCG_MAX_ITERATIONS, preconditioner=None, start=None):
    """x with matrix @ x ≈ rhs by block-Jacobi preconditioned CG (the blocks factored here unless a
    `preconditioner` with .solve(r) is given), from `start` if given. Returns x and the iterations taken."""
    pre = BlockJacobi(matrix, block) if preconditioner is None else preconditioner
    x, iterations, _ = pcg_with(matrix, rhs, pre.solve, tolerance, max_iterations, start)
    return x, iterations


class JointPreconditioner:
    """The preconditioner carried over the refinement's passes: first one shared factor on every block
    (SharedBlock, e.g. the tracking's last), then the per-frame block factors of the latest pass that
    needed them (BlockJacobi). Each is kept while CG on it converges within its budget (SHARED_MAX_ITERATIONS;
    after a block factorization, REFACTOR_ITERATIONS more than the fresh factors took), and replaced by BlockJacobi
    of the current matrix when it does not, CG then going on from where the kept one stopped; after a failure kept
    block factors sit out the next solves (REFACTOR_ITERATIONS)."""

    def __init__(self, block: int, shared=None, tolerance: float = REFINE_TOLERANCE, share_first: bool = False):
        self.block = block
        self.tolerance = tolerance
        self.current = None if shared is None else SharedBlock(shared, block)
        self.share_first = share_first and shared is None
        self.fresh_iterations: int | None = None     # CG iterations right after the latest block factorization
        self.sit_out = 0                              # solves left before a kept preconditioner is tried again
        self.backoff = 1
        self.counts = {"refactors": 0}

    def solve(self, matrix, rhs: np.ndarray):
        """x and the CG iterations taken."""
        taken = 0
        x = None
        if self.share_first:            # the middle frame's block of the first matrix, for every block
            self.share_first = False
            middle = (matrix.shape[0] // self.block) // 2
            sl = slice(middle * self.block, (middle + 1) * self.block)
            self.current = SharedBlock(factor_spd(matrix[sl, sl]), self.block)
            self.counts["refactors"] += 1
        if self.current is not None and self.sit_out > 0:
            self.sit_out -= 1
        elif self.current is not None:
            budget = SHARED_MAX_ITERATIONS
            if self.fresh_iterations is not None:
                budget = min(budget, self.fresh_iterations + REFACTOR_ITERATIONS)
            x, taken, ok = pcg_with(matrix, rhs, self.current.solve, self.tolerance, budget)
            if ok:
                self.backoff = 1
                return x, taken
            if isinstance(self.current, BlockJacobi):      # a shared factor is tried once, whatever it gives
                self.sit_out, self.backoff = self.backoff, 2 * self.backoff
            if not np.all(np.isfinite(x)):
                x = None
        self.current = BlockJacobi(matrix, self.block)
        self.counts["refactors"] += 1
        x, more = pcg(matrix, rhs, self.block, self.tolerance, preconditioner=self.current, start=x)
        self.fresh_iterations = more
        return x, taken + more


def solve_joint(matrix, rhs, block: int, method: str = "auto", preconditioner: JointPreconditioner | None = None):
    """The joint system, by `method` ("auto", "direct" or "pcg"). Returns x and CG iterations (0 if direct).

    preconditioner : for "pcg", a JointPreconditioner carried over calls (default: the blocks factored here)
    """
    if method == "auto":
        method = "direct" if matrix.shape[0] <= DIRECT_MAX_UNKNOWNS else "pcg"
    if method == "direct":
        return solve_spd(matrix, rhs), 0
    if method == "pcg":
        if preconditioner is not None:
            return preconditioner.solve(matrix, rhs)
        return pcg(matrix, rhs, block)
    raise ValueError(f"unknown joint solver {method!r}")


def joint_lm_step(terms, transforms, state: LMState, block: int, method: str = "auto",
                  preconditioner: JointPreconditioner | None = None):
    """solver.gauss_newton.lm_step on the joint system, with its solver chosen by `method`.

    Returns (new transforms, energy before, energy after); state.timings also gets "cg_iterations".
    """
    def solve(matrix, rhs):
        step, iterations = solve_joint(matrix.tocsr(), rhs, block, method, preconditioner)
        state.timings["cg_iterations"] = state.timings.get("cg_iterations", 0) + iterations
        return step

    return lm_step(terms, transforms, state, solve=solve)
