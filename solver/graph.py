"""The deformation graph: nodes sampled over the source, their neighbours, and blend weights.

Nodes g_j (M, 3) are source points chosen by farthest-point sampling until every point
lies within the spacing of a node (or a node count is reached), starting from the point
nearest the centroid, so the graph is deterministic.

Neighbours follow the surface: each point belongs to its geodesically nearest node (a
multi-source Dijkstra over the mesh edges, or over a k-NN graph for point clouds), and
two nodes are neighbours when an edge joins points that belong to them. Pieces that the
surface does not join are tied to their spatially nearest nodes, so the graph is one
connected component and no node floats free.

Each point v blends its k nearest nodes among its own node and that node's neighbours,
with Sumner et al.'s weights w_j ∝ (1 - ‖v - g_j‖ / d_max)², d_max the distance to the
first node not used, normalized to sum 1.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from .kernels.sampling import farthest_points
from .spatial import KDTree, query_workers

FPS_CANDIDATES = 60000
"""Farthest-point sampling runs over at most this many source points (a fixed subsample)."""
POINT_GRAPH_NEIGHBORS = 8
"""k of the k-NN graph that stands in for mesh edges on point clouds and loose vertices."""
POINT_GRAPH_MAX_EDGE = 1.0
"""k-NN edges longer than this x node spacing are dropped (they would bridge gaps)."""
COMPONENT_LINKS = 3
"""A graph piece not joined to the rest is tied to this many nearest outside nodes."""


@dataclass(frozen=True)
class DeformationGraph:
    """nodes (M, 3), the source points node_index (M,); edges (E, 2) int with both directions;
    point_nodes (N, K) node index per point, point_weights (N, K) summing to 1;
    owner (N,) the geodesically nearest node of each point; spacing: node spacing."""

    node_index: np.ndarray
    nodes: np.ndarray
    edges: np.ndarray
    point_nodes: np.ndarray
    point_weights: np.ndarray
    owner: np.ndarray
    spacing: float

    @property
    def num_nodes(self) -> int:
        return len(self.nodes)


def build_graph(points: np.ndarray, faces: np.ndarray | None, spacing: float,
                node_count: int | None, blend_neighbors: int) -> DeformationGraph:
    """Sample nodes over points (N, 3), connect them along the surface and compute blend weights."""
    node_ids, spacing = sample_nodes(points, spacing, node_count)
    surface = surface_graph(points, faces, spacing)
    owner = geodesic_owner(points, surface, node_ids)
    surface_edges = node_edges(points[node_ids], owner, surface)
    edges = connect_components(points[node_ids], surface_edges)
    # blending follows the surface only: the links between pieces carry the regularizer, not the motion
    point_nodes, point_weights = blend_weights(points, points[node_ids], owner, surface_edges, blend_neighbors)
    return DeformationGraph(node_ids, points[node_ids].copy(), edges, point_nodes, point_weights, owner, spacing)


def per_point_graph(points: np.ndarray, faces: np.ndarray | None) -> DeformationGraph:
    """One node per point (N nodes): edges are the surface graph's (mesh edges, k-NN for loose points),
    every point follows its own node with weight 1, and the spacing is the mean edge length."""
    n = len(points)
    spacing0 = _mean_knn_distance(points) if faces is None or not len(faces) else None
    surface = surface_graph(points, faces, spacing0 if spacing0 is not None else _mean_edge(points, faces))
    edges = connect_components(points, _edge_list(((surface + surface.T) > 0).astype(np.float64).tocsr()))
    length = np.linalg.norm(points[edges[:, 0]] - points[edges[:, 1]], axis=1)
    spacing = float(length.mean()) if len(length) else 1.0
    index = np.arange(n)
    return DeformationGraph(index, points.copy(), edges, index[:, None], np.ones((n, 1)), index, max(spacing, 1e-12))


def _mean_edge(points: np.ndarray, faces: np.ndarray) -> float:
    e = points[faces[:, [1, 2, 0]]] - points[faces]
    return float(np.linalg.norm(e, axis=2).mean())


def _mean_knn_distance(points: np.ndarray) -> float:
    """A spacing for the k-NN surface graph of a point cloud: 2x the median nearest-neighbour distance."""
    dist, _ = KDTree(points).query(points, k=2, workers=query_workers(len(points)))
    return 2.0 * float(np.median(dist[:, 1]))


def sample_nodes(points: np.ndarray, spacing: float, node_count: int | None):
    """Farthest-point sampling. Returns node point indices (M,) and the achieved spacing."""
    n = len(points)
    if n > FPS_CANDIDATES:
        cand = np.sort(np.random.default_rng(0).choice(n, FPS_CANDIDATES, replace=False))
    else:
        cand = np.arange(n)
    pts = points[cand]
    limit = min(node_count, len(pts)) if node_count else len(pts)
    first = int(np.argmin(np.linalg.norm(pts - pts.mean(axis=0), axis=1)))
    chosen, min_d = farthest_points(pts, first, limit, spacing if node_count is None else None)
    if node_count is not None:
        spacing = float(min_d.max()) if len(chosen) < len(pts) else spacing
        spacing = max(spacing, 1e-12)
    return cand[chosen], float(spacing)


def surface_graph(points: np.ndarray, faces: np.ndarray | None, spacing: float) -> sparse.csr_matrix:
    """(N, N) symmetric edge-length graph: mesh edges, plus k-NN edges for points in no face."""
    n = len(points)
    rows, cols = [], []
    loose = np.ones(n, dtype=bool)
    if faces is not None and len(faces):
        e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        rows.append(e[:, 0])
        cols.append(e[:, 1])
        loose[faces.ravel()] = False
    if loose.any():
        k = min(POINT_GRAPH_NEIGHBORS, n - 1)
        tree = KDTree(points)
        q = np.flatnonzero(loose)
        dist, idx = tree.query(points[q], k=k + 1, workers=query_workers(len(q)))
        ok = (dist[:, 1:] <= POINT_GRAPH_MAX_EDGE * spacing)
        r = np.repeat(q, k).reshape(-1, k)[ok]
        rows.append(r)
        cols.append(idx[:, 1:][ok])
    if not rows:
        return sparse.csr_matrix((n, n))
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    length = np.linalg.norm(points[r] - points[c], axis=1) + 1e-12
    g = sparse.coo_matrix((length, (r, c)), shape=(n, n)).tocsr()
    return g.maximum(g.T)


def geodesic_owner(points: np.ndarray, surface: sparse.csr_matrix, node_ids: np.ndarray) -> np.ndarray:
    """(N,) index of each point's nearest node along the surface; unreachable points take the nearest in space."""
    dist, _, sources = csgraph.dijkstra(surface, directed=False, indices=node_ids,
                                        return_predecessors=True, min_only=True)
    owner_vertex = sources
    lost = ~np.isfinite(dist) | (owner_vertex < 0)
    node_of_vertex = np.full(len(points), -1, dtype=np.int64)
    node_of_vertex[node_ids] = np.arange(len(node_ids))
    owner = np.where(lost, -1, node_of_vertex[np.where(lost, 0, owner_vertex)])
    if lost.any():
        _, nearest = KDTree(points[node_ids]).query(points[lost], k=1, workers=query_workers(int(lost.sum())))
        owner[lost] = nearest
    return owner


