"""Every energy's analytic Jacobian against central finite differences, and its normal equations against JᵀJ."""
import numpy as np
import pytest
from scipy.linalg import expm

from solver.affine import AffineNodeTransforms, cofactor
from solver.deformation import NodeTransforms, rodrigues, skew
from solver.energies import AffineConsistencyTerm, ArapTerm, LaplacianTerm, OrthogonalityTerm, PointPairTerm
from solver.energies.arap import arap_edge_mismatch
from solver.robust import arap_edge_weights

from .fd import check_term


def _random_state(seed=0, m=9, p=50, k=4):
    rng = np.random.default_rng(seed)
    nodes = rng.normal(size=(m, 3))
    transforms = NodeTransforms(nodes, rodrigues(rng.normal(size=(m, 3)) * 0.7), rng.normal(size=(m, 3)) * 0.2)
    points = rng.normal(size=(p, 3))
    point_nodes = np.stack([rng.choice(m, k, replace=False) for _ in range(p)])
    weights = rng.random((p, k))
    weights /= weights.sum(1, keepdims=True)
    return rng, transforms, points, point_nodes, weights


def _check(term, transforms, rng, m):
    check_term(term, transforms, rng, transforms.dof * m)


@pytest.mark.parametrize("seed", [0, 1])
def test_point_pair_term_jacobian(seed, state=None):
    """PointPairTerm against finite differences on rotation nodes (and, with state=_affine_state, affine ones)."""
    rng, transforms, points, point_nodes, weights = (state or _random_state)(seed)
    pairs = 80
    pair_point = rng.integers(0, len(points), pairs)
    normals = rng.normal(size=(pairs, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    term = PointPairTerm(points, point_nodes, weights, pair_point, rng.normal(size=(pairs, 3)), normals,
                         rng.random(pairs), rng.random(pairs), len(transforms.nodes))
    _check(term, transforms, rng, len(transforms.nodes))


def test_point_to_plane_only_and_point_to_point_only():
    rng, transforms, points, point_nodes, weights = _random_state(2)
    pairs = len(points)
    normals = rng.normal(size=(pairs, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    targets = rng.normal(size=(pairs, 3))
    for alpha, beta in [(np.ones(pairs), np.zeros(pairs)), (np.zeros(pairs), np.ones(pairs))]:
        term = PointPairTerm(points, point_nodes, weights, np.arange(pairs), targets, normals, alpha, beta,
                             len(transforms.nodes))
        _check(term, transforms, rng, len(transforms.nodes))


def test_arap_jacobian():
    rng, transforms, *_ = _random_state(3)
    m = len(transforms.nodes)
    pairs = np.array([(i, j) for i in range(m) for j in range(m) if i != j and rng.random() < 0.4])
    term = ArapTerm(pairs, weight=3.0, spacing=0.5, num_nodes=m)
    _check(term, transforms, rng, m)


def test_weighted_arap_jacobian_and_edge_weights():
    """Robust ARAP: per-edge weights w scale each edge's squared residual; the Cauchy IRLS weights
    1/(1 + (d/σ)²) of the edge mismatches d are scaled to mean 1."""
    rng, transforms, *_ = _random_state(3)
    m = len(transforms.nodes)
    pairs = np.array([(i, j) for i in range(m) for j in range(m) if i != j and rng.random() < 0.4])
    mismatch = arap_edge_mismatch(pairs, transforms)
    plain = ArapTerm(pairs, weight=3.0, spacing=0.5, num_nodes=m)
    np.testing.assert_allclose(np.linalg.norm(plain.residuals(transforms).reshape(-1, 3), axis=1),
                               plain.scale * mismatch, rtol=1e-12)
    weights = arap_edge_weights(mismatch, strain=0.3, node_spacing=0.5)
    expected = 1.0 / (1.0 + (mismatch / 0.15) ** 2)
    np.testing.assert_allclose(weights, expected / expected.mean(), rtol=1e-12)
    term = ArapTerm(pairs, weight=3.0, spacing=0.5, num_nodes=m, edge_weights=weights)
    np.testing.assert_allclose(term.residuals(transforms).reshape(-1, 3),
                               plain.residuals(transforms).reshape(-1, 3) * np.sqrt(weights)[:, None], rtol=1e-12)
    _check(term, transforms, rng, m)


def test_rotation_update_is_exact_and_orthonormal():
    rng = np.random.default_rng(4)
    omega = rng.normal(size=(20, 3))
    rot = rodrigues(omega)
    for w, r in zip(omega, rot):
        np.testing.assert_allclose(r, expm(skew(w)), atol=1e-12)
    transforms = NodeTransforms.identity(rng.normal(size=(20, 3)))
    for _ in range(50):
        transforms = transforms.updated(rng.normal(size=120) * 0.3)
    gram = np.einsum("mji,mjk->mik", transforms.rotations, transforms.rotations)
    np.testing.assert_allclose(gram, np.broadcast_to(np.eye(3), gram.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(transforms.rotations), 1.0, atol=1e-12)


def test_identity_transforms_leave_points_in_place():
    rng, _, points, point_nodes, weights = _random_state(5)
    transforms = NodeTransforms.identity(rng.normal(size=(9, 3)))
    np.testing.assert_allclose(transforms.apply(points, point_nodes, weights), points, atol=1e-12)


def test_resampled_transforms_reproduce_a_rigid_motion():
    rng, _, points, point_nodes, weights = _random_state(6)
    rot = rodrigues(np.array([[0.3, -0.2, 0.5]]))[0]
    nodes = rng.normal(size=(9, 3))
    transforms = NodeTransforms(nodes, np.tile(rot, (9, 1, 1)), nodes @ rot.T - nodes + [0.1, 0.2, 0.3])
    fine = transforms.resampled(points, point_nodes, weights)
    np.testing.assert_allclose(fine.rotations, np.broadcast_to(rot, fine.rotations.shape), atol=1e-10)
    np.testing.assert_allclose(fine.translations + points, points @ rot.T + [0.1, 0.2, 0.3], atol=1e-10)


def _affine_state(seed=7, m=9, p=50, k=4):
    rng, rigid, points, point_nodes, weights = _random_state(seed, m, p, k)
    matrices = rigid.rotations + 0.3 * rng.normal(size=(m, 3, 3))
    return rng, AffineNodeTransforms(rigid.nodes, matrices, rigid.translations), points, point_nodes, weights


def _edges(rng, m):
    return np.array([(i, j) for i in range(m) for j in range(m) if i != j and rng.random() < 0.4])


@pytest.mark.parametrize("seed", [7, 8])
def test_point_pair_term_jacobian_on_affine_nodes(seed):
    test_point_pair_term_jacobian(seed, state=_affine_state)


def test_affine_consistency_jacobian():
    rng, transforms, *_ = _affine_state(9)
    m = len(transforms.nodes)
    _check(AffineConsistencyTerm(_edges(rng, m), weight=3.0, spacing=0.5, num_nodes=m), transforms, rng, m)


def test_affine_consistency_keeps_its_constant_parts_per_edges_nodes_and_weight():
    """A new term on the same edges, nodes and weight (the next step of a stage) reuses JᵀJ; other nodes or another
    weight get their own, each equal to JᵀJ of its Jacobian."""
    rng, transforms, *_ = _affine_state(11)
    m = len(transforms.nodes)
    edges = _edges(rng, m)
    first = AffineConsistencyTerm(edges, 3.0, 0.5, m).normal_equations(transforms)
    again = AffineConsistencyTerm(edges, 3.0, 0.5, m).normal_equations(transforms)
    assert again[0] is first[0]
    np.testing.assert_array_equal(again[1], first[1])
    moved = AffineNodeTransforms(transforms.nodes + 0.1, transforms.matrices, transforms.translations)
    for term, state in ((AffineConsistencyTerm(edges, 3.0, 0.5, m), moved),
                        (AffineConsistencyTerm(edges, 2.0, 0.5, m), transforms)):
        hess, grad, energy = term.normal_equations(state)
        assert hess is not first[0]
        r, jac = term.linearize(state)
        np.testing.assert_allclose(hess.toarray(), (jac.T @ jac).toarray(), atol=1e-12)
        np.testing.assert_allclose(grad, jac.T @ r, atol=1e-12)


def test_orthogonality_jacobian():
    rng, transforms, *_ = _affine_state(10)
    m = len(transforms.nodes)
    _check(OrthogonalityTerm(weight=2.0, rigidity=0.5, num_nodes=m), transforms, rng, m)


@pytest.mark.parametrize("affine", [False, True])
def test_laplacian_jacobian(affine):
    rng, transforms, *_ = _affine_state(11) if affine else _random_state(11)
    m = len(transforms.nodes)
    term = LaplacianTerm(_edges(rng, m), weight=2.0, spacing=0.3, num_nodes=m, dof=transforms.dof)
    _check(term, transforms, rng, m)


def test_affine_regularizers_vanish_on_a_global_affine_map():
    """Consistency and the Laplacian are zero for f(x) = Ax + b; orthogonality only when A is a rotation."""
    rng = np.random.default_rng(12)
    m = 30
    nodes = rng.normal(size=(m, 3))
    edges = _edges(rng, m)
    a = np.diag([1.3, 0.8, 1.1]) @ rodrigues(np.array([[0.2, 0.4, -0.1]]))[0]
    shift = np.array([0.3, -0.2, 0.5])
    # on an irregular graph the umbrella Laplacian is exactly zero for a constant displacement
    tr = NodeTransforms(nodes, np.tile(np.eye(3), (m, 1, 1)), np.tile(shift, (m, 1)))
    assert np.abs(LaplacianTerm(edges, 1.0, 0.1, m, 6).residuals(tr)).max() < 1e-12
    affine = AffineNodeTransforms(nodes, np.tile(a, (m, 1, 1)), nodes @ a.T + shift - nodes)
    assert np.abs(AffineConsistencyTerm(edges, 1.0, 0.1, m).residuals(affine)).max() < 1e-12
    assert np.abs(OrthogonalityTerm(1.0, 1.0, m).residuals(affine)).max() > 1e-3
    rot = rodrigues(np.array([[0.2, 0.4, -0.1]]))[0]
    rigid = AffineNodeTransforms(nodes, np.tile(rot, (m, 1, 1)), nodes @ rot.T + shift - nodes)
    assert np.abs(OrthogonalityTerm(1.0, 1.0, m).residuals(rigid)).max() < 1e-12


def test_affine_transforms_move_points_and_normals():
    rng, transforms, points, point_nodes, weights = _affine_state(13)
    a = np.array([[1.2, 0.1, 0.0], [0.0, 0.9, 0.2], [0.1, 0.0, 1.1]])
    nodes = transforms.nodes
    aff = AffineNodeTransforms(nodes, np.tile(a, (len(nodes), 1, 1)), nodes @ a.T - nodes + [0.1, 0.2, 0.3])
    np.testing.assert_allclose(aff.apply(points, point_nodes, weights), points @ a.T + [0.1, 0.2, 0.3], atol=1e-12)
    normals = rng.normal(size=points.shape)
    expected = normals @ np.linalg.inv(a)          # A⁻ᵀ n, as rows
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(aff.rotate_normals(normals, point_nodes, weights), expected, atol=1e-12)
    np.testing.assert_allclose(cofactor(a), np.linalg.det(a) * np.linalg.inv(a).T, atol=1e-12)
    fine = aff.resampled(points, point_nodes, weights)
    np.testing.assert_allclose(fine.translations + points, points @ a.T + [0.1, 0.2, 0.3], atol=1e-12)


def test_point_pair_term_keeps_the_points_of_weighted_pairs_in_order():
    """source_index: the points with a pair of non-zero weight, increasing; pair_point: each kept pair's row in
    them (np.unique's values and inverse)."""
    rng, transforms, points, point_nodes, weights = _random_state(12)
    pairs = 300
    pair_point = rng.integers(0, len(points), pairs)
    alpha, beta = rng.random(pairs), rng.random(pairs)
    alpha[::3] = 0.0
    beta[::3] = 0.0
    term = PointPairTerm(points, point_nodes, weights, pair_point, rng.normal(size=(pairs, 3)),
                         rng.normal(size=(pairs, 3)), alpha, beta, len(transforms.nodes))
    used, inverse = np.unique(pair_point[(alpha > 0) | (beta > 0)], return_inverse=True)
    np.testing.assert_array_equal(term.source_index, used)
    np.testing.assert_array_equal(term.pair_point, inverse.reshape(-1))
    np.testing.assert_array_equal(term.points, points[used])
