"""One Levenberg-Marquardt step on stacked residuals, with correspondences held fixed.

With r(x) the stacked residuals and J = ∂r/∂x at the current transforms, the step solves

    (JᵀJ + μ (diag(JᵀJ) + ε I)) δ = -Jᵀr

and is accepted when the energy r·r drops; otherwise μ grows and the step is retried.
μ shrinks after a success, so near convergence the step is plain Gauss-Newton.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse

from .deformation import NodeTransforms
from .energies import normal_equations_all, total_energy
from .linear import solve_spd

MU_INITIAL = 1e-4
MU_MIN = 1e-8
MU_MAX = 1e8
MU_UP = 8.0
MU_DOWN = 3.0
MAX_RETRIES = 8
DIAG_FLOOR = 1e-9
"""ε: relative to the mean diagonal, so a direction no term constrains still has a tiny pivot."""


@dataclass
class LMState:
    """The damping carried from step to step, and time spent per phase (seconds)."""

    mu: float = MU_INITIAL
    timings: dict = field(default_factory=lambda: {"assembly": 0.0, "linear_solve": 0.0, "evaluate": 0.0})


def lm_step(terms, transforms: NodeTransforms, state: LMState,
            solve=solve_spd, assemble=normal_equations_all) -> tuple[NodeTransforms, float, float]:
    """Take one accepted LM step (or none, if no retry lowers the energy).

    solve : callable(matrix (n, n) sparse SPD, rhs (n,)) -> (n,), the linear solver
    assemble : callable(terms, transforms) -> (JᵀJ, Jᵀr, r·r): normal_equations_all, or
               solver.energies.normal_operator_all for a solver that takes a NormalOperator (reused_factor)
    Returns (new transforms, energy before, energy after).
    """
    t0 = time.perf_counter()
    hess, grad, energy0 = assemble(terms, transforms)
    diag = hess.diagonal()
    floor = DIAG_FLOOR * max(float(diag.mean()), 1e-300)
    t1 = time.perf_counter()
    state.timings["assembly"] += t1 - t0
    damping = Damping(hess)
    for _ in range(MAX_RETRIES):
        damped = damping(state.mu * (diag + floor))
        t2 = time.perf_counter()
        step = solve(damped, -grad)
        t3 = time.perf_counter()
        state.timings["linear_solve"] += t3 - t2
        candidate = transforms.updated(step)
        energy1 = total_energy(terms, candidate)
        state.timings["evaluate"] += time.perf_counter() - t3
        if np.isfinite(energy1) and energy1 <= energy0:
            state.mu = max(state.mu / MU_DOWN, MU_MIN)
            return candidate, energy0, energy1
        state.mu = min(state.mu * MU_UP, MU_MAX)
    return transforms, energy0, energy0


class Damping:
    """matrix + diag(values) for one matrix and several values (the retries of a step), the same as
    `matrix + sparse.diags(values, format="csr")` bit for bit.

    A CSR matrix with sorted indices, no explicit zeros and every diagonal entry stored gets the values added on a
    copy of its diagonal (the sum scipy forms: the same pattern, the same additions); any other matrix (or a
    NormalOperator) is added to the diagonal matrix, built as CSR directly."""

    def __init__(self, matrix):
        self.matrix = matrix
        self.positions = None
        if isinstance(matrix, sparse.csr_matrix) and matrix.shape[0] == matrix.shape[1] and matrix.has_canonical_format:
            n = matrix.shape[0]
            rows = np.repeat(np.arange(n, dtype=matrix.indices.dtype), np.diff(matrix.indptr))
            positions = np.flatnonzero(matrix.indices == rows)
            if len(positions) == n and np.all(matrix.data != 0):
                self.positions = positions

    def __call__(self, values: np.ndarray):
        values = np.asarray(values, dtype=np.float64)
        if self.positions is not None and np.all(values != 0):
            out = self.matrix.copy()
            out.data[self.positions] += values
            return out
        n = len(values)
        keep = np.flatnonzero(values != 0)                 # sparse.diags stores no zeros either
        indptr = np.zeros(n + 1, dtype=np.int32)
        indptr[1:] = np.cumsum(values != 0)
        return self.matrix + sparse.csr_matrix((values[keep], keep.astype(np.int32), indptr), shape=(n, n))
