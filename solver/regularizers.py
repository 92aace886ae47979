"""The deformation model chosen per job (RegistrationParams.regularizer): its node transforms and terms.

    arap     rotation nodes (6 unknowns), ArapTerm: as rigid as possible, stretch costs like bending
    elastic  affine nodes (12 unknowns), AffineConsistencyTerm + κ OrthogonalityTerm: stretch costs κ
             times what ARAP charges, bending as ARAP; κ per stage from RegistrationParams.rigidity_schedule
    tps      affine nodes (12 unknowns), LaplacianTerm on the displacements + a weak consistency tie:
             stretch is free, bending costs (a thin-plate-spline-like smoothness)

All take the stage's stiffness λ, so the same stiff-to-soft schedule drives each.
"""
from __future__ import annotations

import numpy as np

from .affine import AffineNodeTransforms
from .deformation import NodeTransforms
from .energies import AffineConsistencyTerm, ArapTerm, LaplacianTerm, OrthogonalityTerm
from .graph import DeformationGraph

TPS_CONSISTENCY = 0.1
"""Weight of the consistency tie in the tps model, relative to the Laplacian's λ."""


def initial_transforms(regularizer: str, nodes: np.ndarray):
    """Identity transforms of the kind the model solves for."""
    if regularizer == "arap":
        return NodeTransforms.identity(nodes)
    return AffineNodeTransforms.identity(nodes)


def regularizer_terms(regularizer: str, graph: DeformationGraph, stiffness: float, rigidity: float,
                      edge_weights: np.ndarray | None = None) -> list:
    """The regularizer's energy terms at stiffness λ on `graph`; edge_weights (E,) only for 'arap' (robust ARAP)."""
    m = graph.num_nodes
    if regularizer == "arap":
        return [ArapTerm(graph.edges, stiffness, graph.spacing, m, edge_weights)]
    if regularizer == "elastic":
        return [AffineConsistencyTerm(graph.edges, stiffness, graph.spacing, m),
                OrthogonalityTerm(stiffness, rigidity, m)]
    if regularizer == "tps":
        return [LaplacianTerm(graph.edges, stiffness, graph.spacing, m, AffineNodeTransforms.dof),
                AffineConsistencyTerm(graph.edges, TPS_CONSISTENCY * stiffness, graph.spacing, m)]
    raise ValueError(f"unknown regularizer {regularizer!r}")
