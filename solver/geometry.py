"""In-memory surface representation and its validation.

A `Surface` is the solver's one view of an input: `vertices` (V, 3) float64 and
`faces` (F, 3) int64, or `faces is None` for a point cloud, and optionally `colors`
(V, 3) float64 in [0, 1] (sRGB-encoded, see solver.colors). Vertex order is kept
exactly as given; nothing is merged or reordered.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from .colors import trimesh_colors, validate_colors
from .errors import InvalidGeometryError

MIN_POINTS = 4
"""Fewest points a surface may have: a rigid fit needs at least three non-collinear ones."""
MAX_COORDINATE = 1e100
"""Largest accepted |coordinate|: the solver squares and sums distances, which overflow to inf near 1e154 (a
frame at 1e160 crashed the nearest-neighbour queries before this test)."""


@dataclass(frozen=True)
class Surface:
    """A mesh (`faces` (F, 3)) or a point cloud (`faces is None`).

    vertices : (V, 3) float64
    faces    : (F, 3) int64 or None
    colors   : (V, 3) float64 in [0, 1] (sRGB) or None; the photometric term uses them when both inputs have them
    """

    vertices: np.ndarray
    faces: np.ndarray | None = None
    colors: np.ndarray | None = None

    @property
    def is_mesh(self) -> bool:
        return self.faces is not None and len(self.faces) > 0

    @property
    def kind(self) -> str:
        return "mesh" if self.is_mesh else "points"

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) min and max corner."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def diagonal(self) -> float:
        lo, hi = self.bounds
        return float(np.linalg.norm(hi - lo))


def as_surface(geometry, *, name: str = "geometry") -> Surface:
    """Convert a trimesh.Trimesh, trimesh.PointCloud, Surface or (N, 3) array to a validated Surface.

    A trimesh object's colors are kept when it really has them (explicit vertex colors, a point
    cloud's colors, or a texture sampled at the UVs; see solver.colors.trimesh_colors).
    Raises InvalidGeometryError with a message naming `name` when the input is unusable.
    """
    colors = None
    if isinstance(geometry, Surface):
        vertices, faces, colors = geometry.vertices, geometry.faces, geometry.colors
    elif isinstance(geometry, trimesh.Trimesh):
        vertices, faces, colors = geometry.vertices, geometry.faces, trimesh_colors(geometry)
    elif isinstance(geometry, trimesh.PointCloud):
        vertices, faces, colors = geometry.vertices, None, trimesh_colors(geometry)
    elif isinstance(geometry, trimesh.Scene):
        raise InvalidGeometryError(f"{name}: a scene must be flattened first (use solver.load_surface)")
    else:
        try:
            vertices = np.asarray(geometry, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise InvalidGeometryError(f"{name}: expected a mesh, a point cloud or an (N, 3) array") from exc
        faces = None
    return validate_surface(vertices, faces, colors, name=name)


def validate_surface(vertices, faces=None, colors=None, *, name: str = "geometry") -> Surface:
    """Check coordinates, faces and colors; return a Surface with owned float64/int64 copies.

    `colors` (V, 3) (or (V, 4), alpha dropped): floats in [0, 1], or integers 0-255 (divided by 255).
    """
    vertices = np.array(vertices, dtype=np.float64, copy=True)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise InvalidGeometryError(f"{name}: vertices must have shape (N, 3), got {vertices.shape}")
    if len(vertices) < MIN_POINTS:
        raise InvalidGeometryError(f"{name}: needs at least {MIN_POINTS} points, got {len(vertices)}")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise InvalidGeometryError(f"{name}: {bad} vertices have NaN or infinite coordinates")
    largest = float(np.abs(vertices).max())
    if largest > MAX_COORDINATE:
        raise InvalidGeometryError(f"{name}: coordinates up to {largest:.3g} exceed {MAX_COORDINATE:.0e} in "
                                   "magnitude; rescale the geometry")
    extent = vertices.max(axis=0) - vertices.min(axis=0)
    if not np.linalg.norm(extent) > 0:
        raise InvalidGeometryError(f"{name}: all points coincide (zero extent)")
    if faces is not None:
        faces = np.asarray(faces)
        if faces.size == 0:
            faces = None
        else:
            if faces.ndim != 2 or faces.shape[1] != 3:
                raise InvalidGeometryError(f"{name}: faces must be triangles with shape (F, 3), got {faces.shape}")
            if not np.issubdtype(faces.dtype, np.integer):
                if not np.all(np.isfinite(faces)) or not np.all(faces == np.round(faces)):
                    raise InvalidGeometryError(f"{name}: face indices must be integers")
            faces = faces.astype(np.int64)
            if faces.min() < 0 or faces.max() >= len(vertices):
                raise InvalidGeometryError(
                    f"{name}: face indices must lie in [0, {len(vertices) - 1}], "
                    f"found [{int(faces.min())}, {int(faces.max())}]"
                )
    colors = validate_colors(colors, len(vertices), name=name)
    return Surface(vertices=vertices, faces=faces, colors=colors)
