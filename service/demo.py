"""The built-in demo: a capsule and the same capsule bent by a known smooth deformation.

`bend(points)` is the ground truth, so the demo can report how far each registered vertex
is from where it should be.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

BEND_RADIUS = 2.5
"""Radius of curvature of the bend; the capsule is about 2.6 long, so it bends by about 60 degrees."""


@dataclass(frozen=True)
class DemoProblem:
    source: trimesh.Trimesh
    target: trimesh.Trimesh
    ground_truth: np.ndarray
    """(N, 3) where each source vertex belongs on the target."""


def bend(points: np.ndarray, radius: float = BEND_RADIUS) -> np.ndarray:
    """Bend along z around an axis parallel to y at x = radius (arc length along z is kept)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    theta = z / radius
    r = radius - x
    return np.column_stack([radius - r * np.cos(theta), y, r * np.sin(theta)])


def make_problem() -> DemoProblem:
    source = trimesh.creation.capsule(height=1.8, radius=0.4, count=[24, 24])
    source = trimesh.Trimesh(source.vertices, source.faces, process=False)
    truth = bend(np.asarray(source.vertices))
    target = trimesh.Trimesh(truth, source.faces, process=False)
    return DemoProblem(source=source, target=target, ground_truth=truth)


def error_report(problem: DemoProblem, vertices: np.ndarray) -> dict[str, float]:
    err = np.linalg.norm(vertices - problem.ground_truth, axis=1)
    diag = float(np.linalg.norm(np.ptp(problem.ground_truth, axis=0)))
    start = np.linalg.norm(np.asarray(problem.source.vertices) - problem.ground_truth, axis=1)
    return {"diagonal": diag, "initial_mean": float(start.mean()), "mean": float(err.mean()),
            "p95": float(np.percentile(err, 95)), "max": float(err.max())}
