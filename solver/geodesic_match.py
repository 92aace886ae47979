"""Pose-invariant correspondences from geodesic distances to anchor pairs (the global matching step).

Closest-point matching is local: when a limb swings past another (a galloping horse's leg moves a quarter
of the diagonal between frames), the limb locks onto whatever target part now lies where it was, and no
stiffness schedule gets it out. Geodesic distances do not change under a near-isometric deformation and,
unlike a spectral embedding, they are not fooled by the left/right symmetry once the anchors are not all
on the symmetry plane. So:

1. anchors: K source points whose closest-point match is reliable (from a finished registration),
   spread by farthest-point sampling, each paired with its matched target point;
2. keep the largest set of pairs that preserve geodesic distances, g_S(a_i, a_j) ≈ g_T(b_i, b_j):
   a pair on a wrongly matched limb contradicts the others and is dropped;
3. every source point gets the descriptor d_S(x) = (g_S(x, a_1), ..., g_S(x, a_K)), every target point
   d_T(y) = (g_T(y, b_1), ...), and x is matched to the y with the nearest descriptor.

Geodesics are shortest paths in the surface graph (mesh edges, k-NN edges for points;
`graph.surface_graph`), on at most GEODESIC_MAX_POINTS points per side.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from .graph import sample_nodes, surface_graph
from .spatial import query_workers
from .target import thin

GEODESIC_MAX_POINTS = 20000
"""Each side's geodesics are computed on at most this many points (a random subset of larger inputs)."""

ANCHOR_CANDIDATES = 32
"""Anchor pairs sampled before the consistency filter."""

MIN_ANCHORS = 8
"""Fewer consistent pairs than this and the step gives no matches."""

ANCHOR_DISTORTION = 0.02
"""A pair is consistent when its median |g_S - g_T| to the other pairs is at most this (solver units)."""

BRIDGED_PIECES = 50
"""The largest pieces of a surface graph are tied to their nearest neighbour piece; smaller ones stay apart."""

UNREACHABLE = 4.0
"""Geodesic distance used for points in another connected piece than the anchor (solver units)."""


@dataclass(frozen=True)
class GeodesicSide:
    """One surface's geodesic graph on a subset of its points.

    points : (P, 3) the subset, solver units
    index  : (P,) their indices in the full point array
    graph  : (P, P) sparse symmetric edge-length graph
    """

    points: np.ndarray
    index: np.ndarray
    graph: object

    @classmethod
    def build(cls, points: np.ndarray, faces: np.ndarray | None, spacing: float) -> "GeodesicSide":
        """faces are used only when every point is kept; a thinned surface is connected by k-NN edges."""
        keep = thin(len(points), GEODESIC_MAX_POINTS)
        if len(keep) < len(points):
            faces = None
            spacing = spacing * np.sqrt(len(points) / len(keep))
        graph = bridge_pieces(points[keep], surface_graph(points[keep], faces, spacing))
        return cls(points[keep], keep, graph)

    def distances(self, sources: np.ndarray) -> np.ndarray:
        """(K, P) geodesic distances from subset points `sources` (K,) to every subset point."""
        dist = csgraph.dijkstra(self.graph, directed=False, indices=sources)
        dist[~np.isfinite(dist)] = UNREACHABLE
        return dist


@dataclass(frozen=True)
class GeodesicMatches:
    """Descriptor matches of source query points.

    source_index : (Q,) full source indices of the queries that found a match
    points       : (Q, 3) their matched target points, solver units
    anchors      : number of consistent anchor pairs used
    """

    source_index: np.ndarray
    points: np.ndarray
    anchors: int


def geodesic_matches(src: GeodesicSide, tgt: GeodesicSide, anchor_source: np.ndarray, anchor_target: np.ndarray,
                     queries: np.ndarray, max_descriptor_gap: float) -> GeodesicMatches:
    """Match source points `queries` (Q,) (indices into src.points) by geodesic descriptors.

    anchor_source, anchor_target : (C,) candidate anchor pairs, indices into src.points / tgt.points
    max_descriptor_gap           : a query whose nearest descriptor is farther than this (rms over the
                                   anchors, solver units) has no counterpart (e.g. a cropped target) and is dropped
    """
    empty = GeodesicMatches(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), 0)
    if len(anchor_source) < MIN_ANCHORS:
        return empty
    g_src = src.distances(anchor_source)  # (C, Ps)
    g_tgt = tgt.distances(anchor_target)  # (C, Pt)
    keep = consistent_anchors(g_src[:, anchor_source], g_tgt[:, anchor_target], ANCHOR_DISTORTION)
    if len(keep) < MIN_ANCHORS:
        return empty
    d_src = g_src[keep][:, queries].T  # (Q, K)
    d_tgt = g_tgt[keep].T  # (Pt, K)
    gap, nearest = cKDTree(d_tgt).query(d_src, k=1, workers=query_workers(len(d_src)))
    ok = gap / np.sqrt(len(keep)) <= max_descriptor_gap
    return GeodesicMatches(src.index[queries[ok]], tgt.points[nearest[ok]], len(keep))


def consistent_anchors(g_src: np.ndarray, g_tgt: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices of the anchor pairs kept: drop the worst pair until every pair's median distortion is small.

    g_src, g_tgt : (C, C) geodesic distances among the source anchors and among their target partners.
    The distortion of pair i is median_j |g_src[i, j] - g_tgt[i, j]|; the pair with the largest is dropped,
    and its distances no longer count for the others, until the largest is at most `tolerance` or only
    MIN_ANCHORS - 1 pairs are left.
    """
    keep = np.arange(len(g_src))
    while len(keep) >= MIN_ANCHORS:
        gap = np.abs(g_src[np.ix_(keep, keep)] - g_tgt[np.ix_(keep, keep)])
        distortion = np.median(gap, axis=1)
        worst = int(np.argmax(distortion))
        if distortion[worst] <= tolerance:
            return keep
        keep = np.delete(keep, worst)
    return keep


def bridge_pieces(points: np.ndarray, graph: sparse.csr_matrix) -> sparse.csr_matrix:
    """graph (P, P) plus one edge from each of its BRIDGED_PIECES largest connected pieces to the nearest
    point outside it, weighted by its length: a limb modelled as a separate closed mesh touching the body
    (or a scan in pieces) is reached through the place where it touches."""
    num, labels = csgraph.connected_components(graph, directed=False)
    if num == 1:
        return graph
    sizes = np.bincount(labels)
    rows, cols = [], []
    for part in np.argsort(sizes)[::-1][:BRIDGED_PIECES]:
        inside = np.flatnonzero(labels == part)
        outside = np.flatnonzero(labels != part)
        dist, idx = cKDTree(points[outside]).query(points[inside], k=1, workers=query_workers(len(inside)))
        best = int(np.argmin(dist))
        rows.append(inside[best])
        cols.append(outside[idx[best]])
    rows, cols = np.asarray(rows), np.asarray(cols)
    length = np.linalg.norm(points[rows] - points[cols], axis=1) + 1e-12
    n = len(points)
    extra = sparse.coo_matrix((length, (rows, cols)), shape=(n, n)).tocsr()
    return graph.maximum(extra).maximum(extra.T).tocsr()


def spread_sample(points: np.ndarray, count: int) -> np.ndarray:
    """(≤ count,) indices of points spread over `points` (N, 3) by farthest-point sampling."""
    idx, _ = sample_nodes(points, 0.0, min(count, len(points)))
    return idx
