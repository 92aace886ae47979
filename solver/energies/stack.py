"""Summing terms into one least-squares problem."""
from __future__ import annotations

import numpy as np


def normal_equations_all(terms, transforms):
    """Σ JᵀJ (n, n), Σ Jᵀr (n,) and Σ r·r over terms."""
    hess, grad, energy = terms[0].normal_equations(transforms)
    for term in terms[1:]:
        h, g, e = term.normal_equations(transforms)
        hess = hess + h
        grad = grad + g
        energy += e
    return hess.tocsr(), grad, energy


def total_energy(terms, transforms) -> float:
    """Σ over terms of r·r."""
    return float(sum(np.dot(r, r) for r in (t.residuals(transforms) for t in terms)))
