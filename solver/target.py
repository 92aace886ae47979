"""The target, prepared once for repeated closest-point queries.

Holds a KD-tree over the usable target points, their normals and boundary flags, and
for meshes the vertex-to-face table used to project a query onto the nearest triangles.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .geometry import Surface
from .kernels.tables import vertex_faces
from .normals import mesh_boundary_vertices, mesh_vertex_normals, point_cloud_normals
from .spatial import KDTree, query_workers, spatial_order

OUTLIER_KNN_RATIO = 3.0
"""A point-cloud target point is an outlier when its mean k-NN distance exceeds this x the median (at most; see
OUTLIER_KNN_SPREAD)."""
OUTLIER_KNN_SPREAD = 4.0
"""... or, when its neighbourhood is less planar than the typical point's (knn_inliers), exceeds the median by more
than this many robust standard deviations of the log k-NN distances (1.4826 x their median absolute deviation).
On an evenly sampled surface the distances vary little (99th percentile 1.4-1.7x the median), so uniform outliers
dense enough to pass the 3x test alone (with a fifth of the points uniform in the bounding box, a third of them
did) stand out; the planarity condition keeps the points of a sparser part of the surface, which lie as far apart
but on a plane."""
VARIATION_SAMPLE = 2000
"""Points whose neighbourhood planarity sets the typical value (a fixed subset)."""


@dataclass
class PreparedTarget:
    """points (T, 3), normals (T, 3), boundary (T,) bool, usable (T,) bool (not an outlier).

    For meshes: faces (F, 3) and vertex_faces (T, D) padded with -1.
    tree indexes points[usable_index].
    colors (T, 3) sRGB in [0, 1] or None; color_fields caches their gradients per channel mode
    (solver.photometric.target_color_field).
    """

    points: np.ndarray
    normals: np.ndarray
    boundary: np.ndarray
    usable_index: np.ndarray
    tree: KDTree
    spacing: float
    faces: np.ndarray | None = None
    vertex_faces: np.ndarray | None = None
    colors: np.ndarray | None = None
    color_fields: dict = field(default_factory=dict, repr=False, compare=False)

    def flip_normals(self) -> None:
        self.normals = -self.normals


def prepare_target(surface: Surface, normal_neighbors: int, max_points: int) -> PreparedTarget:
    """Normals, boundary, outlier filtering and the KD-tree for a target in solver units.

    A target with more than `max_points` points is thinned to a fixed random subset of that
    size (a mesh keeps the normals and boundary flags computed from all its faces, and is then
    matched as points): far denser than the source, the extra points only cost time.
    A point cloud's points are kept in spatial order (solver.spatial.spatial_order), not the input's:
    indices into the prepared target are its own.
    """
    pts = surface.vertices
    colors = surface.colors
    if surface.is_mesh:
        faces = surface.faces
        normals = mesh_vertex_normals(pts, faces)
        boundary = mesh_boundary_vertices(len(pts), faces)
        used = np.zeros(len(pts), dtype=bool)
        used[faces.ravel()] = True
        # unreferenced vertices are loose points: fit their normals from neighbours
        if not used.all():
            loose_n, _, _ = point_cloud_normals(pts, normal_neighbors)
            normals[~used] = loose_n[~used]
        edge = pts[faces[:, [1, 2, 0]]] - pts[faces]
        spacing = float(np.linalg.norm(edge, axis=2).mean())
        if len(pts) > max_points:
            keep = thin(len(pts), max_points)
            pts, normals, boundary = pts[keep], normals[keep], boundary[keep]
            return PreparedTarget(points=pts, normals=normals, boundary=boundary, usable_index=np.arange(len(pts)),
                                  tree=KDTree(pts), spacing=spacing * np.sqrt(len(used) / max_points),
                                  colors=None if colors is None else colors[keep])
        return PreparedTarget(
            points=pts, normals=normals, boundary=boundary, usable_index=np.arange(len(pts)),
            tree=KDTree(pts), spacing=spacing, faces=faces,
            vertex_faces=vertex_face_table(len(pts), faces), colors=colors,
        )
    keep = thin(len(pts), max_points)
    order, tree_all = spatial_order(pts[keep])
    keep = keep[order]
    pts = tree_all.data                                  # the kept points in that order
    colors = None if colors is None else colors[keep]
    normals, boundary, knn_dist = point_cloud_normals(pts, normal_neighbors, tree=tree_all)
    median = float(np.median(knn_dist))
    usable = np.flatnonzero(knn_inliers(knn_dist, pts, tree_all, normal_neighbors))
    tree = tree_all if len(usable) == len(pts) else KDTree(pts[usable])
    return PreparedTarget(points=pts, normals=normals, boundary=boundary, usable_index=usable,
                          tree=tree, spacing=median, colors=colors)


MIN_INLIERS = 4
"""When fewer points pass the outlier test, it keeps them all."""


def knn_inliers(knn_dist: np.ndarray, points: np.ndarray | None = None, tree: KDTree | None = None,
                k: int = 12) -> np.ndarray:
    """(N,) bool: not an outlier, by the mean distance to its k nearest neighbours (N,) against the median: at most
    OUTLIER_KNN_RATIO x; and, given the points (N, 3) (and their KD-tree), not both over OUTLIER_KNN_SPREAD robust
    standard deviations above it in log scale and less planar (surface_variation) than the median of
    VARIATION_SAMPLE points. All, when fewer than MIN_INLIERS pass."""
    median = float(np.median(knn_dist))
    if median <= 0:
        return np.ones(len(knn_dist), dtype=bool)
    log = np.log(np.maximum(knn_dist, 1e-300) / median)
    keep = log <= np.log(OUTLIER_KNN_RATIO)
    if points is not None:
        spread = 1.4826 * float(np.median(np.abs(log)))
        doubt = np.flatnonzero(keep & (log > OUTLIER_KNN_SPREAD * spread))
        if len(doubt):
            tree = tree if tree is not None else KDTree(points)
            typical = float(np.median(surface_variation(points, tree, thin(len(points), VARIATION_SAMPLE), k)))
            keep[doubt] = surface_variation(points, tree, doubt, k) <= typical
    return keep if keep.sum() >= MIN_INLIERS else np.ones(len(knn_dist), dtype=bool)


def surface_variation(points: np.ndarray, tree: KDTree, index: np.ndarray, k: int) -> np.ndarray:
    """(len(index),) λ0 / (λ0 + λ1 + λ2) of the covariance of each indexed point's k + 1 nearest points: 0 on a
    plane, 1/3 for an isotropic blob (the smallest eigenvalue's share)."""
    k = int(min(k, len(points) - 1))
    _, idx = tree.query(points[index], k=k + 1, workers=query_workers(len(index)))
    nbr = points[idx]
    centered = nbr - nbr.mean(axis=1, keepdims=True)
    eig = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", centered, centered))
    total = eig.sum(axis=1)
    return np.divide(eig[:, 0], total, out=np.zeros(len(index)), where=total > 0)


def point_cloud_inliers(surface: Surface, k: int) -> np.ndarray:
    """(N,) bool: the points of a point cloud that pass prepare_target's outlier test (k neighbours; on all of
    them, where prepare_target first thins a cloud over max_target_points); every vertex of a mesh."""
    pts = surface.vertices
    if surface.is_mesh or len(pts) <= k:
        return np.ones(len(pts), dtype=bool)
    tree = KDTree(pts)
    dist, _ = tree.query(pts, k=k + 1, workers=query_workers(len(pts)))
    return knn_inliers(dist[:, 1:].mean(axis=1), pts, tree, k)


def thin(n: int, limit: int) -> np.ndarray:
    """Indices of a fixed random subset of at most `limit` of n items, in order (seeded: deterministic)."""
    if n <= limit:
        return np.arange(n)
    return np.sort(np.random.default_rng(0).choice(n, limit, replace=False))


def vertex_face_table(num_vertices: int, faces: np.ndarray) -> np.ndarray:
    """(V, D) indices of the faces around each vertex, padded with -1 (D = max valence; a compiled counting sort,
    solver.kernels.tables: the argsort of a million-vertex mesh's corners took 0.6 s)."""
    return vertex_faces(num_vertices, faces)


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray):
    """Closest point on triangle (a, b, c) to p, for arrays of shape (..., 3).

    Returns the points (..., 3) and barycentric coordinates (..., 3).
    Ericson, Real-Time Collision Detection, 5.1.5, vectorized over the Voronoi regions.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("...i,...i", ab, ap)
    d2 = np.einsum("...i,...i", ac, ap)
    bp = p - b
    d3 = np.einsum("...i,...i", ab, bp)
    d4 = np.einsum("...i,...i", ac, bp)
    cp = p - c
    d5 = np.einsum("...i,...i", ab, cp)
    d6 = np.einsum("...i,...i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v = np.where(denom != 0, vb / denom, 0.0)
        w = np.where(denom != 0, vc / denom, 0.0)
        bary = np.stack([1 - v - w, v, w], axis=-1)                      # interior
        # Ericson tests A, B, AB, C, AC, BC in that order and returns at the first hit;
        # applying the overrides in reverse order gives the same winner.
        t_bc = np.clip(np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0), 0, 1)
        on_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        bary = np.where(on_bc[..., None], np.stack([np.zeros_like(t_bc), 1 - t_bc, t_bc], -1), bary)
        t_ac = np.clip(np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0), 0, 1)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        bary = np.where(on_ac[..., None], np.stack([1 - t_ac, np.zeros_like(t_ac), t_ac], -1), bary)
        bary = np.where(((d6 >= 0) & (d5 <= d6))[..., None], [0.0, 0.0, 1.0], bary)
        t_ab = np.clip(np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0), 0, 1)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        bary = np.where(on_ab[..., None], np.stack([1 - t_ab, t_ab, np.zeros_like(t_ab)], -1), bary)
        bary = np.where(((d3 >= 0) & (d4 <= d3))[..., None], [0.0, 1.0, 0.0], bary)
        bary = np.where(((d1 <= 0) & (d2 <= 0))[..., None], [1.0, 0.0, 0.0], bary)
    point = bary[..., 0:1] * a + bary[..., 1:2] * b + bary[..., 2:3] * c
    return point, bary
