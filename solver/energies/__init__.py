"""Energy terms. Each is a small class with

    residuals(transforms)        -> r (R,)
    linearize(transforms)        -> (r (R,), J sparse (R, dof M))      the reference, for checks
    normal_equations(transforms) -> (JᵀJ (dof M, dof M), Jᵀr (dof M,), r·r)  what the solver uses

where the energy is r·r and J = ∂r/∂x for the node increments x: dof = 6 for rotation nodes
(solver.deformation), 12 for affine nodes (solver.affine).
"""
from .arap import ArapTerm
from .data import PointPairTerm
from .elastic import AffineConsistencyTerm, OrthogonalityTerm
from .laplacian import LaplacianTerm
from .stack import normal_equations_all, total_energy

__all__ = ["AffineConsistencyTerm", "ArapTerm", "LaplacianTerm", "OrthogonalityTerm", "PointPairTerm",
           "normal_equations_all", "total_energy"]
