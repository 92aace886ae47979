"""Scores of one registered source against its ground truth.

All lengths are in % of the case's diagonal (bbox diagonal of the full, clean target).

    error       per source vertex: |registered - true position|
    mean, p95   of that error; under_1, under_5 the share of vertices with error < 1% and < 5%
    chamfer     symmetric mean nearest-neighbour distance between the registered vertices and the
                target points: (mean_i d(x_i, T) + mean_j d(t_j, X)) / 2
    flipped     share of source triangles whose normal on the registered vertices points against the
                same triangle's normal on the ground truth (dot < 0); degenerate triangles are skipped
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .case import Case


def vertex_errors(vertices: np.ndarray, case: Case) -> np.ndarray:
    """(N,) error of each vertex, in % of the diagonal."""
    return 100.0 * np.linalg.norm(vertices - case.gt_vertices, axis=1) / case.diagonal


def chamfer(vertices: np.ndarray, target: np.ndarray, diagonal: float) -> float:
    """Symmetric mean nearest-neighbour distance, in % of `diagonal`."""
    d_xt, _ = cKDTree(target).query(vertices, workers=-1)
    d_tx, _ = cKDTree(vertices).query(target, workers=-1)
    return float(100.0 * 0.5 * (d_xt.mean() + d_tx.mean()) / diagonal)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) unnormalized normals and (F,) their lengths."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n, np.linalg.norm(n, axis=1)


def flipped_share(vertices: np.ndarray, gt: np.ndarray, faces: np.ndarray) -> float:
    """% of triangles whose registered normal opposes the ground-truth normal."""
    n_reg, l_reg = face_normals(vertices, faces)
    n_gt, l_gt = face_normals(gt, faces)
    scale = np.median(l_gt[l_gt > 0]) if np.any(l_gt > 0) else 1.0
    ok = l_gt > 1e-9 * scale
    if not ok.any():
        return float("nan")
    dots = np.einsum("ij,ij->i", n_reg[ok], n_gt[ok])
    collapsed = l_reg[ok] <= 1e-12 * scale          # a triangle squashed to nothing counts as folded
    return float(100.0 * np.mean((dots < 0) | collapsed))


def score(vertices: np.ndarray, case: Case) -> dict:
    """Every metric for one result; vertices (N, 3) in source order."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.shape != case.gt_vertices.shape:
        raise ValueError(f"result has shape {vertices.shape}, expected {case.gt_vertices.shape}")
    if not np.isfinite(vertices).all():
        raise ValueError("result has NaN or infinite coordinates")
    e = vertex_errors(vertices, case)
    return {
        "mean": float(e.mean()),
        "p95": float(np.percentile(e, 95)),
        "under_1": float(100.0 * np.mean(e < 1.0)),
        "under_5": float(100.0 * np.mean(e < 5.0)),
        "chamfer": chamfer(vertices, case.target_vertices, case.diagonal),
        "flipped": flipped_share(vertices, case.gt_vertices, case.gt_faces),
    }


def initial(case: Case) -> dict:
    """The same metrics for the undeformed source: how far apart the problem starts."""
    return score(case.source_vertices, case)
