"""As-rigid-as-possible regularizer between neighbouring graph nodes, with latent rotations.

For every directed edge (j, l) of the graph, node j's transform should carry node l to
where node l's own transform puts it:

    r_jl = s (h_ref / h) (R_j (g_l - g_j) + g_j + t_j - (g_l + t_l))

h is the node spacing, so the residual is a strain times the fixed reference spacing
h_ref, and a stretch costs the same at any graph resolution; s² = λ / E for E edges. With R_j ← exp([ω_j]×) R_j:

    ∂r/∂ω_j = -(s h_ref/h) [R_j (g_l - g_j)]×,   ∂r/∂t_j = (s h_ref/h) I,   ∂r/∂t_l = -(s h_ref/h) I.

This is the seeds' thin-shell approximation, Σ Σ ‖A_i (s_i - s_ij) - (s'_i - s'_ij)‖², with
A_i the per-node rigid frame.

Optional per-edge weights w_jl (E,) multiply each edge's squared residual (r_jl ← √w_jl r_jl); the
robust ARAP of the registration sets them by IRLS from the current residuals (arap_edge_weights).
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from ..deformation import DOF, NodeTransforms, skew

REFERENCE_SPACING = 0.04
"""h_ref: the strain is scaled by h_ref / h, so at the default node spacing the residual is in diagonal units."""


class ArapTerm:
    """edges (E, 2) directed node pairs; weight λ; spacing h; edge_weights (E,) or None (all 1)."""

    def __init__(self, edges: np.ndarray, weight: float, spacing: float, num_nodes: int,
                 edge_weights: np.ndarray | None = None):
        self.edges = edges
        self.num_nodes = num_nodes
        self.scale = np.sqrt(weight / max(len(edges), 1)) * REFERENCE_SPACING / spacing
        self.edge_factor = None if edge_weights is None else np.sqrt(np.asarray(edge_weights, dtype=np.float64))

    def _weighted(self, per_edge: np.ndarray) -> np.ndarray:
        """per_edge (E, ...) times √w_jl along its first axis (unchanged without edge weights)."""
        if self.edge_factor is None:
            return per_edge
        return per_edge * self.edge_factor.reshape((-1,) + (1,) * (per_edge.ndim - 1))

    def _arms(self, transforms: NodeTransforms) -> np.ndarray:
        j, l = self.edges[:, 0], self.edges[:, 1]
        rest = transforms.nodes[l] - transforms.nodes[j]
        return np.einsum("eij,ej->ei", transforms.rotations[j], rest)

    def _mismatch(self, transforms: NodeTransforms, arms: np.ndarray) -> np.ndarray:
        """(E, 3) a_jl + x_j - x_l with x = g + t: the unscaled residual of every edge, for its arms (E, 3)."""
        return edge_mismatch_vectors(self.edges, arms, transforms)

    def residuals(self, transforms: NodeTransforms) -> np.ndarray:
        return self._weighted(self.scale * self._mismatch(transforms, self._arms(transforms))).ravel()

    def linearize(self, transforms: NodeTransforms):
        j, l = self.edges[:, 0], self.edges[:, 1]
        arms = self._arms(transforms)
        r = self._weighted(self.scale * self._mismatch(transforms, arms)).ravel()
        e = len(self.edges)
        eye = np.broadcast_to(np.eye(3), (e, 3, 3))
        blocks = self._weighted(np.concatenate([-skew(arms), eye, -eye], axis=2) * self.scale)   # (E, 3, 9)
        cols_j = j[:, None] * DOF + np.arange(DOF)                                 # (E, 6)
        cols_l = l[:, None] * DOF + 3 + np.arange(3)                               # (E, 3)
        cols = np.broadcast_to(np.concatenate([cols_j, cols_l], axis=1)[:, None, :], blocks.shape)
        rows = np.broadcast_to((3 * np.arange(e)[:, None] + np.arange(3))[:, :, None], blocks.shape)
        jac = sparse.csr_matrix((blocks.ravel(), (rows.ravel(), cols.ravel())),
                                shape=(3 * e, DOF * self.num_nodes))
        return r, jac

    def normal_equations(self, transforms: NodeTransforms):
        """JᵀJ (6M, 6M), Jᵀr (6M,) and r·r."""
        r, jac = self.linearize(transforms)
        jt = jac.T.tocsr()
        return (jt @ jac).tocsr(), jt @ r, float(r @ r)


def edge_mismatch_vectors(edges: np.ndarray, arms: np.ndarray, transforms: NodeTransforms) -> np.ndarray:
    """(E, 3) a_jl + x_j - x_l, x = g + t: where node j's transform puts node l, minus where l's own puts it."""
    j, l = edges[:, 0], edges[:, 1]
    nodes, t = transforms.nodes, transforms.translations
    return arms + nodes[j] + t[j] - nodes[l] - t[l]       # this order of sums, as the terms always had


def arap_edge_mismatch(edges: np.ndarray, transforms: NodeTransforms) -> np.ndarray:
    """(E,) ‖R_j (g_l - g_j) + g_j + t_j - (g_l + t_l)‖: how far node j's transform misplaces node l."""
    j, l = edges[:, 0], edges[:, 1]
    arms = np.einsum("eij,ej->ei", transforms.rotations[j], transforms.nodes[l] - transforms.nodes[j])
    return np.linalg.norm(edge_mismatch_vectors(edges, arms, transforms), axis=1)
