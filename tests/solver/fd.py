"""The finite-difference check every term's analytic Jacobian must pass (tests/solver/test_*.py)."""
from __future__ import annotations

import numpy as np
import pytest

EPS = 1e-6
"""Central-difference step on the unknowns."""


def check_term(term, state, rng: np.random.Generator, n: int) -> None:
    """term.linearize(state) against central differences of term.residuals, for a term over `n` unknowns
    (`state.updated(x)` applies an increment x (n,)): along random directions and column by column on a few
    unknowns (so a wrong sign in one block cannot cancel out); then its normal equations against JᵀJ and Jᵀr, and,
    for a term with a normal_operator (JᵀJ kept factored), that operator's products, diagonal and assembly."""
    r, jac = term.linearize(state)
    assert jac.shape == (len(r), n)
    np.testing.assert_allclose(r, term.residuals(state), atol=1e-12)
    for _ in range(3):
        direction = rng.normal(size=n)
        forward = term.residuals(state.updated(EPS * direction))
        backward = term.residuals(state.updated(-EPS * direction))
        fd = (forward - backward) / (2 * EPS)
        np.testing.assert_allclose(jac @ direction, fd, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(fd).max()))
    for col in rng.choice(n, 12, replace=False):
        e = np.zeros(n)
        e[col] = 1.0
        fd = (term.residuals(state.updated(EPS * e)) - term.residuals(state.updated(-EPS * e))) / (2 * EPS)
        np.testing.assert_allclose(jac[:, col].toarray().ravel(), fd, atol=1e-7)
    hess, grad, energy = term.normal_equations(state)
    np.testing.assert_allclose(hess.toarray(), (jac.T @ jac).toarray(), atol=1e-10)
    np.testing.assert_allclose(grad, jac.T @ r, atol=1e-10)
    assert energy == pytest.approx(float(r @ r), rel=1e-12)
    if hasattr(term, "normal_operator"):
        operator, grad_op, energy_op = term.normal_operator(state)
        dense = (jac.T @ jac).toarray()
        x = rng.normal(size=n)
        np.testing.assert_allclose(operator @ x, dense @ x, atol=1e-10 * max(1.0, np.abs(dense @ x).max()))
        np.testing.assert_allclose(operator.diagonal(), np.diag(dense), atol=1e-10)
        np.testing.assert_allclose(operator.tocsr().toarray(), dense, atol=1e-10)
        np.testing.assert_allclose(grad_op, jac.T @ r, atol=1e-10)
        assert energy_op == pytest.approx(float(r @ r), rel=1e-12)
