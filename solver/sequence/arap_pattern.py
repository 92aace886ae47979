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
from .trajectory import TranslationPriorTerm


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
        blocks = ((1, 1), (1, 2), (2, 1), (2, 2))
        self._constant_position = np.concatenate([position[:, a, b].reshape(e, 9) for a, b in blocks], axis=1)
        self._constant_value = np.concatenate([sign * np.eye(3).ravel() for sign in (1.0, -1.0, -1.0, 1.0)])  # (36,)
        self._constant = self._constants(None)
        self._grad_index = np.concatenate([(DOF * j[:, None] + np.arange(6)), DOF * l[:, None] + 3 + np.arange(3)],
                                          axis=1).ravel()                         # (E * 9,)
        self.edges = edges
        # where the diagonal entries (u, u) of the translation unknowns sit (-1: not in the pattern)
        translations = (DOF * np.arange(num_nodes)[:, None] + 3 + np.arange(3)).ravel()
        where = np.minimum(np.searchsorted(keys, translations * n + translations), len(keys) - 1)
        self.translation_diagonal = np.where(keys[where] == translations * n + translations, where, -1)
        self.translation_unknowns = translations

    def matrix(self, data: np.ndarray) -> sparse.csr_matrix:
        """The (6M, 6M) CSR matrix with the pattern's entries `data`."""
        return sparse.csr_matrix((data, self.indices, self.indptr), shape=(self.size, self.size))

    def normal_equations(self, scale: float, arms: np.ndarray, residuals: np.ndarray):
        """JᵀJ (6M, 6M) CSR, Jᵀr (6M,) and r·r of an ARAP term with scale c, arms (E, 3) and residuals (E, 3)."""
        data, grad, energy = self.values(scale, arms, residuals)
        return self.matrix(data), grad, energy

    def _constants(self, edge_weights: np.ndarray | None) -> np.ndarray:
        """The arm-independent entries (the ±I blocks), each edge's times its weight (E,) when given."""
        values = np.broadcast_to(self._constant_value, self._constant_position.shape)
        if edge_weights is not None:
            values = values * edge_weights[:, None]
        return np.bincount(self._constant_position.ravel(), weights=values.ravel(), minlength=len(self.indices))

    def values(self, scale: float, arms: np.ndarray, residuals: np.ndarray, edge_weights: np.ndarray | None = None):
        """normal_equations with JᵀJ as its pattern entries (nnz,). With edge_weights w (E,), edge e's rows of J
        are scaled by √w_e (ArapTerm's edge weights): its JᵀJ block by w_e, its Jᵀr by √w_e, and `residuals`
        are the weighted ones."""
        cross = skew(arms)                                                        # (E, 3, 3)
        top = -cross @ cross                                                      # [a]×ᵀ[a]× = |a|² I - a aᵀ
        if edge_weights is not None:
            cross = cross * edge_weights[:, None, None]
            top = top * edge_weights[:, None, None]
        varying = np.concatenate([top.ravel(), cross.ravel(), -cross.ravel(), -cross.ravel(), cross.ravel()])
        data = np.bincount(self._varying, weights=varying, minlength=len(self.indices))
        data += self._constant if edge_weights is None else self._constants(edge_weights)
        data *= scale * scale
        grad_blocks = np.concatenate([np.cross(arms, residuals), residuals, -residuals], axis=1)   # (E, 9)
        if edge_weights is not None:
            grad_blocks = grad_blocks * np.sqrt(edge_weights)[:, None]
        grad = scale * np.bincount(self._grad_index, weights=grad_blocks.ravel(), minlength=self.size)
        return data, grad, float(np.einsum("ei,ei->", residuals, residuals))


class _OnPattern:
    """normal_equations of an ArapTerm (or subclass) through its graph's ArapPattern."""

    pattern: ArapPattern

    def pattern_values(self, transforms: NodeTransforms):
        """JᵀJ as pattern entries, Jᵀr and r·r."""
        arms = self._arms(transforms)
        residuals = self._weighted(self.scale * self._mismatch(transforms, arms))
        weights = None if self.edge_factor is None else self.edge_factor ** 2
        return self.pattern.values(self.scale, arms, residuals, weights)

    def normal_equations(self, transforms: NodeTransforms):
        data, grad, energy = self.pattern_values(transforms)
        return self.pattern.matrix(data), grad, energy


class PatternSum:
    """The normal equations of a frame's regularizers summed on one ArapPattern: the ARAP terms on that pattern
    and the translation priors (trajectory.TranslationPriorTerm: JᵀJ = c² on the translation diagonal,
    Jᵀr = c r there) add their entries to one array, so the sum is one CSR matrix built once instead of one
    sparse addition per term; other terms (landmarks) are added as matrices."""

    def __init__(self, terms: list, pattern: ArapPattern):
        diagonal_ok = bool((pattern.translation_diagonal >= 0).all())
        self.on_pattern = [t for t in terms if isinstance(t, _OnPattern) and t.pattern is pattern]
        self.priors = [t for t in terms if diagonal_ok and isinstance(t, TranslationPriorTerm)]
        self.others = [t for t in terms if not any(t is u for u in self.on_pattern + self.priors)]
        self.pattern = pattern
        self.terms = terms

    def normal_equations(self, transforms: NodeTransforms):
        p = self.pattern
        data = np.zeros(len(p.indices))
        grad = np.zeros(p.size)
        energy = 0.0
        for term in self.on_pattern:
            d, g, e = term.pattern_values(transforms)
            data += d
            grad += g
            energy += e
        for term in self.priors:
            r = term.residuals(transforms)                                        # (3M,), row 3j + d
            data[p.translation_diagonal] += term.scale ** 2
            grad[p.translation_unknowns] += term.scale * r
            energy += float(r @ r)
        hess = p.matrix(data)
        for term in self.others:
            h, g, e = term.normal_equations(transforms)
            hess = hess + h
            grad = grad + g
            energy += e
        return hess, grad, energy

    def residuals(self, transforms: NodeTransforms) -> np.ndarray:
        return np.concatenate([term.residuals(transforms) for term in self.terms])


class PatternArapTerm(_OnPattern, ArapTerm):
    """solver.energies.ArapTerm (with optional edge weights) with its normal equations assembled on `pattern` (an
    ArapPattern of the same edges)."""

    def __init__(self, edges, weight, spacing, num_nodes, pattern: ArapPattern, edge_weights=None):
        super().__init__(edges, weight, spacing, num_nodes, edge_weights)
        self.pattern = pattern


class PatternPoseArapTerm(_OnPattern, PoseArapTerm):
    """pose_arap.PoseArapTerm with its normal equations assembled on `pattern`."""

    def __init__(self, edges, weight, spacing, num_nodes, reference, pattern: ArapPattern):
        super().__init__(edges, weight, spacing, num_nodes, reference)
        self.pattern = pattern
