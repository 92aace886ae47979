"""The one record every method receives: a source, a target, and the ground truth to score against."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Case:
    """A registration problem with ground truth.

    source_vertices : (N, 3) float  the surface to deform
    source_faces    : (F, 3) int    its triangles (every case here has a mesh source)
    target_vertices : (M, 3) float  what to deform onto
    target_faces    : (G, 3) int or None  None for a point-cloud target
    gt_vertices     : (N, 3) float  the true position of each source vertex on the target
    gt_faces        : (F, 3) int    triangles for the flip test on gt_vertices (normally source_faces)
    diagonal        : float         bbox diagonal of the full, clean target: the unit of every error
    landmarks       : ((L,) int, (L, 3) float) or None  source vertex indices and their target points
    source_colors   : (N, 3) float in [0, 1] or None  per-vertex sRGB colors of the source (bench/color.py)
    target_colors   : (M, 3) float in [0, 1] or None  per-point colors of the target
    """

    name: str
    group: str
    description: str
    source_vertices: np.ndarray
    source_faces: np.ndarray
    target_vertices: np.ndarray
    target_faces: np.ndarray | None
    gt_vertices: np.ndarray
    gt_faces: np.ndarray
    diagonal: float
    landmarks: tuple[np.ndarray, np.ndarray] | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    source_colors: np.ndarray | None = None
    target_colors: np.ndarray | None = None

    @property
    def target_kind(self) -> str:
        return "mesh" if self.target_faces is not None and len(self.target_faces) else "points"

    def summary(self) -> dict:
        return {
            "name": self.name,
            "group": self.group,
            "description": self.description,
            "source_vertices": int(len(self.source_vertices)),
            "target_points": int(len(self.target_vertices)),
            "target_kind": self.target_kind,
            "landmarks": 0 if self.landmarks is None else int(len(self.landmarks[0])),
            "diagonal": float(self.diagonal),
            "notes": list(self.notes),
        }


def bbox_diagonal(points: np.ndarray) -> float:
    points = np.asarray(points, dtype=np.float64)
    return float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))


CROP_DIRECTION = (1.0, 0.35, 0.2)
"""crop_mesh's default cut direction."""


def crop_mesh(vertices: np.ndarray, faces: np.ndarray | None, fraction: float,
              direction=CROP_DIRECTION) -> tuple[np.ndarray, np.ndarray | None]:
    """Cut away the `fraction` of vertices lying farthest along `direction` (a plane cut).

    Faces touching a removed vertex are dropped, and so are vertices no face uses any more.
    """
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    height = vertices @ d
    keep = height <= np.quantile(height, 1.0 - fraction)
    if faces is None:
        return vertices[keep], None
    faces = faces[keep[faces].all(axis=1)]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[used] = np.arange(int(used.sum()))
    return vertices[used], remap[faces]


def farthest_point_indices(points: np.ndarray, count: int) -> np.ndarray:
    """`count` indices by farthest-point sampling, starting from the point farthest from the centroid."""
    points = np.asarray(points, dtype=np.float64)
    first = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    chosen = [first]
    dist = np.linalg.norm(points - points[first], axis=1)
    for _ in range(count - 1):
        nxt = int(np.argmax(dist))
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(points - points[nxt], axis=1))
    return np.asarray(chosen, dtype=np.int64)
