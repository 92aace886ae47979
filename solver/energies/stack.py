"""Summing terms into one least-squares problem."""
from __future__ import annotations

import numpy as np

from .operator import NormalOperator


def normal_equations_all(terms, transforms):
    """Σ JᵀJ (n, n), Σ Jᵀr (n,) and Σ r·r over terms."""
    hess, grad, energy = terms[0].normal_equations(transforms)
    for term in terms[1:]:
        h, g, e = term.normal_equations(transforms)
        hess = hess + h
        grad = grad + g
        energy += e
    return hess.tocsr(), grad, energy


def normal_operator_all(terms, transforms):
    """normal_equations_all with Σ JᵀJ as a NormalOperator: the terms that have a normal_operator (the point-pair
    data terms) stay factored, the others' matrices are summed into it."""
    hess = None
    grad = None
    energy = 0.0
    for term in terms:
        h, g, e = (term.normal_operator if hasattr(term, "normal_operator") else term.normal_equations)(transforms)
        hess = (NormalOperator(len(g)) if hess is None else hess) + h
        grad = g if grad is None else grad + g
        energy += e
    return hess, grad, energy


def total_energy(terms, transforms) -> float:
    """Σ over terms of r·r."""
    return float(sum(np.dot(r, r) for r in (t.residuals(transforms) for t in terms)))
