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
how `normal_equations` assembles them (fewer, sparser products than JᵀJ of the stacked
rows; `linearize` builds the stacked rows themselves, for checks).

Forward matches, symmetric (backward) matches and landmarks are all such pairs.

With affine nodes (solver.affine, 12 unknowns per node) the point Jacobian is
B_v = Σ_j w_j [ I ⊗ (v - g_j)ᵀ   I ] at columns 12j..: linear in the unknowns, so the same
assembly applies with that B.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from ..affine import AFFINE_DOF
from ..deformation import DOF, NodeTransforms, skew
from .operator import FactoredPart, NormalOperator, block_metrics, metric_product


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

    def __init__(self, points, point_nodes, point_weights, pair_point, targets, normals,
                 plane_weight, point_weight, num_nodes):
        keep = (plane_weight > 0) | (point_weight > 0)
        used, local = np.unique(pair_point[keep], return_inverse=True)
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
        part.num_nodes = self.num_nodes
        part.shared_deformation = self.shared_deformation
        return part

    # -- pieces ---------------------------------------------------------------
    def _deformed(self, transforms: NodeTransforms):
        if self.shared_deformation is not None:
            arms, moved = self.shared_deformation(transforms)
            return arms[self.source_index], moved[self.source_index]
        arms = transforms.arms(self.points, self.point_nodes)
        moved = arms + transforms.nodes[self.point_nodes] + transforms.translations[self.point_nodes]
        return arms, np.einsum("uk,uki->ui", self.point_weights, moved)

    def point_jacobian(self, arms: np.ndarray) -> sparse.csr_matrix:
        """B (3U, 6M): rows 3u + d, the derivative of deformed point u's coordinate d.

        Only the true nonzeros are stored: in row d, ω's columns (d+1)%3 and (d+2)%3 with
        values w a_{(d+2)%3} and -w a_{(d+1)%3} (the row of -[a]×), and t's column d with w.
        """
        u, k = self.point_nodes.shape
        w = self.point_weights
        base = self.point_nodes * DOF                                    # (U, K)
        d = np.arange(3)
        cols = np.stack([
            base[:, None, :] + ((d + 1) % 3)[None, :, None],
            base[:, None, :] + ((d + 2) % 3)[None, :, None],
            base[:, None, :] + 3 + d[None, :, None],
        ], axis=3)                                                       # (U, 3, K, 3)
        a_next = arms[:, :, (d + 2) % 3].transpose(0, 2, 1)              # (U, 3, K)
        a_prev = arms[:, :, (d + 1) % 3].transpose(0, 2, 1)
        wk = np.broadcast_to(w[:, None, :], (u, 3, k))
        vals = np.stack([wk * a_next, -wk * a_prev, wk], axis=3)         # (U, 3, K, 3)
        indptr = np.arange(0, 3 * u * 3 * k + 1, 3 * k)
        return sparse.csr_matrix((vals.ravel(), cols.ravel(), indptr), shape=(3 * u, DOF * self.num_nodes))

    def affine_point_jacobian(self, offsets: np.ndarray) -> sparse.csr_matrix:
        """B (3U, 12M) for affine nodes, from the rest offsets (U, K, 3) v - g_j.

        In row d: A's columns 12j + 3d + e with values w_j (v - g_j)_e, and t's column 12j + 9 + d with w_j.
        """
        u, k = self.point_nodes.shape
        w = self.point_weights
        base = self.point_nodes * AFFINE_DOF                                       # (U, K)
        d = np.arange(3)
        cols = np.concatenate([
            base[:, None, :, None] + 3 * d[None, :, None, None] + d[None, None, None, :],
            base[:, None, :, None] + 9 + d[None, :, None, None],
        ], axis=3)                                                                  # (U, 3, K, 4)
        vals = np.concatenate([
            np.broadcast_to((w[:, :, None] * offsets)[:, None, :, :], (u, 3, k, 3)),
            np.broadcast_to(w[:, None, :, None], (u, 3, k, 1)),
        ], axis=3)
        indptr = np.arange(0, 3 * u * 4 * k + 1, 4 * k)
        return sparse.csr_matrix((vals.ravel(), cols.ravel(), indptr), shape=(3 * u, AFFINE_DOF * self.num_nodes))

    def _jacobian(self, transforms, arms: np.ndarray) -> sparse.csr_matrix:
        """B for the transforms' kind: rotation nodes (6 unknowns) or affine nodes (12)."""
        if getattr(transforms, "dof", DOF) == AFFINE_DOF:
            return self.affine_point_jacobian(transforms.offsets(self.points, self.point_nodes))
        return self.point_jacobian(arms)

    def plane_offsets(self, transforms: NodeTransforms) -> np.ndarray:
        """(P,) signed distances nᵀ(f(v) - c) of the deformed source points from their targets' tangent planes
        (unweighted; pairs with a zero plane weight included)."""
        _, p = self._deformed(transforms)
        return np.einsum("pi,pi->p", self.normals, p[self.pair_point] - self.targets)

    # -- the term interface -----------------------------------------------------
    def residuals(self, transforms: NodeTransforms) -> np.ndarray:
        _, p = self._deformed(transforms)
        diff = p[self.pair_point] - self.targets
        r_pl = np.sqrt(self.plane_weight) * np.einsum("pi,pi->p", self.normals, diff)
        r_pt = (np.sqrt(self.point_weight)[:, None] * diff).ravel()
        return np.concatenate([r_pl, r_pt])

    def linearize(self, transforms: NodeTransforms):
        """Stacked residuals (4P,) and Jacobian (4P, dof M): plane rows first, then point rows."""
        arms, p = self._deformed(transforms)
        b = self._jacobian(transforms, arms)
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

    def _metrics(self, transforms: NodeTransforms):
        """arms (U, K, 3), the per-point metrics Q (U, 3, 3), Q (f - c) summed per point (U, 3), and r·r."""
        arms, p = self._deformed(transforms)
        u = len(self.points)
        diff = p[self.pair_point] - self.targets                                 # (P, 3)
        nn = np.einsum("pi,pj->pij", self.normals, self.normals)
        metric = self.plane_weight[:, None, None] * nn + self.point_weight[:, None, None] * np.eye(3)
        q = _sum_by(self.pair_point, metric.reshape(-1, 9), u).reshape(u, 3, 3)
        qr = _sum_by(self.pair_point, np.einsum("pij,pj->pi", metric, diff), u)    # (U, 3)
        energy = float(np.einsum("pi,pij,pj->", diff, metric, diff))
        return arms, q, qr, energy

    def normal_equations(self, transforms: NodeTransforms):
        """JᵀJ (6M, 6M), Jᵀr (6M,) and r·r, assembled as Bᵀ Q B and Bᵀ Q (f - c)."""
        arms, q, qr, energy = self._metrics(transforms)
        b = self._jacobian(transforms, arms)
        return metric_product(b, q), b.T @ qr.ravel(), energy

    def normal_operator(self, transforms: NodeTransforms):
        """normal_equations with JᵀJ as a NormalOperator (Bᵀ Q B kept factored: products with vectors, its
        diagonal, assembled on demand; solver.energies.operator), Jᵀr and r·r."""
        arms, q, qr, energy = self._metrics(transforms)
        b = self._jacobian(transforms, arms)
        if getattr(transforms, "dof", DOF) == DOF and not self._repeated_nodes():
            diagonal = self._diagonal(arms, q)
        else:
            diagonal = np.asarray(b.multiply(block_metrics(q) @ b).sum(axis=0)).ravel()
        part = FactoredPart(b, q, diagonal)
        return NormalOperator(b.shape[1], (part,)), b.T @ qr.ravel(), energy

    def _repeated_nodes(self) -> bool:
        """Whether a point lists one node twice with non-zero weights (then its two blocks share columns and the
        per-node _diagonal misses their cross terms; graph-built points never do: padding nodes have weight 0)."""
        k = self.point_nodes.shape[1]
        nodes = np.sort(np.where(self.point_weights != 0, self.point_nodes, -1 - np.arange(k)), axis=1)
        return bool(np.any((nodes[:, 1:] == nodes[:, :-1]) & (nodes[:, 1:] >= 0)))

    def _diagonal(self, arms: np.ndarray, q: np.ndarray) -> np.ndarray:
        """diag(Bᵀ Q B) (6M,) for rotation nodes with distinct blend nodes per point (_repeated_nodes): per point u
        and blend node j with weight w, the ω entries w² s_cᵀ Q s_c for the columns s_c = e_c × a of -[a]×, and
        the t entries w² Q_cc."""
        w2 = self.point_weights ** 2                                                # (U, K)
        s = -skew(arms)                                                             # (U, K, 3, 3): [.., d, c]
        omega = (s * (q[:, None] @ s)).sum(axis=2) * w2[:, :, None]                  # Σ_de s_dc Q_de s_ec
        trans = np.diagonal(q, axis1=1, axis2=2)[:, None, :] * w2[:, :, None]        # (U, K, 3)
        values = np.concatenate([omega, trans], axis=2)                             # (U, K, 6)
        cols = self.point_nodes[:, :, None] * DOF + np.arange(DOF)
        return np.bincount(cols.ravel(), weights=values.ravel(), minlength=DOF * self.num_nodes)


def _sum_by(index: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """(size, C) column-wise sums of values (P, C) grouped by index (P,)."""
    return np.stack([np.bincount(index, weights=values[:, c], minlength=size) for c in range(values.shape[1])], axis=1)
