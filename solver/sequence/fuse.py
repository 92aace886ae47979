"""The fused template: the data of all frames pulled back into the template's pose and a smooth surface fitted to it.

With the motion f (every frame's node transforms) fixed, the template's shape S is refitted to the data of all
frames at once, the shape half of the alternation

    min_S  Σ_t Σ_q ρ(dist(f_t⁻¹(q), S)) + μ E_smooth(S),

so the frames' noise averages out over the frames instead of staying in the template (frame 0's noisy points when
no template is given).

Pull-back: a frame's point q nearest the deformed template point f_t(x_i) is carried back through the local rigid
motion of x_i, R̄_i the rotation of its heaviest blend node (local_rotations):

    p = x_i + R̄_iᵀ (q - f_t(x_i)).

Shape fit (normal direction only, so points do not slide): each template point x is projected onto the plane of a
weighted fit to the fused cloud's points p_k near it (moving least squares),

    c = Σ w_k p_k / Σ w_k,   n = the smallest eigenvector of Σ w_k (p_k - c)(p_k - c)ᵀ,   x ← x - ((x - c)·n) n,

w_k = (1 - d_k²/h²)² over the K nearest fused points (h: the farthest of them), times a Cauchy weight of the
point's offset from the plane of the previous pass (robust against wrong matches). E_smooth (off by default): a few
steps of normal-direction Laplacian smoothing on the template's k-NN graph, x ← x + μ ((x̄ - x)·n) n (measured on
the noisy cow, μ 0.5, 3 steps: the fused template 0.210 -> 0.276 % of the diagonal from the true surface, the
frame-0 normals it moves along being noisy; so the plane fits alone do the smoothing).

The motion half (the refinement run again on the fused template, SequenceParams.fuse_rounds) is in api.py.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..deformation import NodeTransforms
from ..geometry import Surface
from ..graph import DeformationGraph
from ..source import PreparedSource, prepare_source
from ..spatial import KDTree, query_workers
from ..target import PreparedTarget

PULL_DISTANCE = 4.0
"""A frame point is pulled back only within this x the sample spacing of its nearest deformed template point."""
NEIGHBORS_PER_FRAME = 12
MAX_NEIGHBORS = 256
"""Fused points in each plane fit: NEIGHBORS_PER_FRAME x the frame count, at most MAX_NEIGHBORS (measured with no
template at 0.5 % noise, the fused template's mean distance to the true surface in % of the diagonal for 48 / 96 /
160 / 240 neighbours: cow (10 frames) 0.220 / 0.207 / 0.227 / 0.256, gallop (12) 0.294 / 0.216 / 0.182 / 0.174,
crane (16) - / 0.221 / 0.171 / 0.153; frame 0's points 0.38-0.39; bench/SEQUENCES.md)."""


def local_rotations(transforms: NodeTransforms, graph: DeformationGraph) -> np.ndarray:
    """(N, 3, 3) the local rotation R̄_i of every template point: that of its heaviest blend node (measured against
    the polar part of Σ_j w_ij R_j: the same fused templates to 0.001 % on the noisy crane and cow, 25 % less time)."""
    heaviest = graph.point_nodes[np.arange(len(graph.point_nodes)), np.argmax(graph.point_weights, axis=1)]
    return transforms.rotations[heaviest]


def pull_back(points: np.ndarray, graph: DeformationGraph, transforms: NodeTransforms, data: np.ndarray,
              max_distance: float) -> np.ndarray:
    """The frame's points `data` (Q, 3) carried into the template's pose: (Q', 3), p = x_i + R̄_iᵀ (q - f(x_i)) for
    the template point x_i (of `points` (N, 3)) whose deformed position is nearest q, those within max_distance
    (with affine nodes, A̅_i⁻¹ instead of R̄_iᵀ: the matrix of x_i's heaviest blend node; its pseudo-inverse)."""
    deformed = transforms.apply(points, graph.point_nodes, graph.point_weights)
    dist, i = KDTree(deformed).query(data, k=1, workers=query_workers(len(data)))
    keep = dist <= max_distance
    i, q = i[keep], data[keep]
    if hasattr(transforms, "matrices"):         # affine nodes (the stretch refinement): A̅⁺ (q - f(x))
        heaviest = graph.point_nodes[i, np.argmax(graph.point_weights[i], axis=1)]
        inverse = np.linalg.pinv(transforms.matrices)[heaviest]         # a degenerate node matrix: least squares
        return points[i] + np.einsum("nij,nj->ni", inverse, q - deformed[i])
    rot = local_rotations(transforms, graph)
    return points[i] + np.einsum("nji,nj->ni", rot[i], q - deformed[i])      # R̄ᵀ (q - f(x))


def fused_cloud(points: np.ndarray, graph: DeformationGraph, frames: list[NodeTransforms], data: list[np.ndarray],
                spacing: float) -> np.ndarray:
    """(P, 3) all frames' points `data` (list of (Q_t, 3)) pulled back by their frame's `frames` transforms."""
    return np.concatenate([pull_back(points, graph, f, q, PULL_DISTANCE * spacing) for f, q in zip(frames, data)])


def mls_project(points: np.ndarray, cloud: np.ndarray, neighbors: int, passes: int = 2) -> np.ndarray:
    """(N, 3) `points` moved along the normal of a weighted plane fit to their `neighbors` nearest `cloud` points
    (P, 3) (see the module's equations; the support h: the farthest of them); each pass refits at the moved points
    on the same neighbours, the later ones robust (Cauchy on the offsets from the previous pass's plane, scale
    2 x their robust σ)."""
    k = int(min(neighbors, len(cloud)))
    _, idx = KDTree(cloud).query(points, k=k, workers=query_workers(len(points)))
    near = cloud[idx]                                                       # (N, k, 3)
    out = points.copy()
    centre, normal = None, None
    for _ in range(passes):
        dist2 = np.einsum("nkd,nkd->nk", near - out[:, None, :], near - out[:, None, :])    # (N, k)
        h2 = np.maximum(dist2.max(axis=1, keepdims=True), 1e-300)
        w = (1.0 - dist2 / h2) ** 2 + 1e-12
        if centre is not None:
            off = np.einsum("nkd,nd->nk", near - centre[:, None, :], normal)
            sigma = 1.4826 * np.median(np.abs(off)) + 1e-300
            w = w / (1.0 + (off / (2.0 * sigma)) ** 2)
        w = w / w.sum(axis=1, keepdims=True)
        centre = np.einsum("nk,nkd->nd", w, near)
        rel = near - centre[:, None, :]
        cov = np.matmul((rel * w[:, :, None]).transpose(0, 2, 1), rel)     # (N, 3, 3) Σ w (p - c)(p - c)ᵀ
        normal = np.linalg.eigh(cov)[1][:, :, 0]                            # (N, 3) smallest eigenvector
        out = out - np.einsum("nd,nd->n", out - centre, normal)[:, None] * normal
    return out


def smooth_normal(points: np.ndarray, normals: np.ndarray, neighbors: int, weight: float, steps: int) -> np.ndarray:
    """(N, 3) `steps` of x ← x + weight ((x̄ - x)·n) n, x̄ the mean of x's `neighbors` nearest template points
    (E_smooth; the k-NN graph and the normals (N, 3) fixed)."""
    if weight <= 0 or steps <= 0:
        return points
    _, idx = KDTree(points).query(points, k=neighbors + 1, workers=query_workers(len(points)))
    idx = idx[:, 1:]
    out = points.copy()
    for _ in range(steps):
        lap = out[idx].mean(axis=1) - out
        out = out + weight * np.einsum("nd,nd->n", lap, normals)[:, None] * normals
    return out


def fuse_shape(points: np.ndarray, normals: np.ndarray, graph: DeformationGraph, frames: list[NodeTransforms],
               data: list[np.ndarray], spacing: float, neighbors_per_frame: int = NEIGHBORS_PER_FRAME,
               max_neighbors: int = MAX_NEIGHBORS,
               smooth_weight: float = 0.0, smooth_steps: int = 0) -> np.ndarray:
    """The template points (N, 3) (solver units, the pose the transforms start from; normals (N, 3)) refitted to all
    frames' data (list of (Q_t, 3), solver units) through the frames' transforms: (N, 3). The fit's neighbourhood
    holds min(neighbors_per_frame x T, max_neighbors) fused points."""
    cloud = fused_cloud(points, graph, frames, data, spacing)
    k = min(neighbors_per_frame * len(frames), max_neighbors)
    fitted = mls_project(points, cloud, k)
    return smooth_normal(fitted, normals, 8, smooth_weight, smooth_steps)


def refit_source(src: PreparedSource, graph: DeformationGraph, frames: list[NodeTransforms],
                 targets: list[PreparedTarget], normal_neighbors: int) -> PreparedSource:
    """The template `src` (solver units) with its points refitted to all frames' targets through the frames'
    transforms (fuse_shape: plane fits, no smoothing) and its normals recomputed from them (on their old sides);
    boundary, faces and spacing kept, and the graph's blend nodes and weights stay valid (the points move by about
    the noise)."""
    data = [t.points[t.usable_index] for t in targets]
    points = fuse_shape(src.points, src.normals, graph, frames, data, src.spacing)
    normals = prepare_source(Surface(points, src.faces), normal_neighbors).normals
    flip = np.einsum("nd,nd->n", normals, src.normals) < 0                 # a point cloud's k-NN normals: keep sides
    normals[flip] *= -1.0
    return replace(src, points=points, normals=normals)
