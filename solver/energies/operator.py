"""JᵀJ of a sum of terms, applied to vectors without forming the data terms' products.

The data terms' normal matrix is Bᵀ Q B (solver.energies.data: B (3U, n) the sparse point Jacobian, Q the
per-point 3x3 metrics). Forming it is the dearest part of a Gauss-Newton step on a point sample, while conjugate
gradients on a reused factor (solver.reused_factor) only needs products with it,

    (Bᵀ Q B) x = Bᵀ (Q (B x)),

one pass over the points' Jacobian blocks (solver.kernels.blocks), a handful of times per step. NormalOperator keeps
the data parts factored (B, Q), the other terms as one assembled sparse matrix S and a diagonal d,

    A = Σ_i B_iᵀ Q_i B_i + S + diag(d),

and gives what the step needs: A @ x, A's diagonal (Levenberg-Marquardt damping, the choice of a kept factor)
and, when a factor has to be rebuilt, the assembled matrix (tocsr).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import sparse

from ..kernels import blocks


@dataclass(frozen=True)
class FactoredPart:
    """Bᵀ Q B (n, n), n = D M, kept as the point Jacobian's local blocks (solver.kernels.blocks.PointJacobian) and
    the symmetric metrics Q (U, 3, 3); its diagonal (n,) computed once."""

    jacobian: blocks.PointJacobian
    metrics: np.ndarray
    num_nodes: int

    @property
    def size(self) -> int:
        return self.jacobian.dof * self.num_nodes

    @cached_property
    def diagonal(self) -> np.ndarray:
        return blocks.normal_diagonal(self.jacobian, self.metrics, self.num_nodes)

    def apply(self, x: np.ndarray) -> np.ndarray:
        return blocks.apply_normal(self.jacobian, self.metrics, x)

    def assemble(self) -> sparse.csr_matrix:
        return blocks.normal_matrix(self.jacobian, self.metrics, self.num_nodes)


class NormalOperator:
    """A = Σ parts (FactoredPart) + matrix (sparse (n, n) or None) + diag(added), of shape (n, n).

    Supports A @ x, A.diagonal(), A + B for a sparse matrix or another NormalOperator (a diagonal matrix, as
    Levenberg-Marquardt's damping, goes into `added`), and A.tocsr() (the assembled matrix, same as the sum of the
    terms' normal_equations up to rounding).
    """

    def __init__(self, size: int, parts: tuple = (), matrix: sparse.spmatrix | None = None,
                 added: np.ndarray | None = None):
        self.size = int(size)
        self.parts = tuple(parts)
        self.matrix = None if matrix is None else sparse.csr_matrix(matrix)
        self.added = np.zeros(self.size) if added is None else np.asarray(added, dtype=np.float64)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.size, self.size)

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        out = self.added * x
        if self.matrix is not None:
            out += self.matrix @ x
        for part in self.parts:
            out += part.apply(x)
        return out

    def diagonal(self) -> np.ndarray:
        out = self.added.copy()
        if self.matrix is not None:
            out += self.matrix.diagonal()
        for part in self.parts:
            out += part.diagonal
        return out

    def __add__(self, other) -> NormalOperator:
        if isinstance(other, NormalOperator):
            return NormalOperator(self.size, self.parts + other.parts, _sum(self.matrix, other.matrix),
                                  self.added + other.added)
        if sparse.issparse(other):
            if other.shape != self.shape:
                raise ValueError(f"shape mismatch: {other.shape} added to {self.shape}")
            if _is_diagonal(other):
                return NormalOperator(self.size, self.parts, self.matrix, self.added + other.diagonal())
            return NormalOperator(self.size, self.parts, _sum(self.matrix, other), self.added)
        return NotImplemented

    def __radd__(self, other) -> NormalOperator:
        if isinstance(other, (int, float)) and other == 0:      # sum([...]) starts from 0
            return self
        return self.__add__(other)

    def tocsr(self) -> sparse.csr_matrix:
        total = sparse.diags(self.added, format="csr")
        if self.matrix is not None:
            total = total + self.matrix
        for part in self.parts:
            total = total + part.assemble()
        return total.tocsr()


def _is_diagonal(matrix: sparse.spmatrix) -> bool:
    """Whether a square sparse matrix stores its main diagonal only (as sparse.diags makes, in DIA or CSR)."""
    n = matrix.shape[0]
    if matrix.format == "dia":
        return bool(np.array_equal(matrix.offsets, [0]))
    if matrix.format == "csr":
        return (matrix.nnz == n and np.array_equal(matrix.indptr, np.arange(n + 1))
                and np.array_equal(matrix.indices, np.arange(n)))
    return False


def _sum(a, b):
    if a is None:
        return b
    if b is None:
        return a
    return a + b


def as_matrix(matrix) -> sparse.spmatrix:
    """A sparse matrix for `matrix`: itself, or a NormalOperator assembled."""
    return matrix.tocsr() if isinstance(matrix, NormalOperator) else matrix
