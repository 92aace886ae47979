"""Thin-plate-spline-like smoothness: second differences (graph Laplacian) of the node displacements.

With t_j the displacement of node j (it moves from g_j to g_j + t_j) and N(j) its graph
neighbours, the umbrella Laplacian

    r_j = s (t_j - (1/|N(j)|) Σ_{l ∈ N(j)} t_l)                                 (3 rows)
    ∂r_j/∂t_j = s I,     ∂r_j/∂t_l = -(s/|N(j)|) I,

vanishes for a displacement that varies linearly over the neighbourhood (a uniform stretch,
shear or translation), so it allows stretch and charges bending: a discrete ∫‖∇²u‖².
s = √(λ/M) (h_ref/h)²: the second difference over a spacing h is h² times the displacement's
curvature, so the cost of a given bend does not depend on the graph resolution.

It acts on translations only, with either node kind; on affine nodes (solver.affine) the
regularizer adds a weak AffineConsistencyTerm to tie each A_j to the displacement field.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from .arap import REFERENCE_SPACING


class LaplacianTerm:
    """edges (E, 2) with both directions; weight λ; spacing h; dof unknowns per node (t at dof-3..dof-1)."""

    def __init__(self, edges: np.ndarray, weight: float, spacing: float, num_nodes: int, dof: int):
        self.num_nodes = num_nodes
        self.dof = dof
        self.scale = np.sqrt(weight / max(num_nodes, 1)) * (REFERENCE_SPACING / spacing) ** 2
        j, l = edges[:, 0], edges[:, 1]
        degree = np.bincount(j, minlength=num_nodes).astype(np.float64)
        inv = np.divide(1.0, degree, out=np.zeros_like(degree), where=degree > 0)
        adjacency = sparse.csr_matrix((inv[j], (j, l)), shape=(num_nodes, num_nodes))
        self.laplacian = (sparse.identity(num_nodes, format="csr") - adjacency).tocsr()   # (M, M)
        lap = sparse.kron(self.laplacian, sparse.identity(3), format="coo")               # (3M, 3M)
        col_node, col_d = lap.col // 3, lap.col % 3
        self._jac = sparse.csr_matrix((self.scale * lap.data, (lap.row, col_node * dof + dof - 3 + col_d)),
                                      shape=(3 * num_nodes, dof * num_nodes))

    def residuals(self, transforms) -> np.ndarray:
        return (self.scale * (self.laplacian @ transforms.translations)).ravel()

    def linearize(self, transforms):
        return self.residuals(transforms), self._jac

    def normal_equations(self, transforms):
        """JᵀJ, Jᵀr and r·r."""
        r = self.residuals(transforms)
        jt = self._jac.T.tocsr()
        return (jt @ self._jac).tocsr(), jt @ r, float(r @ r)
