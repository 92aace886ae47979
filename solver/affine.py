"""Affine node transforms: the deformation f carried by per-node affine maps (12 unknowns per node).

Each node j has a 3x3 matrix A_j and a translation t_j; a point v with blend nodes j and
weights w_j moves to

    f(v) = Σ_j w_j [ A_j (v - g_j) + g_j + t_j ],

the same blend as solver.deformation.NodeTransforms, with A_j not restricted to a rotation.
The update is additive, A_j ← A_j + δA_j, t_j ← t_j + δt_j, so f is linear in the unknowns
x_j = (vec δA_j (row-major, 9), δt_j (3)), node-major at columns 12j + 0..11:

    ∂f_d(v)/∂A_j[d, e] = w_j (v - g_j)_e,     ∂f_d(v)/∂t_j[d] = w_j.

Normals follow the blended map's cofactor (inverse transpose up to a positive factor when
det > 0): n ↦ normalize(cof(Σ_j w_j A_j) n).

Used by the elastic and thin-plate-spline regularizers (solver.energies.elastic,
solver.energies.laplacian); the ARAP path keeps NodeTransforms and its 6 unknowns per node.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kernels import blend

AFFINE_DOF = 12
"""Unknowns per node: δA row-major (9), δt (3)."""


@dataclass
class AffineNodeTransforms:
    """matrices (M, 3, 3) and translations (M, 3) of the graph nodes (positions (M, 3))."""

    nodes: np.ndarray
    matrices: np.ndarray
    translations: np.ndarray

    dof = AFFINE_DOF

    @classmethod
    def identity(cls, nodes: np.ndarray) -> AffineNodeTransforms:
        m = len(nodes)
        return cls(nodes, np.tile(np.eye(3), (m, 1, 1)), np.zeros((m, 3)))

    @classmethod
    def from_rigid(cls, transforms) -> AffineNodeTransforms:
        """The same deformation as a NodeTransforms (rotations become the matrices)."""
        return cls(transforms.nodes, transforms.rotations.copy(), transforms.translations.copy())

    def copy(self) -> AffineNodeTransforms:
        return AffineNodeTransforms(self.nodes, self.matrices.copy(), self.translations.copy())

    def updated(self, step: np.ndarray) -> AffineNodeTransforms:
        """Apply a step (M * 12,) = per node (vec δA, δt): A ← A + δA, t ← t + δt."""
        x = step.reshape(-1, AFFINE_DOF)
        return AffineNodeTransforms(self.nodes, self.matrices + x[:, :9].reshape(-1, 3, 3),
                                    self.translations + x[:, 9:])

    def resampled(self, nodes: np.ndarray, point_nodes: np.ndarray,
                  point_weights: np.ndarray) -> AffineNodeTransforms:
        """Transforms for other nodes (M', 3): t = f(g) - g and the blended matrix Σ w_j A_j."""
        moved = self.apply(nodes, point_nodes, point_weights)
        blended = np.einsum("mk,mkij->mij", point_weights, self.matrices[point_nodes])
        return AffineNodeTransforms(nodes, blended, moved - nodes)

    def offsets(self, points: np.ndarray, point_nodes: np.ndarray) -> np.ndarray:
        """(N, K, 3) rest offsets v - g_j of each point from its blend nodes."""
        return points[:, None, :] - self.nodes[point_nodes]

    def arms(self, points: np.ndarray, point_nodes: np.ndarray) -> np.ndarray:
        """(N, K, 3) mapped offsets A_j (v - g_j)."""
        return self.deform(points, point_nodes, np.zeros(point_nodes.shape))[0]

    def apply(self, points: np.ndarray, point_nodes: np.ndarray, point_weights: np.ndarray) -> np.ndarray:
        """(N, 3) deformed points f(v) for points (N, 3) with blend nodes/weights (N, K)."""
        return blend.apply(self.matrices, self.translations, self.nodes, points, point_nodes, point_weights, True)

    def deform(self, points: np.ndarray, point_nodes: np.ndarray,
               point_weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The mapped offsets (N, K, 3) of `arms` and the deformed points (N, 3) of `apply`, computed once (the
        blend of solver.kernels.blend, as for rotation nodes)."""
        return blend.deform(self.matrices, self.translations, self.nodes, points, point_nodes, point_weights, True)

    def rotate_normals(self, normals: np.ndarray, point_nodes: np.ndarray, point_weights: np.ndarray) -> np.ndarray:
        """(N, 3) unit normals under the blended map: normalize(cof(Σ w_j A_j) n)."""
        return blend.cofactor_normals(self.matrices, normals, point_nodes, point_weights)


def cofactor(a: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cofactor matrices det(A) A⁻ᵀ, built from cross products of A's columns (no inverse)."""
    c0, c1, c2 = a[..., :, 0], a[..., :, 1], a[..., :, 2]
    return np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=-1)
