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
    for _ in range(MAX_RETRIES):
        damped = hess + sparse.diags(state.mu * (diag + floor), format="csr")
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
