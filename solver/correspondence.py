"""Correspondences: closest points on the target, and the robust rejection of bad ones.

Forward matches pair each deformed source point with its closest target point (on the
triangles for mesh targets, else the nearest point). Backward (symmetric) matches pair
target points with their closest deformed source point, so the source cannot ignore
parts of the target. Both are filtered the same way; a rejected match gets weight 0:

- distance larger than `max_distance`, or than `max_distance_median_factor` x the median
  (never below `DISTANCE_FLOOR_SPACINGS` sample spacings, so exact fits keep their noise);
- normals at an angle above `max_normal_angle`;
- a match on the target's boundary (forward) or the source's boundary (backward);
- many-to-one: the matched point's own closest point on the other side lies far from the
  query, i.e. many queries pile onto one spot that belongs to another part.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import RegistrationParams
from .spatial import KDTree, query_workers
from .target import PreparedTarget, closest_points_on_triangles

DISTANCE_FLOOR_SPACINGS = 3.0
"""The median-relative distance threshold never drops below this many sample spacings."""
RECIPROCAL_SPACINGS = 4.0
"""Many-to-one test: the match's reverse closest point may lie this many spacings from the query."""
RECIPROCAL_SLACK = 0.5
"""... plus this fraction of the match distance, so far but consistent matches survive."""
SURE_PASS_MARGIN = 1.0 - 1e-6
"""A forward match with 2 x its distance below this x its many-to-one bound passes the test without a query (far
more than the rounding of the distances; see _reciprocal_keep)."""
PROJECTION_CHUNK = 65536
"""Queries projected onto triangles per batch, to bound the temporary arrays."""


@dataclass(frozen=True)
class Matches:
    """Pairs of source point index and target point, with the target normal and a weight.

    source_index : (P,) index into the source's points
    points       : (P, 3) matched target positions
    normals      : (P, 3) unit normals at the matched positions (target normals)
    weights      : (P,) in [0, 1]
    target_index : (P,) the target vertex at (or nearest) each matched position, or None
    """

    source_index: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    target_index: np.ndarray | None = None

    @staticmethod
    def concatenate(parts: list[Matches]) -> Matches:
        fields = [np.concatenate([getattr(p, f) for p in parts]) for f in
                  ("source_index", "points", "normals", "weights")]
        known = all(p.target_index is not None for p in parts)
        return Matches(*fields, np.concatenate([p.target_index for p in parts]) if known else None)


def closest_on_target(target: PreparedTarget, queries: np.ndarray, project: bool):
    """Closest target positions to queries (Q, 3).

    Returns points (Q, 3), normals (Q, 3), nearest target vertex (Q,) and distances (Q,).
    """
    _, j = target.tree.query(queries, k=1, workers=query_workers(len(queries)))
    vertex = target.usable_index[j]
    if not (project and target.faces is not None):
        pts = target.points[vertex]
        return pts, target.normals[vertex], vertex, np.linalg.norm(pts - queries, axis=1)
    pts = np.empty_like(queries)
    nrm = np.empty_like(queries)
    for lo in range(0, len(queries), PROJECTION_CHUNK):
        sl = slice(lo, lo + PROJECTION_CHUNK)
        pts[sl], nrm[sl] = _project_on_incident_faces(target, queries[sl], vertex[sl])
    return pts, nrm, vertex, np.linalg.norm(pts - queries, axis=1)


def _project_on_incident_faces(target: PreparedTarget, queries: np.ndarray, vertex: np.ndarray):
    """Closest point on the triangles around each query's nearest vertex, with the interpolated normal."""
    cand = target.vertex_faces[vertex]                       # (Q, D), -1 padded
    valid = cand >= 0
    tri = target.faces[np.where(valid, cand, 0)]             # (Q, D, 3)
    a, b, c = (target.points[tri[..., k]] for k in range(3))
    pts, bary = closest_points_on_triangles(queries[:, None, :], a, b, c)
    d2 = np.einsum("qdi,qdi->qd", pts - queries[:, None, :], pts - queries[:, None, :])
    d2 = np.where(valid, d2, np.inf)
    best = np.argmin(d2, axis=1)
    rows = np.arange(len(queries))
    has_face = valid[rows, best]
    point = np.where(has_face[:, None], pts[rows, best], target.points[vertex])
    corner_n = target.normals[tri[rows, best]]               # (Q, 3, 3)
    normal = np.einsum("qk,qki->qi", bary[rows, best], corner_n)
    normal = np.where(has_face[:, None], normal, target.normals[vertex])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    return point, normal


def distance_keep(dist: np.ndarray, params: RegistrationParams, spacing: float) -> np.ndarray:
    """(P,) bool: the absolute and the median-relative distance tests."""
    if len(dist) == 0:
        return np.zeros(0, dtype=bool)
    relative = max(params.max_distance_median_factor * float(np.median(dist)), DISTANCE_FLOOR_SPACINGS * spacing)
    return dist <= min(params.max_distance, relative)


