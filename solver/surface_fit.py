"""Higher-order target approximation: each match moved onto a local fit of the target around it.

A noisy target's matched sample c carries its noise straight into the point-to-plane
residual nᵀ(f(v) - c). Here the k target points nearest to c are fitted and c is replaced
by its projection onto that fit (the seeds' moving-least-squares / quadric approximation),
with the fit's normal:

    plane (first-order MLS)  centroid μ and normal n = the smallest principal axis of the k
                             points;  c' = c - nᵀ(c - μ) n
    quadric                  in the plane's frame (u, v along the axes, w along n), the
                             least-squares height field w = a u² + b uv + c v² + d u + e v + f;
                             c' = μ + u_c t₁ + v_c t₂ + w(u_c, v_c) n, normal ∝ n - w_u t₁ - w_v t₂

The match keeps its place along the surface (c's own u, v), so the point-to-point term still
holds against sliding; only the noise across the surface is averaged out. Normals are
oriented like the match's original normal.
"""
from __future__ import annotations

import numpy as np

from .correspondence import Matches
from .spatial import query_workers
from .target import PreparedTarget

QUADRIC_RIDGE = 1e-8
"""Tikhonov term on the quadric fit's normal equations, relative to each unknown's own diagonal entry
(keeps a degenerate neighbourhood, e.g. points on a line, solvable without biasing a good one)."""


def fit_matches(target: PreparedTarget, matches: Matches, kind: str, neighbors: int) -> Matches:
    """Matches with points (P, 3) and normals (P, 3) moved onto the local `kind` fit ('plane' or 'quadric')."""
    live = np.flatnonzero(matches.weights > 0)       # rejected matches keep their points: they weigh nothing
    if kind == "point" or len(live) == 0:
        return matches
    points, normals = matches.points.copy(), matches.normals.copy()
    points[live], normals[live] = fit_points(target, matches.points[live], matches.normals[live], kind, neighbors)
    return Matches(matches.source_index, points, normals, matches.weights)


def fit_points(target: PreparedTarget, points: np.ndarray, normals: np.ndarray, kind: str, neighbors: int):
    """points (P, 3) with normals (P, 3) projected onto the local fit: new points (P, 3), unit normals (P, 3)."""
    k = min(neighbors, len(target.usable_index))
    _, j = target.tree.query(points, k=k, workers=query_workers(len(points)))
    near = target.points[target.usable_index[j.reshape(len(points), k)]]                # (P, k, 3)
    mu = near.mean(axis=1)
    centred = near - mu[:, None, :]
    _, axes = np.linalg.eigh(np.einsum("pki,pkj->pij", centred, centred))            # ascending eigenvalues
    n = axes[:, :, 0]
    t1, t2 = axes[:, :, 2], axes[:, :, 1]
    flip = np.einsum("pi,pi->p", n, normals) < 0
    n = np.where(flip[:, None], -n, n)
    rel = points - mu
    if kind == "plane":
        return points - np.einsum("pi,pi->p", n, rel)[:, None] * n, n
    if kind != "quadric":
        raise ValueError(f"unknown target fit {kind!r}")
    u, v, w = (np.einsum("pki,pi->pk", centred, axis) for axis in (t1, t2, n))
    design = np.stack([u * u, u * v, v * v, u, v, np.ones_like(u)], axis=2)            # (P, k, 6)
    normal_eq = np.einsum("pka,pkb->pab", design, design)
    ridge = QUADRIC_RIDGE * np.einsum("paa->pa", normal_eq)[:, :, None] * np.eye(6)   # per-column, scale-free
    coef = np.linalg.solve(normal_eq + ridge, np.einsum("pka,pk->pa", design, w)[..., None])[..., 0]
    uc, vc = np.einsum("pi,pi->p", rel, t1), np.einsum("pi,pi->p", rel, t2)
    a, b, c, d, e, f = coef.T
    height = a * uc * uc + b * uc * vc + c * vc * vc + d * uc + e * vc + f
    wu, wv = 2 * a * uc + b * vc + d, b * uc + 2 * c * vc + e
    fitted = mu + uc[:, None] * t1 + vc[:, None] * t2 + height[:, None] * n
    normal = n - wu[:, None] * t1 - wv[:, None] * t2
    return fitted, normal / np.linalg.norm(normal, axis=1, keepdims=True)
