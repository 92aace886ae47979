"""The deformation f carried by the graph's node transforms, and its derivative.

Each node j has a rotation R_j and a translation t_j; a point v with blend nodes j and
weights w_j moves to

    f(v) = Σ_j w_j [ R_j (v - g_j) + g_j + t_j ].

Rotations are latent variables updated in the world frame,
R_j ← exp([ω_j]×) R_j ≈ (I + [ω_j]×) R_j, so a Gauss-Newton step solves for
x_j = (ω_j, δt_j) (6 unknowns per node, node-major: column 6j + 0..5) and

    ∂f(v)/∂ω_j = -w_j [R_j (v - g_j)]×,     ∂f(v)/∂t_j = w_j I.

After the step R_j is replaced by the exact exp([ω_j]×) R_j (Rodrigues), so it stays a
rotation. Normals follow the blended rotation: n ↦ normalize(Σ_j w_j R_j n).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kernels import blend

DOF = 6
"""Unknowns per node: rotation increment ω (3), translation increment δt (3)."""


@dataclass(frozen=True)
class NodeTransforms:
    """rotations (M, 3, 3) and translations (M, 3) of the graph nodes (positions (M, 3)).

    Never changed: the fields cannot be reassigned and the rotation and translation arrays are made read-only (a
    step, `updated`, makes new ones), so results cached per transforms (solver.sequence.tracking.DataSample) cannot
    go stale. The caller gives up the arrays it passes (they become read-only; pass copies to keep writing yours).
    `nodes` is the graph's, shared by every transforms of it, and left as it is."""

    nodes: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray

    dof = DOF

    def __post_init__(self) -> None:
        for name in ("rotations", "translations"):
            array = np.asarray(getattr(self, name), dtype=np.float64)
            array.flags.writeable = False
            object.__setattr__(self, name, array)

    @classmethod
    def identity(cls, nodes: np.ndarray) -> NodeTransforms:
        m = len(nodes)
        return cls(nodes, np.tile(np.eye(3), (m, 1, 1)), np.zeros((m, 3)))

    def copy(self) -> NodeTransforms:
        return NodeTransforms(self.nodes, self.rotations.copy(), self.translations.copy())

    def updated(self, step: np.ndarray) -> NodeTransforms:
        """Apply a step (M * 6,) = per node (ω, δt): R ← exp([ω]×) R exactly, t ← t + δt."""
        x = step.reshape(-1, DOF)
        return NodeTransforms(self.nodes, rodrigues(x[:, :3]) @ self.rotations, self.translations + x[:, 3:])

    def resampled(self, nodes: np.ndarray, point_nodes: np.ndarray, point_weights: np.ndarray) -> NodeTransforms:
        """Transforms for other nodes (M', 3) that reproduce this deformation there.

        point_nodes / point_weights (M', K) blend the new nodes from this graph's nodes;
        each new node takes t = f(g) - g and the rotation nearest (polar decomposition)
        to the blended rotation Σ w_j R_j.
        """
        moved = self.apply(nodes, point_nodes, point_weights)
        blended = np.einsum("mk,mkij->mij", point_weights, self.rotations[point_nodes])
        u, _, vt = np.linalg.svd(blended)
        fix = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
        u[:, :, 2] *= fix[:, None]
        return NodeTransforms(nodes, u @ vt, moved - nodes)

    def arms(self, points: np.ndarray, point_nodes: np.ndarray) -> np.ndarray:
        """(N, K, 3) rotated offsets a_jk = R_j (v - g_j) of each point from its blend nodes."""
        return self.deform(points, point_nodes, np.zeros(np.shape(point_nodes)))[0]

    def apply(self, points: np.ndarray, point_nodes: np.ndarray, point_weights: np.ndarray) -> np.ndarray:
        """(N, 3) deformed points f(v) for points (N, 3) with blend nodes/weights (N, K)."""
        return blend.apply(self.rotations, self.translations, self.nodes, points, point_nodes, point_weights)

    def deform(self, points: np.ndarray, point_nodes: np.ndarray,
               point_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The arms (N, K, 3) of `arms` and the deformed points (N, 3) of `apply`, computed once."""
        return blend.deform(self.rotations, self.translations, self.nodes, points, point_nodes, point_weights)

    def rotate_normals(self, normals: np.ndarray, point_nodes: np.ndarray, point_weights: np.ndarray) -> np.ndarray:
        """(N, 3) unit normals turned by the blended rotation."""
        return blend.rotate_normals(self.rotations, normals, point_nodes, point_weights)


def skew(v: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices [v]× with [v]× u = v × u."""
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([
        np.stack([z, -w, y], -1),
        np.stack([w, z, -x], -1),
        np.stack([-y, x, z], -1),
    ], -2)


def rodrigues(omega: np.ndarray) -> np.ndarray:
    """(M, 3, 3) exp([ω]×) for ω (M, 3): I + sinθ/θ K + (1 - cosθ)/θ² K², K = [ω]×."""
    theta = np.linalg.norm(omega, axis=1)
    k = skew(omega)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k)
