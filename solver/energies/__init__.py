"""Energy terms. Each is a small class with

    residuals(transforms)        -> r (R,)
    linearize(transforms)        -> (r (R,), J sparse (R, 6M))      the reference, for checks
    normal_equations(transforms) -> (JᵀJ (6M, 6M), Jᵀr (6M,), r·r)  what the solver uses

where the energy is r·r and J = ∂r/∂x for the node increments x (see solver.deformation).
"""
from .arap import ArapTerm
from .data import PointPairTerm
from .stack import normal_equations_all, total_energy

__all__ = ["ArapTerm", "PointPairTerm", "normal_equations_all", "total_energy"]
