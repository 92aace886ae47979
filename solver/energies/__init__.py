"""Energy terms. Each is a small class with

    residuals(transforms)        -> r (R,)
    linearize(transforms)        -> (r (R,), J sparse (R, dof M))      the reference, for checks
    normal_equations(transforms) -> (JᵀJ (dof M, dof M), Jᵀr (dof M,), r·r)  what the solver uses

and the point-pair data term also normal_operator(transforms), with JᵀJ kept factored as a NormalOperator
(operator.py: products with vectors for conjugate gradients on a reused factor, without forming Bᵀ Q B)

where the energy is r·r and J = ∂r/∂x for the node increments x: dof = 6 for rotation nodes
(solver.deformation), 12 for affine nodes (solver.affine).
"""
from .arap import ArapTerm
from .data import PointPairTerm
from .elastic import AffineConsistencyTerm, OrthogonalityTerm
from .laplacian import LaplacianTerm
from .operator import NormalOperator, as_matrix
from .stack import normal_equations_all, normal_operator_all, total_energy

__all__ = ["AffineConsistencyTerm", "ArapTerm", "LaplacianTerm", "NormalOperator", "OrthogonalityTerm",
           "PointPairTerm", "as_matrix", "normal_equations_all", "normal_operator_all", "total_energy"]
