"""ARAP against a reference pose (frame t-1's deformation) instead of the template.

With the reference node positions y_j = g_j + t_j(ref) and rotations R_j(ref), every directed edge (j, l):

    r_jl = s (h_ref / h) (R_j R_j(ref)ᵀ (y_l - y_j) + x_j - x_l),     x_j = g_j + t_j

i.e. node j's rotation relative to the reference carries the reference edge to the current one. At the
reference itself r = 0, so a shape that stretches over the sequence is not pulled back to the template:
stretch accumulates frame by frame (the template term alone resists it, measured on the elastic cow).
The Jacobian has the template term's form with the arm a_jl = R_j R_j(ref)ᵀ (y_l - y_j):

    ∂r/∂ω_j = -(s h_ref/h) [a_jl]×,   ∂r/∂t_j = (s h_ref/h) I,   ∂r/∂t_l = -(s h_ref/h) I,

so it is solver.energies.ArapTerm with other arms.
"""
from __future__ import annotations

import numpy as np

from ..deformation import NodeTransforms
from ..energies import ArapTerm


class PoseArapTerm(ArapTerm):
    """edges (E, 2), weight λ, node spacing h, and the reference pose `reference` (NodeTransforms)."""

    def __init__(self, edges: np.ndarray, weight: float, spacing: float, num_nodes: int, reference: NodeTransforms):
        super().__init__(edges, weight, spacing, num_nodes)
        j, l = edges[:, 0], edges[:, 1]
        y = reference.nodes + reference.translations
        # R_j(ref)ᵀ (y_l - y_j): the reference edge in node j's rest frame, so the arm is R_j times it
        self._rest_arms = np.einsum("eji,ej->ei", reference.rotations[j], y[l] - y[j])

    def _arms(self, transforms: NodeTransforms) -> np.ndarray:
        j = self.edges[:, 0]
        return np.einsum("eij,ej->ei", transforms.rotations[j], self._rest_arms)
