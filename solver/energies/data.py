"""Data terms: point-to-plane and point-to-point distances of deformed points to their matches.

A pair joins a source point v (blend nodes j, weights w_j) to a target point c with the
target normal n. With plane weight α and point weight β (each already holding its λ and
normalization), the pair contributes two residuals

    point-to-plane:  r_pl = √α nᵀ (f(v) - c)
    point-to-point:  r_pt = √β (f(v) - c)                                      (3 rows)

The deformed point is linear in the node increments: δf(v) = B_v x with the 3 x 6M
point Jacobian B_v = Σ_j w_j [ -[a_j]×  I ] at columns 6j.., a_j = R_j (v - g_j) (see
solver.deformation). So

    ∂r_pl/∂x = √α nᵀ B_v,        ∂r_pt/∂x = √β B_v,

and all pairs of one source point share one 3x3 metric Q_v = Σ_pairs (α n nᵀ + β I):
the normal equations are JᵀJ = Bᵀ Q B and Jᵀr = Bᵀ Q (f - c) summed per point, which is
how `normal_equations` assembles them: per point and pair of its blend nodes one block of Bᵀ Q B, compiled
(solver.kernels); `linearize` builds the stacked rows themselves, for checks.

Forward matches, symmetric (backward) matches and landmarks are all such pairs.

With affine nodes (solver.affine, 12 unknowns per node) the point Jacobian is
B_v = Σ_j w_j [ I ⊗ (v - g_j)ᵀ   I ] at columns 12j..: linear in the unknowns, so the same
assembly applies with that B.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from ..affine import AFFINE_DOF
from ..deformation import DOF, NodeTransforms
from ..kernels import blocks
from ..kernels.pairs import pair_metrics
from .operator import FactoredPart, NormalOperator


class PointPairTerm:
    """Pairs between source points and fixed target points.

    points        : (U, 3) rest positions of the source points that take part
    point_nodes   : (U, K) blend nodes;  point_weights (U, K) blend weights
    pair_point    : (P,) index into points for each pair
    targets       : (P, 3) matched target positions;  normals (P, 3) unit target normals
    plane_weight  : (P,) α ≥ 0;  point_weight (P,) β ≥ 0

    Only the points with a pair of non-zero weight are kept: `points` (U', 3) of them, `source_index` (U',) their
    rows in the given points. `shared_deformation`, when set, is a callable(transforms) -> (arms (U, K, 3), deformed
    points (U, 3)) of all the given points (e.g. a cache shared with the matching, solver.sequence.tracking.DataSample):
    the term then takes its rows instead of deforming its points again (the same values).
    """

    shared_deformation = None
    photometric = None
    """(P,) bool, set by solver.matching.data_term when photometric pairs were appended: which pairs they are (the
    geometric pairs' statistics, e.g. solver.sequence.noise.residual_noise, leave them out); None: none."""

    def __init__(self, points, point_nodes, point_weights, pair_point, targets, normals,
                 plane_weight, point_weight, num_nodes):
        keep = (plane_weight > 0) | (point_weight > 0)
        kept = pair_point[keep]
        present = np.zeros(len(points), dtype=bool)        # np.unique(kept, return_inverse=True), by a mask
        present[kept] = True
        used = np.flatnonzero(present)
        local = (np.cumsum(present) - 1)[kept]
        self.source_index = used
        self.points = points[used]
        self.point_nodes = point_nodes[used]
        self.point_weights = point_weights[used]
        self.pair_point = local.reshape(-1)
        self.targets = targets[keep]
        self.normals = normals[keep]
        self.plane_weight = plane_weight[keep]
        self.point_weight = point_weight[keep]
        self.num_nodes = num_nodes

    def point_range(self, lo: int, hi: int) -> PointPairTerm:
        """The pairs of points lo..hi-1 (of self.points) as a term of their own (the normal equations of the terms
        of consecutive ranges sum to this term's); the same as constructing it from those pairs, without the
        np.unique."""
        part = object.__new__(PointPairTerm)
        pick = (self.pair_point >= lo) & (self.pair_point < hi)
        part.source_index = self.source_index[lo:hi]
        part.points = self.points[lo:hi]
        part.point_nodes = self.point_nodes[lo:hi]
        part.point_weights = self.point_weights[lo:hi]
        part.pair_point = self.pair_point[pick] - lo
        part.targets = self.targets[pick]
        part.normals = self.normals[pick]
        part.plane_weight = self.plane_weight[pick]
        part.point_weight = self.point_weight[pick]
        if self.photometric is not None:
            part.photometric = self.photometric[pick]
        part.num_nodes = self.num_nodes
        part.shared_deformation = self.shared_deformation
        return part

    # -- pieces ---------------------------------------------------------------
    def _deformed(self, transforms: NodeTransforms):
        """arms (U, K, 3) and deformed points (U, 3) of the term's points."""
        if self.shared_deformation is not None:
            arms, moved = self.shared_deformation(transforms)
            return arms[self.source_index], moved[self.source_index]
        return transforms.deform(self.points, self.point_nodes, self.point_weights)

    def _moved(self, transforms: NodeTransforms) -> np.ndarray:
        """The deformed points (U, 3) alone."""
        if self.shared_deformation is not None:
            return self.shared_deformation(transforms)[1][self.source_index]
        return transforms.apply(self.points, self.point_nodes, self.point_weights)

    def point_jacobian_blocks(self, transforms, arms: np.ndarray | None = None) -> blocks.PointJacobian:
        """The point Jacobian by its local blocks (solver.kernels.blocks.PointJacobian) for the transforms' kind:
        rotation nodes (6 unknowns, from the arms (U, K, 3), computed when not given) or affine nodes (12, from the
        rest offsets v - g_j)."""
        if getattr(transforms, "dof", DOF) == AFFINE_DOF:
            return blocks.PointJacobian(transforms.offsets(self.points, self.point_nodes), self.point_nodes,
                                        self.point_weights, AFFINE_DOF)
        return blocks.PointJacobian(self._deformed(transforms)[0] if arms is None else arms, self.point_nodes,
                                    self.point_weights, DOF)

    def point_jacobian(self, transforms) -> sparse.csr_matrix:
        """B (3U, dof M): rows 3u + d, the derivative of deformed point u's coordinate d."""
        return blocks.jacobian_matrix(self.point_jacobian_blocks(transforms), self.num_nodes)

    def plane_offsets(self, transforms: NodeTransforms) -> np.ndarray:
        """(P,) signed distances nᵀ(f(v) - c) of the deformed source points from their targets' tangent planes
        (unweighted; pairs with a zero plane weight included)."""
        p = self._moved(transforms)
        return np.einsum("pi,pi->p", self.normals, p[self.pair_point] - self.targets)

    # -- the term interface -----------------------------------------------------
    def residuals(self, transforms: NodeTransforms) -> np.ndarray:
        p = self._moved(transforms)
        diff = p[self.pair_point] - self.targets
        r_pl = np.sqrt(self.plane_weight) * np.einsum("pi,pi->p", self.normals, diff)
        r_pt = (np.sqrt(self.point_weight)[:, None] * diff).ravel()
        return np.concatenate([r_pl, r_pt])

    def linearize(self, transforms: NodeTransforms):
        """Stacked residuals (4P,) and Jacobian (4P, dof M): plane rows first, then point rows."""
        p = self._moved(transforms)
        b = self.point_jacobian(transforms)
        pairs = len(self.targets)
        diff = p[self.pair_point] - self.targets
        sa, sb = np.sqrt(self.plane_weight), np.sqrt(self.point_weight)
        r = np.concatenate([sa * np.einsum("pi,pi->p", self.normals, diff), (sb[:, None] * diff).ravel()])
        # selection/mixing matrix from point coordinates (3U) to residual rows (4P)
        rows_pl = np.repeat(np.arange(pairs), 3)
        cols_pl = (3 * self.pair_point[:, None] + np.arange(3)).ravel()
        vals_pl = (sa[:, None] * self.normals).ravel()
        rows_pt = pairs + np.arange(3 * pairs)
        cols_pt = cols_pl
        vals_pt = np.repeat(sb, 3)
        mix = sparse.csr_matrix(
            (np.concatenate([vals_pl, vals_pt]),
             (np.concatenate([rows_pl, rows_pt]), np.concatenate([cols_pl, cols_pt]))),
            shape=(4 * pairs, 3 * len(self.points)))
        return r, (mix @ b).tocsr()

    def _metrics(self, transforms):
        """The point Jacobian's blocks (PointJacobian), the per-point metrics Q (U, 3, 3), Q (f - c) summed per point
        (U, 3), and r·r."""
        arms, p = self._deformed(transforms)
        q, qr, energy = pair_metrics(p, self.pair_point, self.targets, self.normals, self.plane_weight,
                                     self.point_weight)
        return self.point_jacobian_blocks(transforms, arms), q, qr, energy

    def normal_equations(self, transforms):
        """JᵀJ (dof M, dof M), Jᵀr (dof M,) and r·r, assembled as Bᵀ Q B and Bᵀ Q (f - c) in one pass over the
        points (solver.kernels.blocks)."""
        jac, q, qr, energy = self._metrics(transforms)
        return blocks.normal_matrix(jac, q, self.num_nodes), blocks.gradient(jac, qr, self.num_nodes), energy

    def normal_operator(self, transforms):
        """normal_equations with JᵀJ as a NormalOperator (Bᵀ Q B kept factored: products with vectors, its
        diagonal, assembled on demand; solver.energies.operator), Jᵀr and r·r."""
        jac, q, qr, energy = self._metrics(transforms)
        part = FactoredPart(jac, q, self.num_nodes)
        return NormalOperator(part.size, (part,)), blocks.gradient(jac, qr, self.num_nodes), energy
