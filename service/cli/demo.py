"""The built-in demo: a bumpy bar and the same bar bent by a known smooth deformation.

`bend(points)` is the ground truth, so the demo can report how far each registered vertex
is from where it should be.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

BEND_RADIUS = 2.5
"""Radius of curvature of the bend; the bar is about 2.6 long, so it bends by about 60 degrees."""
BUMPS = 30
"""Random bumps on the bar, so that no part of it is symmetric and the true match is the only good one."""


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


def bumpy_bar(subdivisions: int = 4, seed: int = 7) -> trimesh.Trimesh:
    """An ellipsoid 2.6 long along z and 0.8 across, covered in random bumps (2562 vertices)."""
    sphere = trimesh.creation.icosphere(subdivisions)
    rng = np.random.default_rng(seed)
    centres = sphere.vertices[rng.choice(len(sphere.vertices), BUMPS, replace=False)]
    height = rng.uniform(0.1, 0.25, BUMPS) * rng.choice([-1.0, 1.0], BUMPS)
    d2 = ((sphere.vertices[:, None, :] - centres[None]) ** 2).sum(-1)
    radial = 1 + np.exp(-d2 / (2 * 0.18**2)) @ height
    return trimesh.Trimesh(sphere.vertices * radial[:, None] * [0.4, 0.4, 1.3], sphere.faces, process=False)


def make_problem() -> DemoProblem:
    source = bumpy_bar()
    truth = bend(np.asarray(source.vertices))
    target = trimesh.Trimesh(truth, source.faces, process=False)
    return DemoProblem(source=source, target=target, ground_truth=truth)


def error_report(problem: DemoProblem, vertices: np.ndarray) -> dict[str, float]:
    err = np.linalg.norm(vertices - problem.ground_truth, axis=1)
    diag = float(np.linalg.norm(np.ptp(problem.ground_truth, axis=0)))
    start = np.linalg.norm(np.asarray(problem.source.vertices) - problem.ground_truth, axis=1)
    return {"diagonal": diag, "initial_mean": float(start.mean()), "mean": float(err.mean()),
            "p95": float(np.percentile(err, 95)), "max": float(err.max())}
