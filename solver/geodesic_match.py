"""Pose-invariant correspondences from geodesic distances to anchor pairs (the global matching step).

Closest-point matching is local: when a limb swings past another (a galloping horse's leg moves a quarter
of the diagonal between frames), the limb locks onto whatever target part now lies where it was, and no
stiffness schedule gets it out. Geodesic distances do not change under a near-isometric deformation and,
unlike a spectral embedding, they are not fooled by the left/right symmetry once the anchors are not all
on the symmetry plane. So:

1. anchors: K source points whose closest-point match is reliable (from a finished registration),
   spread by farthest-point sampling, each paired with its matched target point;
2. drop, worst first, the pairs that do not preserve geodesic distances, g_T(b_i, b_j) ≈ s g_S(a_i, a_j)
   (s: the median ratio, as graph geodesics on a point cloud run longer than on a mesh): a pair on a
   wrongly matched limb contradicts the others;
3. every source point gets the descriptor d_S(x) = s (g_S(x, a_1), ..., g_S(x, a_K)), every target point
   d_T(y) = (g_T(y, b_1), ...), and x is matched to the y with the nearest descriptor.

Geodesics are shortest paths in a surface graph: a mesh's own edges, or k-NN edges on at most
GEODESIC_MAX_POINTS points (point clouds, larger meshes). Pieces are bridged where they come closest;
points the bridged graph does not reach (islands of outliers) are left out.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from .graph import sample_nodes, surface_graph
from .kernels.paths import graph_distances
from .spatial import KDTree, query_workers
from .target import thin
from .threads import available_threads

GEODESIC_MAX_MESH_VERTICES = 300_000
"""Meshes up to this size use their own edges on every vertex (32 Dijkstra runs on 160k vertices: ~1 s)."""

GEODESIC_MAX_POINTS = 20000
"""Point sets (and larger meshes) are thinned to at most this many points, joined by k-NN edges."""

KNN_NEIGHBORS = 8
KNN_EDGE_FACTOR = 2.0
"""k-NN edges are kept up to this x the median distance to the KNN_NEIGHBORS-th neighbour."""

MIN_PIECE = 20
"""Pieces of the surface graph with fewer points are left out (islands of outliers)."""

BRIDGED_PIECES = 50
"""At most this many of the largest pieces are bridged together; the rest are left out."""

ANCHOR_CANDIDATES = 32
"""Anchor pairs sampled before the consistency filter."""

MIN_ANCHORS = 8
"""Fewer consistent pairs than this and the step gives no matches."""

ANCHOR_DISTORTION = 0.04
ANCHOR_RESOLUTION = 2.0
"""A pair is consistent when its median |g_T - s g_S| to the other pairs is at most ANCHOR_DISTORTION x the
median anchor-to-anchor geodesic plus ANCHOR_RESOLUTION x the coarser graph's median edge (0.024 of the
diagonal on the horse gallop; wrongly matched pairs there are off by 0.1-0.3)."""

DESCRIPTOR_GAP = 0.2
"""A query whose nearest target descriptor is farther than this x the median anchor-to-anchor geodesic
(rms per anchor) has no counterpart (e.g. a cropped target) and is dropped. The horse gallop's bent legs
reach 0.14 (their geodesics shorten on the inside of the bend) while their matches are right."""


@dataclass(frozen=True)
class GeodesicSide:
    """One surface's geodesic graph on the points it connects.

    points : (P, 3) those points, solver units
    index  : (P,) their indices in the full point array
    graph  : (P, P) sparse symmetric edge-length graph, one connected piece
    """

    points: np.ndarray
    index: np.ndarray
    graph: sparse.csr_matrix

    @classmethod
    def build(cls, points: np.ndarray, faces: np.ndarray | None) -> GeodesicSide:
        """points (N, 3), faces (F, 3) or None (a point cloud, or a mesh to be treated as one)."""
        if faces is not None and len(faces) and len(points) <= GEODESIC_MAX_MESH_VERTICES:
            keep = np.arange(len(points))
            edge = points[faces[:, [1, 2, 0]]] - points[faces]
            graph = surface_graph(points, faces, float(np.linalg.norm(edge, axis=2).mean()))
        else:
            keep = thin(len(points), GEODESIC_MAX_POINTS)
            graph = knn_graph(points[keep])
        graph = bridge_pieces(points[keep], graph)
        _, labels = csgraph.connected_components(graph, directed=False)
        main = np.flatnonzero(labels == np.argmax(np.bincount(labels)))
        return cls(points[keep[main]], keep[main], graph[main][:, main].tocsr())

    @property
    def spacing(self) -> float:
        """Median edge length of the graph: the resolution of its geodesics."""
        return float(np.median(self.graph.data)) if self.graph.nnz else 0.0

    def distances(self, sources: np.ndarray) -> np.ndarray:
        """(K, P) geodesic distances from points `sources` (K,) (indices into self.points) to every point, the
        sources split over the threads the budget allows (solver.threads)."""
        return graph_distances(self.graph, sources, available_threads())


def geodesic_sides(src_points: np.ndarray, src_faces: np.ndarray | None, tgt_points: np.ndarray,
                   tgt_faces: np.ndarray | None) -> tuple[GeodesicSide, GeodesicSide]:
    """Each side's graph: its mesh edges when it is a mesh of at most GEODESIC_MAX_MESH_VERTICES, else k-NN
    edges. (k-NN geodesics run longer than mesh ones, about 1.5x on a random sample; geodesic_matches fits
    that ratio. Treating a mesh as points instead would cut a mesh of uneven edge lengths into pieces.)"""
    return GeodesicSide.build(src_points, src_faces), GeodesicSide.build(tgt_points, tgt_faces)


@dataclass(frozen=True)
class GeodesicMatches:
    """Descriptor matches of source query points.

    source_index : (Q,) full source indices of the queries that found a match
    points       : (Q, 3) their matched target points, solver units
    anchors      : number of consistent anchor pairs used (0 when too few were consistent)
    """

    source_index: np.ndarray
    points: np.ndarray
    anchors: int


def geodesic_matches(src: GeodesicSide, tgt: GeodesicSide, anchor_source: np.ndarray, anchor_target: np.ndarray,
                     queries: np.ndarray) -> GeodesicMatches:
    """Match source points `queries` (Q,) (indices into src.points) by geodesic descriptors.

    anchor_source, anchor_target : (C,) candidate anchor pairs, indices into src.points / tgt.points
    """
    empty = GeodesicMatches(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), 0)
    if len(anchor_source) < MIN_ANCHORS:
        return empty
    g_src = src.distances(anchor_source)  # (C, Ps)
    g_tgt = tgt.distances(anchor_target)  # (C, Pt)
    among_src, among_tgt = g_src[:, anchor_source], g_tgt[:, anchor_target]
    apart = ~np.eye(len(anchor_source), dtype=bool) & (among_src > 0)
    if not apart.any():
        return empty
    scale = float(np.median(among_tgt[apart] / among_src[apart]))
    typical = float(np.median(among_tgt[apart]))
    resolution = ANCHOR_RESOLUTION * max(src.spacing * scale, tgt.spacing)
    keep = consistent_anchors(scale * among_src, among_tgt, ANCHOR_DISTORTION * typical + resolution)
    if len(keep) < MIN_ANCHORS:
        return empty
    d_src = scale * g_src[keep][:, queries].T  # (Q, K)
    d_tgt = g_tgt[keep].T  # (Pt, K)
    gap, nearest = cKDTree(d_tgt).query(d_src, k=1, workers=query_workers(len(d_src)))
    ok = gap / np.sqrt(len(keep)) <= DESCRIPTOR_GAP * typical
    return GeodesicMatches(src.index[queries[ok]], tgt.points[nearest[ok]], len(keep))


def consistent_anchors(g_src: np.ndarray, g_tgt: np.ndarray, tolerance: float) -> np.ndarray:
    """Indices of the anchor pairs kept: drop the worst pair until every pair's median distortion is small.

    g_src, g_tgt : (C, C) geodesic distances among the source anchors (already scaled) and among their
    target partners. The distortion of pair i is the median over the other kept pairs j of
    |g_src[i, j] - g_tgt[i, j]|; the pair with the largest is dropped, and no longer counts for the others,
    until the largest is at most `tolerance` or fewer than MIN_ANCHORS pairs are left (a greedy stand-in for
    the largest consistent set).
    """
    keep = np.arange(len(g_src))
    while len(keep) >= MIN_ANCHORS:
        gap = np.abs(g_src[np.ix_(keep, keep)] - g_tgt[np.ix_(keep, keep)])
        np.fill_diagonal(gap, np.nan)
        distortion = np.nanmedian(gap, axis=1)
        worst = int(np.argmax(distortion))
        if distortion[worst] <= tolerance:
            return keep
        keep = np.delete(keep, worst)
    return keep


def knn_graph(points: np.ndarray) -> sparse.csr_matrix:
    """(P, P) symmetric graph of each point's KNN_NEIGHBORS nearest, up to KNN_EDGE_FACTOR x their median
    k-th neighbour distance, weighted by length."""
    n = len(points)
    k = min(KNN_NEIGHBORS, n - 1)
    if k < 1:
        return sparse.csr_matrix((n, n))
    dist, idx = KDTree(points).query(points, k=k + 1, workers=query_workers(n))
    ok = dist[:, 1:] <= KNN_EDGE_FACTOR * np.median(dist[:, k])
    rows = np.repeat(np.arange(n), k).reshape(n, k)[ok]
    g = sparse.coo_matrix((dist[:, 1:][ok] + 1e-12, (rows, idx[:, 1:][ok])), shape=(n, n)).tocsr()
    return g.maximum(g.T).tocsr()


def bridge_pieces(points: np.ndarray, graph: sparse.csr_matrix) -> sparse.csr_matrix:
    """graph (P, P) with its pieces (the BRIDGED_PIECES largest of at least MIN_PIECE points) joined into one
    where they come closest (Borůvka: each round ties every piece to its nearest other piece, so the count at
    least halves), by edges of that length: a limb modelled as its own closed mesh touching the body, or a scan
    in pieces, is reached through the place where it touches."""
    n = len(points)
    while True:
        num, labels = csgraph.connected_components(graph, directed=False)
        sizes = np.bincount(labels)
        pieces = [p for p in np.argsort(sizes)[::-1][:BRIDGED_PIECES] if sizes[p] >= MIN_PIECE]
        if len(pieces) <= 1:
            return graph
        member = np.isin(labels, pieces)
        rows, cols = [], []
        for part in pieces:
            inside = np.flatnonzero(labels == part)
            outside = np.flatnonzero(member & (labels != part))
            dist, idx = KDTree(points[outside]).query(points[inside], k=1, workers=query_workers(len(inside)))
            best = int(np.argmin(dist))
            rows.append(inside[best])
            cols.append(outside[idx[best]])
        rows, cols = np.asarray(rows), np.asarray(cols)
        length = np.linalg.norm(points[rows] - points[cols], axis=1) + 1e-12
        extra = sparse.coo_matrix((length, (rows, cols)), shape=(n, n)).tocsr()
        graph = graph.maximum(extra).maximum(extra.T).tocsr()


def spread_sample(points: np.ndarray, count: int) -> np.ndarray:
    """(≤ count,) indices of points spread over `points` (N, 3) by farthest-point sampling."""
    idx, _ = sample_nodes(points, 0.0, min(count, len(points)))
    return idx
