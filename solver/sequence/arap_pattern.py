"""The ARAP terms' normal equations on a fixed sparsity pattern, assembled directly.

For an edge (j, l) with scale c and arm a (solver.energies.arap: a = R_j (g_l - g_j); the pose ARAP's
a = R_j R_j(ref)ᵀ (y_l - y_j)), the residual r = c (a + x_j - x_l) has the Jacobian c [A  I  -I] on
(ω_j, t_j, t_l) with A = -[a]×, so, with Aᵀ = [a]× and AᵀA = |a|² I - a aᵀ,

    JᵀJ = c² [[ |a|² I - a aᵀ,   [a]×,  -[a]× ],          Jᵀr = c [ a × r,  r,  -r ].
              [ -[a]×,            I,     -I   ],
              [  [a]×,           -I,      I   ]]

The 81 entries of every edge land at positions of a CSR pattern that depends on the edges only; it is
built once per graph (ArapPattern), and each assembly is one bincount into it. The generic path (build
the stacked Jacobian as COO, convert, Jᵀ J by sparse products) took ~6 ms per term at 318 nodes and
2544 edges; this takes ~1 ms (measured in bench/SEQUENCES.md). Same matrix up to rounding.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from ..deformation import DOF, NodeTransforms, skew
from ..energies import ArapTerm
from .pose_arap import PoseArapTerm


class ArapPattern:
    """The CSR pattern of JᵀJ for the directed `edges` (E, 2) of a graph with `num_nodes` nodes (6 unknowns each),
    and where each edge's 9x9 block (unknowns ω_j, t_j, t_l) goes in it."""

    def __init__(self, edges: np.ndarray, num_nodes: int):
        j, l = edges[:, 0], edges[:, 1]
        e = len(edges)
        unknowns = np.concatenate([DOF * j[:, None] + np.arange(6), DOF * l[:, None] + 3 + np.arange(3)], axis=1)
        n = DOF * num_nodes
        rows = np.repeat(unknowns, 9, axis=1).astype(np.int64)                   # (E, 81): entry 9 a + b
        cols = np.tile(unknowns, (1, 9)).astype(np.int64)
        keys, position = np.unique((rows * n + cols).ravel(), return_inverse=True)
        position = position.reshape(e, 3, 3, 3, 3).transpose(0, 1, 3, 2, 4)       # (E, A, B, i, k): a = 3A+i, b = 3B+k
        self.indices = (keys % n).astype(np.int32)
        self.indptr = np.searchsorted(keys // n, np.arange(n + 1)).astype(np.int32)
        self.size = n
        # the blocks that vary with the arms: (0,0) |a|²I - aaᵀ, (0,1) [a]×, (0,2) -[a]×, (1,0) -[a]×, (2,0) [a]×
        self._varying = np.concatenate([position[:, a, b].ravel() for a, b in ((0, 0), (0, 1), (0, 2), (1, 0), (2, 0))])
        # the constant ones: (1,1) I, (1,2) -I, (2,1) -I, (2,2) I
        eye = np.broadcast_to(np.eye(3), (e, 3, 3)).ravel()
        self._constant = sum(sign * np.bincount(position[:, a, b].ravel(), weights=eye, minlength=len(keys))
                             for (a, b), sign in (((1, 1), 1.0), ((1, 2), -1.0), ((2, 1), -1.0), ((2, 2), 1.0)))
        self._grad_index = np.concatenate([(DOF * j[:, None] + np.arange(6)), DOF * l[:, None] + 3 + np.arange(3)],
                                          axis=1).ravel()                         # (E * 9,)
        self.edges = edges

    def normal_equations(self, scale: float, arms: np.ndarray, residuals: np.ndarray):
        """JᵀJ (6M, 6M) CSR, Jᵀr (6M,) and r·r of an ARAP term with scale c, arms (E, 3) and residuals (E, 3)."""
        cross = skew(arms)                                                        # (E, 3, 3)
        top = -cross @ cross                                                      # [a]×ᵀ[a]× = |a|² I - a aᵀ
        varying = np.concatenate([top.ravel(), cross.ravel(), -cross.ravel(), -cross.ravel(), cross.ravel()])
        data = np.bincount(self._varying, weights=varying, minlength=len(self.indices))
        data += self._constant
        data *= scale * scale
        hess = sparse.csr_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))
        grad_blocks = np.concatenate([np.cross(arms, residuals), residuals, -residuals], axis=1)   # (E, 9)
        grad = scale * np.bincount(self._grad_index, weights=grad_blocks.ravel(), minlength=self.size)
        return hess, grad, float(np.einsum("ei,ei->", residuals, residuals))


class _OnPattern:
    """normal_equations of an ArapTerm (or subclass) through its graph's ArapPattern."""

    pattern: ArapPattern

    def normal_equations(self, transforms: NodeTransforms):
        j, l = self.edges[:, 0], self.edges[:, 1]
        arms = self._arms(transforms)
        nodes, t = transforms.nodes, transforms.translations
        residuals = self.scale * (arms + nodes[j] + t[j] - nodes[l] - t[l])
        return self.pattern.normal_equations(self.scale, arms, residuals)


class PatternArapTerm(_OnPattern, ArapTerm):
    """solver.energies.ArapTerm with its normal equations assembled on `pattern` (an ArapPattern of the same edges)."""

    def __init__(self, edges, weight, spacing, num_nodes, pattern: ArapPattern):
        super().__init__(edges, weight, spacing, num_nodes)
        self.pattern = pattern


class PatternPoseArapTerm(_OnPattern, PoseArapTerm):
    """pose_arap.PoseArapTerm with its normal equations assembled on `pattern`."""

    def __init__(self, edges, weight, spacing, num_nodes, reference, pattern: ArapPattern):
        super().__init__(edges, weight, spacing, num_nodes, reference)
        self.pattern = pattern
