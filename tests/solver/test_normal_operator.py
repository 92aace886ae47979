"""NormalOperator (JᵀJ with the data terms kept factored) against the assembled normal equations, and the
Gauss-Newton step on a reused factor with it against the step on the assembled matrix."""
import numpy as np
import pytest
from scipy import sparse

from solver.energies import ArapTerm, NormalOperator, PointPairTerm, normal_equations_all, normal_operator_all
from solver.gauss_newton import Damping, LMState, lm_step
from solver.linear import solve_spd
from solver.reused_factor import ReusedFactor, factor_spd

from .test_jacobians import _random_state


def _problem(seed=0, m=12, p=120, k=4):
    rng, transforms, points, point_nodes, weights = _random_state(seed, m, p, k)
    pairs = 2 * p
    normals = rng.normal(size=(pairs, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    data = PointPairTerm(points, point_nodes, weights, rng.integers(0, p, pairs),
                         points[rng.integers(0, p, pairs)] + 0.05 * rng.normal(size=(pairs, 3)), normals,
                         rng.random(pairs), 0.1 * rng.random(pairs), m)
    edges = np.array([(i, j) for i in range(m) for j in range(m) if i != j and rng.random() < 0.4])
    return rng, transforms, [data, ArapTerm(edges, weight=0.5, spacing=0.7, num_nodes=m)]


def test_operator_of_all_terms_matches_the_assembled_sum():
    rng, transforms, terms = _problem()
    hess, grad, energy = normal_equations_all(terms, transforms)
    operator, grad_op, energy_op = normal_operator_all(terms, transforms)
    assert isinstance(operator, NormalOperator) and len(operator.parts) == 1
    x = rng.normal(size=hess.shape[0])
    np.testing.assert_allclose(operator @ x, hess @ x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(operator.diagonal(), hess.diagonal(), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(operator.tocsr().toarray(), hess.toarray(), atol=1e-12)
    np.testing.assert_allclose(grad_op, grad, atol=1e-12)
    assert energy_op == pytest.approx(energy, rel=1e-12)


def test_operator_sums():
    """A diagonal matrix goes into the operator's diagonal, other sparse matrices into its matrix; operators add."""
    rng, transforms, terms = _problem(1)
    operator, _, _ = normal_operator_all(terms[:1], transforms)
    n = operator.shape[0]
    d = rng.random(n)
    other = sparse.random(n, n, density=0.05, random_state=2, format="csr")
    other = other + other.T
    dense = operator.tocsr().toarray()
    x = rng.normal(size=n)
    damped = operator + sparse.diags(d, format="csr")
    assert damped.matrix is None and damped.parts == operator.parts
    np.testing.assert_allclose(damped @ x, dense @ x + d * x, atol=1e-12)
    np.testing.assert_allclose((other + operator) @ x, dense @ x + other @ x, atol=1e-12)
    np.testing.assert_allclose((operator + operator).diagonal(), 2 * np.diag(dense), atol=1e-12)
    np.testing.assert_allclose(sum([operator, operator]) @ x, 2 * dense @ x, atol=1e-12)
    with pytest.raises(ValueError):
        operator + sparse.eye(n + 1, format="csr")


def test_solvers_take_an_operator():
    rng, transforms, terms = _problem(2)
    operator, grad, _ = normal_operator_all(terms, transforms)
    damped = operator + sparse.diags(np.full(operator.shape[0], 1e-3), format="csr")
    expected = np.linalg.solve(damped.tocsr().toarray(), grad)
    np.testing.assert_allclose(solve_spd(damped, grad), expected, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(factor_spd(damped)(grad), expected, rtol=1e-8, atol=1e-10)


def test_lm_steps_on_a_reused_factor_match_the_assembled_ones():
    """Five Gauss-Newton steps with the data term kept factored (CG on a reused factor) against the same steps on
    the assembled matrix: the same energies to CG's tolerance, and the factor is built from the operator."""
    _, start, terms = _problem(3)
    runs = {}
    for name, assemble in (("assembled", normal_equations_all), ("operator", normal_operator_all)):
        transforms, state, solver = start.copy(), LMState(), ReusedFactor(tolerance=1e-10, max_iterations=200)
        energies = []
        for _ in range(5):
            transforms, _, energy = lm_step(terms, transforms, state, solve=solver, assemble=assemble)
            energies.append(energy)
        runs[name] = (energies, transforms, solver.counts)
    (e_a, t_a, c_a), (e_o, t_o, c_o) = runs["assembled"], runs["operator"]
    np.testing.assert_allclose(e_o, e_a, rtol=1e-8)
    np.testing.assert_allclose(t_o.translations, t_a.translations, atol=1e-8)
    assert e_o[-1] < 0.8 * e_o[0]      # the steps do work: measured 140.7 -> 93.4
    assert c_o["factorizations"] == c_a["factorizations"] >= 1 and c_o["cg_iterations"] > 0


def test_diagonal_with_a_node_listed_twice():
    """A point may list one node twice (its two blocks then share columns): the operator's diagonal is still the
    assembled one (with the cross terms of the two blocks), and both are JᵀJ of the stacked rows."""
    rng, transforms, terms = _problem(4)
    data = terms[0]
    nodes = data.point_nodes.copy()
    nodes[::3, 1] = nodes[::3, 0]
    twice = PointPairTerm(data.points, nodes, data.point_weights, data.pair_point, data.targets, data.normals,
                          data.plane_weight, data.point_weight, data.num_nodes)
    hess, _, _ = twice.normal_equations(transforms)
    operator, _, _ = twice.normal_operator(transforms)
    np.testing.assert_allclose(operator.diagonal(), hess.diagonal(), rtol=1e-12, atol=1e-14)
    _, jac = twice.linearize(transforms)
    np.testing.assert_allclose(hess.toarray(), (jac.T @ jac).toarray(), rtol=1e-12, atol=1e-12)


def _with_explicit_zero(matrix):
    out = matrix.copy()
    out.data[1] = 0.0
    return out


def _unsorted(matrix):
    out = matrix.copy()
    for i in range(out.shape[0]):                             # each row's entries reversed
        lo, hi = out.indptr[i], out.indptr[i + 1]
        out.indices[lo:hi] = out.indices[lo:hi][::-1].copy()
        out.data[lo:hi] = out.data[lo:hi][::-1].copy()
    out.has_sorted_indices = False
    return out


@pytest.mark.parametrize("kind", ["sorted", "unsorted", "explicit zero", "no diagonal", "zero values"])
def test_damping_is_the_sparse_sum_bit_for_bit(kind):
    """Damping(matrix)(values) is matrix + sparse.diags(values): the same pattern, order and values."""
    rng, transforms, terms = _problem(3)
    hess, _, _ = normal_equations_all(terms, transforms)
    hess = hess.sorted_indices()
    values = rng.random(hess.shape[0])
    if kind == "unsorted":
        hess = _unsorted(hess)
    elif kind == "explicit zero":
        hess = _with_explicit_zero(hess)
    elif kind == "no diagonal":
        hess = sparse.csr_matrix(hess - sparse.diags(hess.diagonal()))
    elif kind == "zero values":
        values[::3] = 0.0
    before = hess.data.copy()
    damping = Damping(hess)
    assert (damping.positions is not None) == (kind in ("sorted", "zero values"))
    for scale in (1e-3, 1.0):
        got = damping(scale * values)
        expected = hess + sparse.diags(scale * values, format="csr")
        np.testing.assert_array_equal(got.indptr, expected.indptr)
        np.testing.assert_array_equal(got.indices, expected.indices)
        np.testing.assert_array_equal(got.data, expected.data)
    np.testing.assert_array_equal(hess.data, before)            # the matrix itself is left as it was
