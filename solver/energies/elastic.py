"""Elastic regularizer on affine nodes (solver.affine): neighbour consistency plus orthogonality.

The seeds' elastic model asks the deformation gradient to stay near a rotation,
‖∇f ∇fᵀ - I‖², while neighbouring nodes agree. With A_j the node's affine matrix (its ∇f),

consistency, per directed edge (j, l), the embedded-deformation term of Sumner et al.:

    r_jl = s (A_j (g_l - g_j) + g_j + t_j - (g_l + t_l))                        (3 rows)
    ∂r/∂A_j[d, e] = s (g_l - g_j)_e (row d),  ∂r/∂t_j = s I,  ∂r/∂t_l = -s I,

with s = √(λ/E) h_ref/h as in ARAP (a strain times h_ref, the same at any graph resolution).
It vanishes for any global affine map, so on its own it allows stretch and charges bending.

orthogonality, per node j (‖AᵀA - I‖_F = ‖AAᵀ - I‖_F, the seeds' measure):

    r_j = s_o vec(A_jᵀ A_j - I)                                                  (9 rows)
    ∂(AᵀA)_ab/∂A_de = δ_ae A_db + A_da δ_be,

with s_o = (h_ref/2) √(κ λ / M): a uniform stretch by (1 + ε) costs 3 κ λ h_ref² ε², about κ
times what ARAP charges for it. κ sets how much stretch is allowed; registration can anneal it
over the stages, from elastic_rigidity_start to elastic_rigidity (both 0.01 by default).
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from ..affine import AFFINE_DOF, AffineNodeTransforms
from .arap import REFERENCE_SPACING


def _normal_equations(term, transforms):
    r, jac = term.linearize(transforms)
    jt = jac.T.tocsr()
    return (jt @ jac).tocsr(), jt @ r, float(r @ r)


class AffineConsistencyTerm:
    """edges (E, 2) directed node pairs; weight λ; spacing h. Linear in the unknowns: J is constant.

    A stage makes a new term each step with the same edges, node positions and weight: J, Jᵀ and JᵀJ are kept for
    the CONSTANT_PARTS_KEPT most recent (edges, nodes, scale) (the same arrays, by identity), so the steps after the
    first reuse them (the same matrices bit for bit; never modified in place)."""

    CONSTANT_PARTS_KEPT = 4
    _constant_parts: dict = {}

    def __init__(self, edges: np.ndarray, weight: float, spacing: float, num_nodes: int):
        self.edges = edges
        self.num_nodes = num_nodes
        self.scale = np.sqrt(weight / max(len(edges), 1)) * REFERENCE_SPACING / spacing
        self._jac = None

    def _constant(self, nodes: np.ndarray):
        """(J, Jᵀ, JᵀJ) for these nodes, kept or computed."""
        key = (id(self.edges), id(nodes), float(self.scale), self.num_nodes)
        kept = self._constant_parts.get(key)
        if kept is not None and kept[0] is self.edges and kept[1] is nodes:
            return kept[2:]
        jac = self.jacobian(nodes)
        jt = jac.T.tocsr()
        parts = (jac, jt, (jt @ jac).tocsr())
        cache = AffineConsistencyTerm._constant_parts
        cache[key] = (self.edges, nodes) + parts     # the arrays stay referenced, so their ids are not reused
        while len(cache) > self.CONSTANT_PARTS_KEPT:
            cache.pop(next(iter(cache)), None)
        return parts

    def residuals(self, transforms: AffineNodeTransforms) -> np.ndarray:
        j, l = self.edges[:, 0], self.edges[:, 1]
        g, t = transforms.nodes, transforms.translations
        arms = np.einsum("eij,ej->ei", transforms.matrices[j], g[l] - g[j])
        return (self.scale * (arms + g[j] + t[j] - g[l] - t[l])).ravel()

    def jacobian(self, nodes: np.ndarray) -> sparse.csr_matrix:
        """J (3E, 12M), the same at every state."""
        if self._jac is None:
            j, l = self.edges[:, 0], self.edges[:, 1]
            e = len(self.edges)
            d = np.arange(3)
            rest = nodes[l] - nodes[j]                                                  # (E, 3)
            cols_a = j[:, None, None] * AFFINE_DOF + 3 * d[None, :, None] + d[None, None, :]   # (E, 3, 3)
            cols_tj = (j[:, None] * AFFINE_DOF + 9 + d)[:, :, None]                    # (E, 3, 1)
            cols_tl = (l[:, None] * AFFINE_DOF + 9 + d)[:, :, None]
            cols = np.concatenate([cols_a, cols_tj, cols_tl], axis=2)                  # (E, 3, 5)
            vals = np.concatenate([np.broadcast_to(rest[:, None, :], (e, 3, 3)), np.ones((e, 3, 1)),
                                   -np.ones((e, 3, 1))], axis=2) * self.scale
            indptr = np.arange(0, 3 * e * 5 + 1, 5)
            self._jac = sparse.csr_matrix((vals.ravel(), cols.ravel(), indptr),
                                          shape=(3 * e, AFFINE_DOF * self.num_nodes))
        return self._jac

    def linearize(self, transforms: AffineNodeTransforms):
        return self.residuals(transforms), self.jacobian(transforms.nodes)

    def normal_equations(self, transforms: AffineNodeTransforms):
        """JᵀJ (12M, 12M), Jᵀr (12M,) and r·r."""
        _, jt, gram = self._constant(transforms.nodes)
        r = self.residuals(transforms)
        return gram, jt @ r, float(r @ r)


class OrthogonalityTerm:
    """Per-node ‖A_jᵀA_j - I‖²_F; weight λ, rigidity κ."""

    def __init__(self, weight: float, rigidity: float, num_nodes: int):
        self.num_nodes = num_nodes
        self.scale = 0.5 * REFERENCE_SPACING * np.sqrt(weight * rigidity / max(num_nodes, 1))

    def residuals(self, transforms: AffineNodeTransforms) -> np.ndarray:
        a = transforms.matrices
        gram = np.einsum("mda,mdb->mab", a, a) - np.eye(3)
        return (self.scale * gram).ravel()

    def linearize(self, transforms: AffineNodeTransforms):
        a = transforms.matrices
        m = len(a)
        r = self.residuals(transforms)
        # row (j, a, b) = 9j + 3a + b; for each d: column (d, e=a) gets A_db, column (d, e=b) gets A_da
        node = np.arange(m)[:, None, None, None]
        ia = np.arange(3)[None, :, None, None]
        ib = np.arange(3)[None, None, :, None]
        dd = np.arange(3)[None, None, None, :]
        rows = np.broadcast_to(9 * node + 3 * ia + ib, (m, 3, 3, 3))
        cols_1 = np.broadcast_to(node * AFFINE_DOF + 3 * dd + ia, (m, 3, 3, 3))
        cols_2 = np.broadcast_to(node * AFFINE_DOF + 3 * dd + ib, (m, 3, 3, 3))
        at = np.transpose(a, (0, 2, 1))                       # at[m, b, d] = A_db
        vals_1 = np.broadcast_to(at[:, None, :, :], (m, 3, 3, 3))   # [m, a, b, d] = A_db
        vals_2 = np.broadcast_to(at[:, :, None, :], (m, 3, 3, 3))   # [m, a, b, d] = A_da
        jac = sparse.coo_matrix(
            (self.scale * np.concatenate([vals_1.ravel(), vals_2.ravel()]),
             (np.concatenate([rows.ravel(), rows.ravel()]), np.concatenate([cols_1.ravel(), cols_2.ravel()]))),
            shape=(9 * m, AFFINE_DOF * self.num_nodes)).tocsr()
        return r, jac

    def normal_equations(self, transforms: AffineNodeTransforms):
        """JᵀJ (12M, 12M), Jᵀr (12M,) and r·r."""
        return _normal_equations(self, transforms)