def normal_keep(n_query: np.ndarray, n_match: np.ndarray, max_angle_deg: float) -> np.ndarray:
    """(P,) bool: normals agree within the angle, or one of them is unknown (zero)."""
    dots = np.einsum("ij,ij->i", n_query, n_match)
    known = (np.abs(n_query).sum(axis=1) > 0) & (np.abs(n_match).sum(axis=1) > 0)
    return ~known | (dots >= np.cos(np.radians(max_angle_deg)))


def forward_matches(target: PreparedTarget, source_index: np.ndarray, points: np.ndarray,
                    normals: np.ndarray, params: RegistrationParams, spacing: float,
                    source_tree: KDTree | None = None, closest=None) -> Matches:
    """Match deformed source points (P, 3) with normals (P, 3) to the target.

    spacing     : typical sample spacing (max of source and target), in solver units
    source_tree : KD-tree over the same `points`, for the many-to-one test
    closest     : closest_on_target(target, points, params.surface_projection), if already computed
    """
    if closest is None:
        closest = closest_on_target(target, points, params.surface_projection)
    tpts, tnrm, tvert, dist = closest
    keep = distance_keep(dist, params, spacing) & normal_keep(normals, tnrm, params.max_normal_angle)
    if params.reject_boundary:
        keep &= ~target.boundary[tvert]
    if params.reject_many_to_one and source_tree is not None:
        keep &= _reciprocal_keep(points, tpts, dist, spacing, source_tree, keep)
    return Matches(source_index, tpts, tnrm, keep.astype(np.float64), tvert)


def _reciprocal_keep(points: np.ndarray, matched: np.ndarray, dist: np.ndarray, spacing: float,
                     source_tree: KDTree, candidates: np.ndarray) -> np.ndarray:
    """(P,) bool: the forward many-to-one test, |b - p| ≤ RECIPROCAL_SPACINGS spacing + RECIPROCAL_SLACK d, with
    b the source point nearest the match c of p and d = |c - p| (`dist`). Only where `candidates` (the matches
    kept so far: the others' result is not used).

    b is no farther from c than p is, so |b - p| ≤ |b - c| + |c - p| ≤ 2 d: a match with 2 d inside the bound by
    SURE_PASS_MARGIN passes whatever b is, and only the others are queried (the same result). Most matches are
    that close: over whole register_sequence runs, 0 of the noisy crane's 411,704 matches kept by the other tests
    were queried, 624 of the gallop's 811,611, 39 of the noisy cow's 319,636."""
    if source_tree.n != len(points):        # the bound holds for the nearest of these very points only
        raise ValueError(f"source_tree must index the {len(points)} points, it has {source_tree.n}")
    bound = RECIPROCAL_SPACINGS * spacing + RECIPROCAL_SLACK * dist
    keep = np.ones(len(points), dtype=bool)
    doubt = np.flatnonzero(candidates & (2.0 * dist > SURE_PASS_MARGIN * bound))
    if len(doubt):
        _, back = source_tree.query(matched[doubt], k=1, workers=query_workers(len(doubt)))
        keep[doubt] = np.linalg.norm(points[back] - points[doubt], axis=1) <= bound[doubt]
    return keep


def backward_matches(target: PreparedTarget, target_sample: np.ndarray, source_index: np.ndarray,
                     points: np.ndarray, normals: np.ndarray, source_boundary: np.ndarray,
                     params: RegistrationParams, spacing: float, source_tree: KDTree,
                     nearest_target: np.ndarray | None = None) -> Matches:
    """Match target points (indices target_sample (S,)) to the deformed source points (P, 3).

    The residual uses the target point and its normal, so it is the same data term as the
    forward one with the roles of query and match swapped. nearest_target (P,): the target vertex nearest each
    source point (closest_on_target's third result, which the forward matches have found), for the many-to-one
    test instead of querying the target's tree again (the same query, the same result).
    """
    q = target.points[target_sample]
    qn = target.normals[target_sample]
    dist, j = source_tree.query(q, k=1, workers=query_workers(len(q)))
    keep = distance_keep(dist, params, spacing) & normal_keep(normals[j], qn, params.max_normal_angle)
    keep &= ~source_boundary[j]
    if params.reject_many_to_one:
        if nearest_target is None:
            _, back = target.tree.query(points[j], k=1, workers=query_workers(len(j)))
            reverse = target.usable_index[back]
        else:
            if nearest_target.shape != (len(points),):
                raise ValueError(f"nearest_target must have one vertex per source point: {nearest_target.shape}")
            reverse = nearest_target[j]
        reach = RECIPROCAL_SPACINGS * spacing + RECIPROCAL_SLACK * dist
        keep &= np.linalg.norm(target.points[reverse] - q, axis=1) <= reach
    return Matches(source_index[j], q, qn, keep.astype(np.float64), target_sample)
