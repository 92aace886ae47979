"""Surface normals and boundary flags, for meshes and for point clouds.

Meshes: area-weighted vertex normals from the faces; boundary vertices are those on
an edge used by one face only.

Point clouds: a plane fit to the k nearest neighbours of each point (the eigenvector of
the smallest eigenvalue of the neighbourhood covariance, k about 6 to 20), oriented
consistently by propagating along a minimum spanning tree of the k-NN graph (Hoppe et
al. 1992), each connected piece then turned to face away from its centroid. A point is
on the boundary when its neighbours, projected to its tangent plane, leave a wide angular
gap around it: interior points are surrounded by neighbours, edge points see a half-plane.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from .kernels.planes import edge_dots, plane_fits
from .spatial import KDTree, query_workers
from .threads import available_threads

BOUNDARY_ANGLE_GAP = np.radians(110.0)
"""A point-cloud point is on the boundary when its neighbours, seen in its tangent plane, leave an
angular gap wider than this (interior points are surrounded; edge points see a half-plane)."""


ORIENT_NEIGHBORS = 6
"""Neighbours per point in the graph whose spanning tree orients the normals."""


def mesh_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) unit normals: the sum of incident face normals weighted by area.

    Vertices in no face get a zero normal (callers treat zero as 'unknown').
    """
    tri = vertices[faces]                                   # (F, 3, 3)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3), length = 2 area
    corners = faces.ravel()
    normals = np.stack(
        [np.bincount(corners, weights=np.repeat(face_n[:, d], 3), minlength=len(vertices)) for d in range(3)],
        axis=1,
    )
    return _unit(normals)


def mesh_boundary_vertices(num_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(V,) bool: vertex lies on an edge that belongs to exactly one face.

    Edges are counted by one int64 key each, lo * V + hi (np.unique on the (E, 2) rows with axis=0 sorts
    structured rows: measured 70 ms against 2.5 ms for the crane's 20k faces). Faces must index vertices below
    num_vertices (solver.geometry validates inputs; an index out of range gives wrong flags, not an error)."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).astype(np.int64)
    keys = np.sort(edges[:, 0] * max(num_vertices, 1) + edges[:, 1])
    new = np.ones(len(keys) + 1, dtype=bool)
    new[1:-1] = keys[1:] != keys[:-1]
    starts = np.flatnonzero(new)
    once = keys[starts[:-1][np.diff(starts) == 1]]
    flag = np.zeros(num_vertices, dtype=bool)
    flag[once // max(num_vertices, 1)] = True
    flag[once % max(num_vertices, 1)] = True
    return flag


def point_cloud_normals(points: np.ndarray, k: int, tree: KDTree | None = None):
    """Normals and boundary flags of a point cloud from k-NN plane fits.

    points : (N, 3)
    Returns normals (N, 3) unit and consistently oriented, boundary (N,) bool, and
    knn_dist (N,) the mean distance to the k neighbours (used for outlier tests).
    """
    n = len(points)
    k = int(min(k, n - 1))
    tree = tree or KDTree(points)
    # (N, k+1), the first column is the point itself
    dist, idx = tree.query(points, k=k + 1, workers=query_workers(len(points)))
    _, eigvec, gap = plane_fits(points, idx, available_threads())  # eigvec (N, 3, 3), columns by ascending eigenvalue
    normals = eigvec[:, :, 0]                               # smallest eigenvalue's vector
    knn_dist = dist[:, 1:].mean(axis=1)
    boundary = gap > BOUNDARY_ANGLE_GAP
    normals = orient_normals(points, normals, idx[:, 1 : 1 + ORIENT_NEIGHBORS])
    return normals, boundary, knn_dist


def orient_normals(points: np.ndarray, normals: np.ndarray, neighbors: np.ndarray) -> np.ndarray:
    """Flip normals so that neighbours agree, then turn each piece outward.

    neighbors : (N, k) indices of each point's nearest neighbours.
    The sign of every normal relative to its tree root is the parity of 'flip' edges
    (n_i . n_j < 0) on the tree path; it is read off a shortest-path distance on the
    tree where a flip edge costs 1 + L and a plain edge 1, with L larger than any path.
    """
    n, k = neighbors.shape
    rows = np.repeat(np.arange(n), k)
    cols = neighbors.ravel()
    dots = edge_dots(normals, rows, cols)
    # MST on weights favouring parallel normals (Hoppe): 1 - |cos| (+eps so no weight is 0). The k-NN graph is
    # not symmetric; minimum_spanning_tree takes every stored entry as an undirected edge, and an edge stored both
    # ways has one weight, so symmetrizing first would only cost time (0.4 s on 300k points).
    graph = sparse.csr_matrix((1.0 - np.abs(dots) + 1e-6, (rows, cols)), shape=(n, n))
    tree = csgraph.minimum_spanning_tree(graph).tocoo()
    tree_dots = edge_dots(normals, tree.row, tree.col)
    big = float(n + 1)
    cost = np.where(tree_dots < 0, 1.0 + big, 1.0)
    tree_graph = sparse.csr_matrix((cost, (tree.row, tree.col)), shape=(n, n))   # each edge once; read undirected
    num_parts, labels = csgraph.connected_components(tree_graph, directed=False)
    roots = np.unique(labels, return_index=True)[1]
    dist = csgraph.dijkstra(tree_graph, directed=False, indices=roots, min_only=True)
    flips = np.floor(dist / big + 1e-9).astype(np.int64)
    oriented = np.where((flips % 2 == 1)[:, None], -normals, normals)
    # each piece faces away from its centroid, by majority
    counts = np.bincount(labels, minlength=num_parts)[:, None]
    centroids = np.stack([np.bincount(labels, weights=points[:, d], minlength=num_parts) for d in range(3)], axis=1)
    centroids /= counts
    outward = np.einsum("ij,ij->i", oriented, points - centroids[labels])
    score = np.bincount(labels, weights=np.sign(outward), minlength=num_parts)
    flip_part = score < 0
    return np.where(flip_part[labels][:, None], -oriented, oriented)


def _unit(v: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, length, out=np.zeros_like(v), where=length > 0)