def node_edges(nodes: np.ndarray, owner: np.ndarray, surface: sparse.csr_matrix) -> np.ndarray:
    """(E, 2) directed node pairs (both directions) whose pieces of surface touch."""
    m = len(nodes)
    s = surface.tocoo()
    a, b = owner[s.row], owner[s.col]
    diff = a != b
    adj = sparse.coo_matrix((np.ones(int(diff.sum())), (a[diff], b[diff])), shape=(m, m)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64).tocsr()
    return _edge_list(adj)


def _edge_list(adj: sparse.csr_matrix) -> np.ndarray:
    coo = sparse.triu(adj, k=1).tocoo()
    pairs = np.stack([coo.row, coo.col], axis=1)
    return np.concatenate([pairs, pairs[:, ::-1]]).astype(np.int64)


def connect_components(nodes: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """edges plus links tying every piece of the node graph to its nearest nodes outside it."""
    m = len(nodes)
    adj = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(m, m)).tocsr()
    if m < 2:
        return edges
    num, labels = csgraph.connected_components(adj, directed=False)
    if num == 1:
        return edges
    extra_r, extra_c = [], []
    for part in range(num):
        inside = np.flatnonzero(labels == part)
        outside = np.flatnonzero(labels != part)
        tree = KDTree(nodes[outside])
        dist, idx = tree.query(nodes[inside], k=1, workers=query_workers(len(inside)))
        order = np.argsort(dist)[:COMPONENT_LINKS]
        extra_r.append(inside[order])
        extra_c.append(outside[idx[order]])
    r = np.concatenate(extra_r)
    c = np.concatenate(extra_c)
    extra = sparse.coo_matrix((np.ones(len(r)), (r, c)), shape=(m, m)).tocsr()
    return _edge_list(((adj + extra + extra.T) > 0).astype(np.float64).tocsr())


def blend_weights(points: np.ndarray, nodes: np.ndarray, owner: np.ndarray, edges: np.ndarray,
                  k: int):
    """(N, K) node indices and (N, K) weights: the k nearest of each point's own node and its neighbours."""
    m = len(nodes)
    order = np.argsort(edges[:, 0], kind="stable")
    src, dst = edges[order, 0], edges[order, 1]
    degree = np.bincount(src, minlength=m)
    width = int(degree.max()) if len(degree) and degree.max() > 0 else 0
    starts = np.concatenate([[0], np.cumsum(degree)[:-1]])
    table = np.full((m, width + 1), -1, dtype=np.int64)
    table[:, 0] = np.arange(m)
    if width:
        table[src, 1 + np.arange(len(src)) - starts[src]] = dst
    cand = table[owner]                                              # (N, C)
    valid = cand >= 0
    d = np.linalg.norm(points[:, None, :] - nodes[np.where(valid, cand, 0)], axis=2)
    d = np.where(valid, d, np.inf)
    kk = min(k, cand.shape[1])
    sort = np.argsort(d, axis=1)
    rows = np.arange(len(points))[:, None]
    d_sorted = d[rows, sort]
    chosen = cand[rows, sort[:, :kk]]
    d_k = d_sorted[:, :kk]
    if cand.shape[1] > kk:
        d_max = d_sorted[:, kk]
    else:
        d_max = np.full(len(points), np.inf)
    finite_max = np.where(np.isfinite(d_k), d_k, 0).max(axis=1)
    d_max = np.where(np.isfinite(d_max), d_max, 1.5 * finite_max + 1e-12)
    w = np.clip(1.0 - d_k / d_max[:, None], 0.0, None) ** 2
    w = np.where(np.isfinite(d_k), w, 0.0)
    total = w.sum(axis=1)
    dead = total <= 0
    w[dead] = 0.0
    w[dead, 0] = 1.0
    total = w.sum(axis=1)
    w /= total[:, None]
    chosen = np.where(w > 0, chosen, chosen[:, :1])
    return chosen.astype(np.int64), w
