"""A sparse Cholesky factor reused over many similar systems, as the preconditioner of conjugate gradients.

Used by the pair registration (one StageFactors per graph level: measured over the 43 benchmark cases, wall
time x0.66 for the defaults, x0.77 for RegistrationParams.fast(), errors the same but for the chaotic
cow 2-8, 2.03 -> 2.22 %) and by sequence tracking.

Tracking solves one normal-equation system per Gauss-Newton step, A_k δ = b, and consecutive systems differ
little (same graph, same data sample, slightly moved correspondences and rotations). Factoring A_k costs
~20 ms at 318 nodes; one CG iteration preconditioned by the factor L of an earlier A_0,

    z = (L Lᵀ)⁻¹ r = A_0⁻¹ r,

costs a matrix-vector product and two triangular solves (~0.4 ms), and CG needs a handful of them while
A_0 is close to A_k. The factor is rebuilt (and the system then solved directly with it) when CG has not
reached ‖r‖ ≤ tolerance ‖b‖ within `max_iterations`, or the size changes.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from .energies.operator import as_matrix
from .linear import HAVE_CHOLESPY, cholesky

REUSE_TOLERANCE = 1e-4
"""CG on a reused factor stops at ‖r‖ ≤ this x ‖b‖ (Gauss-Newton steps need no more; measured against 1e-6 on
the crane, gallop and cow: errors the same to ±0.003 %, noisy crane 1752 -> 1296 CG iterations and 6 -> 2
factorizations)."""
REUSE_MAX_ITERATIONS = 25
"""Above this many CG iterations the factor is stale: it is rebuilt on the current matrix."""


def factor_spd(matrix: sparse.spmatrix):
    """A callable rhs (n,) -> (n,) solving with the sparse Cholesky (or LU) factorization of `matrix` (n, n)
    (a sparse matrix, or a solver.energies.NormalOperator, assembled for it)."""
    matrix = as_matrix(matrix)
    if HAVE_CHOLESPY:
        chol = cholesky(matrix)

        def solve(b):
            b = np.ascontiguousarray(b, dtype=np.float64)
            x = np.zeros_like(b)
            chol.solve(b, x)
            return x
        return solve
    from scipy.sparse import linalg as splinalg
    return splinalg.splu(sparse.csc_matrix(matrix), permc_spec="COLAMD").solve


def pcg_with(matrix, rhs: np.ndarray, precondition, tolerance: float, max_iterations: int, start=None):
    """Preconditioned CG on matrix @ x = rhs (matrix SPD, (n, n): anything with `@`, e.g. a NormalOperator);
    precondition: callable r -> M⁻¹ r.

    Starts from `start` (default M⁻¹ rhs). Returns x, iterations taken and whether ‖r‖ ≤ tolerance ‖b‖.
    """
    x = precondition(rhs) if start is None else start.copy()
    r = rhs - matrix @ x
    target = tolerance * max(float(np.linalg.norm(rhs)), 1e-300)
    if np.linalg.norm(r) <= target:
        return x, 0, True
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    for it in range(1, max_iterations + 1):
        q = matrix @ p
        pq = float(p @ q)
        if not pq > 0:
            return x, it, False
        alpha = rz / pq
        x += alpha * p
        r -= alpha * q
        if np.linalg.norm(r) <= target:
            return x, it, True
        z = precondition(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, max_iterations, False


class ReusedFactor:
    """solve(matrix, rhs): CG preconditioned by the factor of an earlier matrix; refactors when that is stale.

    slots : factors kept (of the most recent matrices that needed one). With more than one, each solve takes the
            factor whose matrix diagonal is nearest the current one (2-norm of the difference), and a refactor
            replaces the factor that just failed, else the least recently used. Sequence tracking keeps 2: a cropped
            frame between full ones needs its own factor,
            and the full frames after it go back to theirs instead of refactoring again (measured on the cropped
            crane: 12 -> 3 factorizations while tracking, the same results to 4 digits).
    counts: "factorizations", "cg_iterations", "solves".
    """

    accepts_operator = True
    """Solves with a solver.energies.NormalOperator as well as a sparse matrix (CG needs only its products; a
    refactor assembles it): lm_step may then keep the data terms' JᵀJ factored (normal_operator_all)."""

    def __init__(self, tolerance: float = REUSE_TOLERANCE, max_iterations: int = REUSE_MAX_ITERATIONS,
                 slots: int = 1):
        self.tolerance = tolerance
        self.max_iterations = max_iterations
        self.slots = max(int(slots), 1)
        self.kept: list[tuple] = []        # (factor, diagonal (n,)), most recently used last
        self.counts = {"factorizations": 0, "cg_iterations": 0, "solves": 0}

    @property
    def factor(self):
        """The most recently used factor (None before the first solve)."""
        return self.kept[-1][0] if self.kept else None

    def refactor(self, matrix) -> None:
        if len(self.kept) >= self.slots:
            self.kept.pop(0)
        self.kept.append((factor_spd(matrix), np.asarray(matrix.diagonal(), dtype=np.float64)))
        self.counts["factorizations"] += 1

    def _nearest(self, matrix):
        """Index in self.kept of the factor to try for `matrix` (None: none of its size)."""
        n = matrix.shape[0]
        same = [k for k, (_, d) in enumerate(self.kept) if len(d) == n]
        if len(same) <= 1:
            return same[0] if same else None
        diag = np.asarray(matrix.diagonal(), dtype=np.float64)
        return min(same, key=lambda k: float(np.linalg.norm(self.kept[k][1] - diag)))

    def __call__(self, matrix, rhs: np.ndarray) -> np.ndarray:
        self.counts["solves"] += 1
        k = self._nearest(matrix)
        if k is not None:
            self.kept.append(self.kept.pop(k))
            x, iterations, ok = pcg_with(matrix, rhs, self.factor, self.tolerance, self.max_iterations)
            self.counts["cg_iterations"] += iterations
            if ok:
                return x
            if len(self.kept) >= self.slots:
                self.kept.pop()    # slots full: the factor that just failed makes room, the other one stays
        self.refactor(matrix)
        return self.factor(rhs)


class StageFactors:
    """One ReusedFactor per stiffness stage: the stages' systems differ by their ARAP weight (a factor 10), so a
    factor from one stage preconditions the other poorly (measured: gallop refactored 37 times in 94 solves
    with one shared factor). slots: each ReusedFactor's. shared: one ReusedFactor for every stage instead (the
    stretch refinement's soft elastic stages, whose systems the data term dominates: measured 2 factorizations
    instead of 4, of 12 unknowns per node, on most benchmark pairs, with the same steps)."""

    def __init__(self, slots: int = 1, shared: bool = False, tolerance: float = REUSE_TOLERANCE):
        self.slots = slots
        self.shared = shared
        self.tolerance = tolerance
        self.by_stage: dict = {}

    def stage(self, key) -> ReusedFactor:
        if self.shared:
            key = 0
        if key not in self.by_stage:
            self.by_stage[key] = ReusedFactor(self.tolerance, slots=self.slots)
        return self.by_stage[key]

    @property
    def counts(self) -> dict:
        out = {"factorizations": 0, "cg_iterations": 0, "solves": 0}
        for solver in self.by_stage.values():
            for k, v in solver.counts.items():
                out[k] += v
        return out

    def last_factor(self, key):
        """The most recently used factor of stage `key` (None if that stage never factored)."""
        solver = self.by_stage.get(key)
        return None if solver is None else solver.factor
