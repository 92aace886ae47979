"""The source in solver units: the frame that normalizes it, its normals, boundary and spacing, its landmarks,
and the target's normals oriented like its own.

The solver frame puts the source's bounding-box centre at the origin and its diagonal at 1, so lengths in the
parameters are fractions of the diagonal.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import InvalidLandmarksError
from .geometry import MAX_COORDINATE, Surface
from .normals import mesh_boundary_vertices, mesh_vertex_normals, point_cloud_normals
from .rigid import to_homogeneous
from .spatial import query_workers
from .target import PreparedTarget, point_cloud_inliers, thin

OUTLIER_FRAME_RATIO = 1.5
"""solver_frame: a point cloud whose bounding-box diagonal is over this x that of its inliers is sized by them."""


@dataclass(frozen=True)
class Frame:
    """x_solver = (x - center) / scale."""

    center: np.ndarray
    scale: float

    def to(self, x: np.ndarray) -> np.ndarray:
        return (x - self.center) / self.scale

    def back(self, x: np.ndarray) -> np.ndarray:
        return x * self.scale + self.center

    def surface(self, surface: Surface) -> Surface:
        """`surface` (caller units) in solver units."""
        return Surface(self.to(surface.vertices), surface.faces, surface.colors)

    def rigid_back(self, rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
        """(4, 4) in caller units of the rigid motion x' = R x + t in solver units:
        x' = R (x - c)/s + t  =>  x ↦ R x + (s t + c - R c)."""
        return to_homogeneous(rot, self.scale * trans + self.center - rot @ self.center)


def solver_frame(surface: Surface, normal_neighbors: int) -> Frame:
    """The solver units of a source or template: its bounding box centred at 0 with diagonal 1. A point cloud with
    gross outliers (solver.target.point_cloud_inliers; they make the diagonal over OUTLIER_FRAME_RATIO x its
    inliers') is sized by its inliers, so the relative settings (node spacing, match distances) keep their meaning
    (measured: 3 points 100 units off a 3-unit bar left a sequence 2 graph nodes and 1-4 % errors)."""
    frame = Frame(center=surface.bounds.mean(axis=0), scale=surface.diagonal)
    if surface.is_mesh:
        return frame
    inliers = surface.vertices[point_cloud_inliers(surface, normal_neighbors)]
    low, high = inliers.min(axis=0), inliers.max(axis=0)
    diagonal = float(np.linalg.norm(high - low))
    if diagonal > 0 and frame.scale > OUTLIER_FRAME_RATIO * diagonal:
        return Frame(center=(low + high) / 2, scale=diagonal)
    return frame


@dataclass(frozen=True)
class PreparedSource:
    """The source in solver units: points (N, 3), normals (N, 3), boundary (N,), sample spacing, and its colors
    (N, 3) sRGB in [0, 1] or None."""

    points: np.ndarray
    faces: np.ndarray | None
    normals: np.ndarray
    boundary: np.ndarray
    spacing: float
    colors: np.ndarray | None = None

    def moved(self, rot: np.ndarray, trans: np.ndarray) -> PreparedSource:
        """The source moved rigidly: x ↦ R x + t (normals rotated)."""
        return PreparedSource(self.points @ rot.T + trans, self.faces, self.normals @ rot.T, self.boundary,
                              self.spacing, self.colors)


def prepare_source(surface: Surface, normal_neighbors: int) -> PreparedSource:
    """Normals, boundary and spacing of `surface` (solver units): a mesh's vertex normals (k-NN normals for its
    loose vertices) and mean edge length, or a point cloud's k-NN normals and median k-NN distance."""
    pts = surface.vertices
    if surface.is_mesh:
        normals = mesh_vertex_normals(pts, surface.faces)
        boundary = mesh_boundary_vertices(len(pts), surface.faces)
        loose = np.linalg.norm(normals, axis=1) == 0
        if loose.any():
            normals[loose] = point_cloud_normals(pts, normal_neighbors)[0][loose]
        edge = pts[surface.faces[:, [1, 2, 0]]] - pts[surface.faces]
        spacing = float(np.linalg.norm(edge, axis=2).mean())
    else:
        normals, boundary, knn = point_cloud_normals(pts, normal_neighbors)
        spacing = float(np.median(knn))
    return PreparedSource(pts, surface.faces, normals, boundary, spacing, surface.colors)


def orient_target_like_source(tgt: PreparedTarget, points: np.ndarray, normals: np.ndarray) -> None:
    """Flip all target normals when most of the source's (points (N, 3), normals (N, 3)) disagree with their
    closest target points': the two inputs use opposite conventions."""
    sample = thin(len(points), 5000)
    _, j = tgt.tree.query(points[sample], k=1, workers=query_workers(len(sample)))
    dots = np.einsum("ij,ij->i", normals[sample], tgt.normals[tgt.usable_index[j]])
    if np.sum(dots < 0) > 0.5 * len(dots):
        tgt.flip_normals()


def check_landmarks(landmarks, num_source: int):
    """(source indices (L,) int64, target points (L, 3)) of `landmarks`, checked against a source of `num_source`
    vertices; (None, None) for none. Raises InvalidLandmarksError."""
    if landmarks is None:
        return None, None
    try:
        idx, pts = landmarks
        idx = np.asarray(idx)
        pts = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidLandmarksError("landmarks must be (source_indices (L,), target_points (L, 3))") from exc
    if idx.ndim != 1 or pts.ndim != 2 or pts.shape != (len(idx), 3):
        raise InvalidLandmarksError(
            f"landmarks must be (L,) indices and (L, 3) points; got {idx.shape} and {pts.shape}")
    if len(idx) == 0:
        return None, None
    if not np.issubdtype(idx.dtype, np.integer) and (not np.all(np.isfinite(idx)) or np.any(idx != np.round(idx))):
        raise InvalidLandmarksError("landmark source indices must be integers")
    idx = idx.astype(np.int64)
    if idx.min() < 0 or idx.max() >= num_source:
        raise InvalidLandmarksError(f"landmark source indices must lie in [0, {num_source - 1}]")
    if not np.isfinite(pts).all():
        raise InvalidLandmarksError("landmark target points must be finite")
    if np.abs(pts).max() > MAX_COORDINATE:
        raise InvalidLandmarksError(f"landmark target points must lie within ±{MAX_COORDINATE:.0e} (as geometry)")
    return idx, pts
