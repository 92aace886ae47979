"""The compiled kernels (solver.kernels) against straightforward numpy references, over a grid of sizes and the
edge cases: zero weights, a single node, one blend node per point (K = 1), a node listed twice by a point; both
node kinds (6 and 12 unknowns); farthest-point sampling against the numpy loop, bit for bit."""
import numpy as np
import pytest
from scipy import sparse

from solver.affine import cofactor
from solver.deformation import rodrigues
from solver.kernels import blend, blocks, sampling
from solver.kernels.pairs import pair_metrics

RTOL = 1e-12

SIZES = [  # (points N, nodes M, blend nodes K)
    (1, 1, 1), (7, 1, 1), (5, 3, 1), (40, 6, 2), (200, 12, 4), (1000, 60, 4), (300, 25, 8)]


def _state(seed, n, m, k, zero_weights=False, repeated=False):
    rng = np.random.default_rng(seed)
    nodes = rng.normal(size=(m, 3))
    rotations = rodrigues(rng.normal(size=(m, 3)))
    translations = rng.normal(size=(m, 3))
    points = rng.normal(size=(n, 3))
    point_nodes = rng.integers(0, m, (n, k))
    weights = rng.random((n, k))
    if zero_weights:
        weights[rng.random((n, k)) < 0.3] = 0.0
        weights[::5] = 0.0                                   # points without any weight
    if repeated and k > 1:
        point_nodes[::3, 1] = point_nodes[::3, 0]
    return rng, rotations, translations, nodes, points, point_nodes, weights


def _close(actual, expected):
    scale = max(1.0, float(np.abs(expected).max(initial=0.0)))
    np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=RTOL * scale)


# -- references --------------------------------------------------------------------------------------------------
def _deform_reference(rotations, translations, nodes, points, point_nodes, weights):
    arms = np.einsum("nkij,nkj->nki", rotations[point_nodes], points[:, None, :] - nodes[point_nodes])
    moved = arms + nodes[point_nodes] + translations[point_nodes]
    return arms, np.einsum("nk,nki->ni", weights, moved)


def _normals_reference(rotations, normals, point_nodes, weights):
    out = np.einsum("nij,nj->ni", np.einsum("nk,nkij->nij", weights, rotations[point_nodes]), normals)
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, length, out=np.zeros_like(out), where=length > 0)


def _metrics_reference(moved, pair_point, targets, normals, alpha, beta):
    u = len(moved)
    q, qr, energy = np.zeros((u, 3, 3)), np.zeros((u, 3)), 0.0
    for p, i in enumerate(pair_point):
        metric = alpha[p] * np.outer(normals[p], normals[p]) + beta[p] * np.eye(3)
        diff = moved[i] - targets[p]
        q[i] += metric
        qr[i] += metric @ diff
        energy += diff @ metric @ diff
    return q, qr, energy


def _dense_jacobian(local, point_nodes, m):
    """B (3U, D M) dense, by loops."""
    u, k, _, dof = local.shape
    b = np.zeros((3 * u, dof * m))
    for i in range(u):
        for a in range(k):
            b[3 * i:3 * i + 3, dof * point_nodes[i, a]:dof * point_nodes[i, a] + dof] += local[i, a]
    return b


def _rotation_blocks_reference(arms, weights):
    """w [-[a]×  I] (U, K, 3, 6)."""
    skew = np.zeros(arms.shape + (3,))
    x, y, z = arms[..., 0], arms[..., 1], arms[..., 2]
    skew[..., 0, 1], skew[..., 0, 2], skew[..., 1, 0] = -z, y, z
    skew[..., 1, 2], skew[..., 2, 0], skew[..., 2, 1] = -x, -y, x
    eye = np.broadcast_to(np.eye(3), skew.shape)
    return weights[..., None, None] * np.concatenate([-skew, eye], axis=-1)


def _affine_blocks_reference(offsets, weights):
    """w [I ⊗ oᵀ  I] (U, K, 3, 12): the derivative of A o + t by (vec A row-major, t)."""
    u, k = weights.shape
    out = np.zeros((u, k, 3, 12))
    for i in range(u):
        for b in range(k):
            out[i, b] = weights[i, b] * np.hstack([np.kron(np.eye(3), offsets[i, b][None, :]), np.eye(3)])
    return out


# -- blends -------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n, m, k", SIZES)
@pytest.mark.parametrize("zero_weights", [False, True])
def test_blends_match_the_einsum_reference(n, m, k, zero_weights):
    rng, rotations, translations, nodes, points, point_nodes, weights = _state(n * m + k, n, m, k, zero_weights)
    arms, moved = blend.deform(rotations, translations, nodes, points, point_nodes, weights)
    arms_ref, moved_ref = _deform_reference(rotations, translations, nodes, points, point_nodes, weights)
    _close(arms, arms_ref)
    _close(moved, moved_ref)
    np.testing.assert_array_equal(blend.apply(rotations, translations, nodes, points, point_nodes, weights), moved)
    normals = rng.normal(size=(n, 3))
    _close(blend.rotate_normals(rotations, normals, point_nodes, weights),
           _normals_reference(rotations, normals, point_nodes, weights))


@pytest.mark.parametrize("n, m, k", SIZES)
@pytest.mark.parametrize("zero_weights", [False, True])
def test_affine_blends_match_the_einsum_reference(n, m, k, zero_weights):
    """Affine nodes (any matrices): the same blend, normals by the cofactor of the blended matrix."""
    rng, _, translations, nodes, points, point_nodes, weights = _state(n * m + k + 1, n, m, k, zero_weights)
    matrices = np.eye(3) + 0.4 * rng.normal(size=(m, 3, 3))
    arms, moved = blend.deform(matrices, translations, nodes, points, point_nodes, weights, affine=True)
    arms_ref, moved_ref = _deform_reference(matrices, translations, nodes, points, point_nodes, weights)
    _close(arms, arms_ref)
    _close(moved, moved_ref)
    np.testing.assert_array_equal(blend.apply(matrices, translations, nodes, points, point_nodes, weights, True), moved)
    normals = rng.normal(size=(n, 3))
    normals[::4] = 0.0
    blended = np.einsum("nk,nkij->nij", weights, matrices[point_nodes])
    expected = np.einsum("nij,nj->ni", cofactor(blended), normals)
    length = np.linalg.norm(expected, axis=1, keepdims=True)
    expected = np.divide(expected, length, out=np.zeros_like(expected), where=length > 0)
    _close(blend.cofactor_normals(matrices, normals, point_nodes, weights), expected)


def test_blends_take_any_layout_and_index_type():
    """Read-only, strided and int32 inputs give the results of contiguous float64 / int64 ones."""
    _, rotations, translations, nodes, points, point_nodes, weights = _state(1, 50, 8, 4)
    expected = blend.deform(rotations, translations, nodes, points, point_nodes, weights)
    rotations.flags.writeable = False
    wide = np.repeat(points, 2, axis=0)[::2]
    got = blend.deform(rotations, translations, nodes, wide, point_nodes.astype(np.int32), weights)
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)
    assert blend.rotate_normals(rotations, np.zeros((3, 3)), point_nodes[:3], weights[:3]).tolist() == [[0.0] * 3] * 3


# -- pair metrics -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("u, pairs", [(1, 1), (1, 5), (10, 3), (50, 120), (400, 900)])
def test_pair_metrics_match_the_reference(u, pairs):
    rng = np.random.default_rng(u + pairs)
    moved = rng.normal(size=(u, 3))
    pair_point = rng.integers(0, u, pairs)
    targets = rng.normal(size=(pairs, 3))
    normals = rng.normal(size=(pairs, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    alpha, beta = rng.random(pairs), rng.random(pairs)
    alpha[::4] = 0.0
    beta[1::3] = 0.0
    q, qr, energy = pair_metrics(moved, pair_point, targets, normals, alpha, beta)
    q_ref, qr_ref, energy_ref = _metrics_reference(moved, pair_point, targets, normals, alpha, beta)
    _close(q, q_ref)
    _close(qr, qr_ref)
    assert energy == pytest.approx(energy_ref, rel=RTOL)


# -- Bᵀ Q B and friends ---------------------------------------------------------------------------------------
def _symmetric_metrics(rng, u):
    a = rng.normal(size=(u, 3, 3))
    return a @ a.transpose(0, 2, 1)


@pytest.mark.parametrize("n, m, k", SIZES)
@pytest.mark.parametrize("case", ["plain", "zero_weights", "repeated"])
@pytest.mark.parametrize("dof", [6, 12])
def test_normal_equations_match_the_dense_products(n, m, k, case, dof):
    """Bᵀ Q B, Bᵀ Q r, (Bᵀ Q B) x and the diagonal from the blocks' zeros against the dense local blocks, for
    rotation nodes (the arms of a deformation) and affine nodes (rest offsets)."""
    rng, rotations, translations, nodes, points, point_nodes, weights = _state(
        n + 7 * m + k + dof, n, m, k, zero_weights=case == "zero_weights", repeated=case == "repeated")
    if dof == 6:
        vectors, _ = blend.deform(rotations, translations, nodes, points, point_nodes, weights)
        reference = _rotation_blocks_reference(vectors, weights)
    else:
        vectors = points[:, None, :] - nodes[point_nodes]
        reference = _affine_blocks_reference(vectors, weights)
    jac = blocks.PointJacobian(vectors, point_nodes, weights, dof)
    _close(jac.local(), reference)
    q = _symmetric_metrics(rng, n)
    qr = rng.normal(size=(n, 3))
    b = _dense_jacobian(reference, point_nodes, m)
    qb = np.zeros((3 * n, 3 * n))
    for i in range(n):
        qb[3 * i:3 * i + 3, 3 * i:3 * i + 3] = q[i]
    expected = b.T @ qb @ b

    hess = blocks.normal_matrix(jac, q, m)
    assert hess.shape == (dof * m, dof * m) and hess.has_canonical_format
    _close(hess.toarray(), expected)
    _close(blocks.gradient(jac, qr, m), b.T @ qr.ravel())
    x = rng.normal(size=dof * m)
    _close(blocks.apply_normal(jac, q, x), expected @ x)
    _close(blocks.normal_diagonal(jac, q, m), np.diag(expected))
    _close(blocks.jacobian_matrix(jac, m).toarray(), b)
    pattern = {(j, l) for j, l in zip(*hess.nonzero())}      # only node pairs that share a weighted point
    indptr, neighbours = blocks.node_pattern(point_nodes, weights, m)
    allowed = {(dof * j + r, dof * int(l) + c) for j in range(m) for l in neighbours[indptr[j]:indptr[j + 1]]
               for r in range(dof) for c in range(dof)}
    assert pattern <= allowed
    dense = hess.toarray()                                   # the blocks off the diagonal are exact transposes
    off_diagonal = (np.arange(dof * m)[:, None] // dof) != (np.arange(dof * m)[None, :] // dof)
    np.testing.assert_array_equal(dense[off_diagonal], dense.T[off_diagonal])


def test_point_jacobian_takes_six_or_twelve_unknowns():
    with pytest.raises(ValueError):
        blocks.PointJacobian(np.zeros((2, 1, 3)), np.zeros((2, 1), dtype=int), np.ones((2, 1)), 9)


@pytest.mark.parametrize("n, m, k", SIZES)
def test_node_pattern_is_the_node_pairs_of_the_weighted_blend_nodes(n, m, k):
    _, *_, point_nodes, weights = _state(3 * n + m, n, m, k, zero_weights=True, repeated=True)
    indptr, neighbours = blocks.node_pattern(point_nodes, weights, m)
    expected = set()
    for nodes_u, w_u in zip(point_nodes, weights):
        used = nodes_u[w_u != 0]
        expected.update((int(j), int(l)) for j in used for l in used)
    got = {(j, int(l)) for j in range(m) for l in neighbours[indptr[j]:indptr[j + 1]]}
    assert got == expected
    for j in range(m):
        row = neighbours[indptr[j]:indptr[j + 1]]
        assert np.all(np.diff(row) > 0)


def test_no_weight_at_all_gives_an_empty_matrix():
    _, rotations, translations, nodes, points, point_nodes, weights = _state(5, 20, 4, 3)
    weights[:] = 0.0
    arms, moved = blend.deform(rotations, translations, nodes, points, point_nodes, weights)
    np.testing.assert_array_equal(moved, 0.0)
    for dof, vectors in ((6, arms), (12, points[:, None, :] - nodes[point_nodes])):
        jac = blocks.PointJacobian(vectors, point_nodes, weights, dof)
        hess = blocks.normal_matrix(jac, np.ones((20, 3, 3)), 4)
        assert hess.nnz == 0 and hess.shape == (4 * dof, 4 * dof)
        assert sparse.issparse(hess)


# -- farthest-point sampling ----------------------------------------------------------------------------------
def _farthest_reference(points, first, limit, stop_spacing):
    chosen = [first]
    min_d = np.linalg.norm(points - points[first], axis=1)
    while len(chosen) < limit:
        nxt = int(np.argmax(min_d))
        if stop_spacing is not None and min_d[nxt] <= stop_spacing:
            break
        chosen.append(nxt)
        np.minimum(min_d, np.linalg.norm(points - points[nxt], axis=1), out=min_d)
    return np.asarray(chosen), min_d


@pytest.mark.parametrize("n", [1, 2, 7, 300, 2000])
@pytest.mark.parametrize("lattice", [False, True])
def test_farthest_points_choose_as_the_numpy_loop(n, lattice):
    """The same points in the same order (ties to the lowest index) and the same distances, bit for bit, with a
    count limit and with a spacing to stop at."""
    rng = np.random.default_rng(n)
    points = rng.normal(size=(n, 3))
    if lattice:
        points = np.round(points * 2) / 2                   # many equal distances
    first = int(rng.integers(n))
    for limit, stop in ((n, 0.3), (min(n, 40), None), (1, None), (n, None)):
        chosen, min_d = sampling.farthest_points(points, first, limit, stop)
        chosen_ref, min_d_ref = _farthest_reference(points, first, limit, stop)
        np.testing.assert_array_equal(chosen, chosen_ref)
        np.testing.assert_array_equal(min_d, min_d_ref)


# -- plane fits ----------------------------------------------------------------------------------------------------
def _plane_reference(points, idx):
    """numpy: the patch covariances' eigh and the tangent-plane angular gaps (the code the kernel replaced)."""
    nbr = points[idx]
    centered = nbr - nbr.mean(axis=1, keepdims=True)
    vals, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", centered, centered))
    offsets = nbr[:, 1:] - points[idx[:, 0]][:, None, :]
    angles = np.sort(np.arctan2(np.einsum("nki,ni->nk", offsets, vecs[:, :, 1]),
                                np.einsum("nki,ni->nk", offsets, vecs[:, :, 2])), axis=1)
    gaps = np.maximum(np.diff(angles, axis=1).max(axis=1, initial=0.0), angles[:, 0] + 2 * np.pi - angles[:, -1])
    return vals, vecs, gaps


@pytest.mark.parametrize("shape", ["sphere", "plane", "line", "blob"])
@pytest.mark.parametrize("k", [3, 7, 13])
def test_plane_fits_match_eigh_and_the_angular_gaps(shape, k):
    from scipy.spatial import cKDTree

    from solver.kernels.planes import plane_fits
    rng = np.random.default_rng(k)
    n = 500
    if shape == "sphere":
        points = rng.normal(size=(n, 3))
        points /= np.linalg.norm(points, axis=1, keepdims=True)
    elif shape == "plane":                                # an exact plane: a zero eigenvalue
        points = np.c_[rng.random((n, 2)), np.zeros(n)]
    elif shape == "line":                                 # two zero eigenvalues: only the largest vector is defined
        points = np.c_[rng.random(n), np.zeros((n, 2))]
    else:
        points = rng.normal(size=(n, 3))
    _, idx = cKDTree(points).query(points, k=k + 1)
    vals, vecs, gaps = plane_fits(points, idx)
    ref_vals, ref_vecs, ref_gaps = _plane_reference(points, idx)
    scale = ref_vals.max(axis=1, keepdims=True)
    np.testing.assert_allclose(vals, ref_vals, atol=1e-12 * scale.max())
    np.testing.assert_allclose(np.einsum("nij,nik->njk", vecs, vecs), np.broadcast_to(np.eye(3), (n, 3, 3)),
                               atol=1e-12)                # orthonormal in every case
    reconstructed = np.einsum("nij,nj,nkj->nik", vecs, vals, vecs)
    centered = points[idx] - points[idx].mean(axis=1, keepdims=True)
    np.testing.assert_allclose(reconstructed, np.einsum("nki,nkj->nij", centered, centered),
                               atol=1e-12 * scale.max())
    if shape == "line":
        return
    # where the eigenvalues are apart, each vector is eigh's up to sign, and the gaps agree
    distinct = (np.diff(ref_vals, axis=1) > 1e-6 * scale).all(axis=1)
    assert distinct.mean() > 0.9
    for j in range(3):
        cos = np.abs(np.einsum("ni,ni->n", vecs[distinct, :, j], ref_vecs[distinct, :, j]))
        np.testing.assert_allclose(cos, 1.0, atol=1e-9)
    np.testing.assert_allclose(gaps[distinct], ref_gaps[distinct], atol=1e-9)


def _window_reference(centers, points, values, areas, sigma, radius):
    """μ and g of solver.kernels.windows by the neighbour pairs of a KD-tree and per-centre sums."""
    from scipy.spatial import cKDTree
    out = np.zeros((len(centers), 2))
    for q, near in enumerate(cKDTree(points).query_ball_point(centers, radius)):
        if not near:
            continue
        arm = points[near] - centers[q]
        w = areas[near] * np.exp(-(arm ** 2).sum(axis=1) / (2 * sigma * sigma))
        mean = (w * values[near]).sum() / w.sum()
        first = ((w * (values[near] - mean))[:, None] * arm).sum(axis=0)
        out[q] = mean, np.linalg.norm(first) / (sigma * w.sum())
    return out


@pytest.mark.parametrize("count, radius", [(1, 0.5), (50, 0.05), (2000, 0.1), (2000, 0.7), (300, 5.0)])
def test_window_moments_match_the_pairwise_sums(count, radius):
    """Every centre's window, inside the samples' box, outside it and far away (no sample: zeros), at radii from
    under the spacing to wider than the whole cloud."""
    from solver.kernels.windows import window_moments
    rng = np.random.default_rng(count)
    points = rng.random((count, 3)) * [1.0, 0.6, 0.2]
    values, areas = rng.normal(size=count), rng.random(count) + 0.1
    centers = np.vstack([points[: min(count, 200)], rng.random((100, 3)) * 1.4 - 0.2, [[50.0, 50.0, 50.0]]])
    sigma = radius / 2.5
    actual = window_moments(centers, points, values, areas, sigma, radius)
    expected = _window_reference(centers, points, values, areas, sigma, radius)
    np.testing.assert_allclose(actual, expected, rtol=1e-9, atol=1e-12)
    assert np.all(actual[-1] == 0.0)
    assert window_moments(centers, points[:0], values[:0], areas[:0], sigma, radius).shape == (len(centers), 2)


@pytest.mark.parametrize("faces", [np.zeros((0, 3), dtype=np.int64), np.array([[0, 1, 2], [2, 1, 3], [3, 3, 0]]),
                                   np.random.default_rng(3).integers(0, 50, (400, 3))])
def test_vertex_faces_match_a_stable_sort_of_the_corners(faces):
    """Each vertex's faces in increasing order, a face listed twice where it repeats the vertex, -1 padding; an
    index out of range is an error, not a write past the table."""
    from solver.kernels.tables import vertex_faces
    n = 60
    corners = faces.ravel()
    order = np.argsort(corners, kind="stable")
    counts = np.bincount(corners, minlength=n)
    expected = np.full((n, max(int(counts.max(initial=0)), 1)), -1, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    face_ids = np.repeat(np.arange(len(faces)), 3)[order]
    expected[corners[order], np.arange(len(corners)) - starts[corners[order]]] = face_ids
    np.testing.assert_array_equal(vertex_faces(n, faces), expected)
    with pytest.raises(ValueError, match="face indices"):
        vertex_faces(3, np.array([[0, 1, 3]]))


def test_window_moments_over_a_huge_extent_widen_the_cells_instead_of_overflowing():
    """Two clusters 1e17 window radii apart: the cell keys would wrap an int64; each cluster's windows are its own."""
    from solver.kernels.windows import window_moments
    rng = np.random.default_rng(1)
    near, far = rng.random((200, 3)) * 0.1, rng.random((200, 3)) * 0.1 + 1e16
    points = np.vstack([near, far])
    values, areas = rng.normal(size=400), rng.random(400) + 0.1
    actual = window_moments(near[:20], points, values, areas, 0.02, 0.05)
    expected = _window_reference(near[:20], near, values[:200], areas[:200], 0.02, 0.05)
    np.testing.assert_allclose(actual, expected, rtol=1e-9, atol=1e-12)


def _mesh_like_graph(seed, n, pieces):
    """A symmetric k-NN length graph on random points (n,) in `pieces` far-apart clusters, with repeated lengths."""
    rng = np.random.default_rng(seed)
    points = rng.random((n, 3)) + 10.0 * rng.integers(0, pieces, n)[:, None]
    points[::7] = np.round(points[::7], 1)                       # lattice-like ties among the lengths
    k = min(6, n - 1)
    dist = np.linalg.norm(points[:, None] - points[None], axis=2)
    nearest = np.argsort(dist, axis=1)[:, 1:k + 1]
    rows = np.repeat(np.arange(n), k)
    g = sparse.coo_matrix((dist[rows, nearest.ravel()] + 1e-12, (rows, nearest.ravel())), shape=(n, n)).tocsr()
    return g.maximum(g.T).tocsr()


@pytest.mark.parametrize("n, pieces, sources, threads", [
    (1, 1, [0], 1), (30, 1, [0, 5, 5], 1), (400, 1, list(range(0, 400, 13)), 2), (300, 3, [0, 1, 299], 3),
    (500, 2, list(range(0, 500, 17)), 2)])
def test_graph_distances_are_scipys_dijkstra_bit_for_bit(n, pieces, sources, threads, monkeypatch):
    """Every source's distances equal csgraph.dijkstra's to the last bit, unreachable nodes inf, a source listed
    twice twice; on one thread and split over threads (the split forced at any size)."""
    from scipy.sparse import csgraph

    from solver.kernels import paths
    graph = _mesh_like_graph(n, n, pieces)
    expected = csgraph.dijkstra(graph, directed=False, indices=np.asarray(sources))
    np.testing.assert_array_equal(paths.graph_distances(graph, np.asarray(sources), threads=1), expected)
    monkeypatch.setattr(paths, "PARALLEL_MIN_WORK", 0)
    np.testing.assert_array_equal(paths.graph_distances(graph, np.asarray(sources), threads=threads), expected)
    if pieces > 1:
        assert np.isinf(expected).any()


def test_graph_distances_refuse_bad_sources_lengths_and_graphs():
    """Out-of-range sources, negative lengths, a non-square graph and a graph stored one way only (scipy's
    undirected reading would take either direction; the kernel reads rows) are refused."""
    from solver.kernels.paths import graph_distances
    graph = _mesh_like_graph(0, 20, 1)
    assert graph_distances(graph, np.zeros(0, dtype=np.int64)).shape == (0, 20)
    with pytest.raises(ValueError, match="out of range"):
        graph_distances(graph, np.array([20]))
    with pytest.raises(ValueError, match="non-negative"):
        graph_distances(-graph, np.array([0]))
    with pytest.raises(ValueError, match="square"):
        graph_distances(sparse.csr_matrix(([1.0], ([0], [4000])), shape=(2, 5000)), np.array([0]))
    with pytest.raises(ValueError, match="symmetric"):
        graph_distances(sparse.triu(graph, format="csr"), np.array([0]))
    end = graph.indptr[1]                                 # row 0's first edge stored once more, at its end
    twice = sparse.csr_matrix((np.r_[graph.data[:end], 1.0, graph.data[end:]],
                               np.r_[graph.indices[:end], graph.indices[0], graph.indices[end:]],
                               np.r_[0, graph.indptr[1:] + 1]), shape=graph.shape)
    with pytest.raises(ValueError, match="duplicate"):
        graph_distances(twice, np.array([0]))
    unsorted = graph.copy()
    unsorted.indices[:2], unsorted.data[:2] = unsorted.indices[1::-1].copy(), unsorted.data[1::-1].copy()
    unsorted.has_sorted_indices = False
    np.testing.assert_array_equal(graph_distances(unsorted, np.array([0, 3])), graph_distances(graph, np.array([0, 3])))


def test_geodesic_distances_keep_to_the_thread_budget(monkeypatch):
    """Within thread_budget(1) the distances are computed in the calling thread, the pool untouched; with a budget
    of 2 the sources are split (the same distances)."""
    from solver import threads
    from solver.geodesic_match import GeodesicSide
    from solver.kernels import paths
    graph = _mesh_like_graph(5, 300, 1)
    side = GeodesicSide(np.zeros((300, 3)), np.arange(300), graph)
    sources = np.arange(0, 300, 10)
    monkeypatch.setattr(paths, "PARALLEL_MIN_WORK", 0)
    with threads.thread_budget(2):
        split = side.distances(sources)

    def refuse(count):
        raise AssertionError("the pool was used within a budget of one thread")
    monkeypatch.setattr(paths, "shared_pool", refuse)
    with threads.thread_budget(1):
        alone = side.distances(sources)
    np.testing.assert_array_equal(alone, split)


@pytest.mark.parametrize("n, edges", [(1, 0), (2, 1), (50, 300), (3000, 18000)])
def test_edge_dots_are_the_gathered_einsum_bit_for_bit(n, edges):
    from solver.kernels.planes import edge_dots
    rng = np.random.default_rng(n)
    vectors = rng.normal(size=(n, 3))
    rows, cols = rng.integers(0, n, edges), rng.integers(0, n, edges)
    expected = np.einsum("ij,ij->i", vectors[rows], vectors[cols])
    np.testing.assert_array_equal(edge_dots(vectors, rows, cols), expected)
    with pytest.raises(ValueError, match="out of range"):
        edge_dots(vectors, np.array([n]), np.array([0]))


@pytest.mark.parametrize("threads", [2, 3])
def test_plane_fits_split_over_threads_are_the_same_bit_for_bit(threads, monkeypatch):
    from scipy.spatial import cKDTree

    from solver.kernels import planes
    rng = np.random.default_rng(threads)
    points = rng.normal(size=(1001, 3))
    _, idx = cKDTree(points).query(points, k=9)
    expected = planes.plane_fits(points, idx)
    monkeypatch.setattr(planes, "PARALLEL_MIN_ROWS", 100)
    for actual, wanted in zip(planes.plane_fits(points, idx, threads=threads), expected):
        np.testing.assert_array_equal(actual, wanted)


def _histogram_reference(points, neighbors, bins):
    """The descriptors' block as numpy computed it (eigh normals, gathered features, bincount histograms)."""
    k = neighbors.shape[1]
    offset = points[neighbors] - points[:, None, :]
    spread = offset - offset.mean(axis=1, keepdims=True)
    normals = np.linalg.eigh(np.einsum("pki,pkj->pij", spread, spread))[1][:, :, 0]
    direction = offset / np.maximum(np.linalg.norm(offset, axis=2, keepdims=True), 1e-12)
    n_p, n_q = normals[:, None, :], normals[neighbors]
    features = np.stack([np.abs(np.sum(n_p * direction, axis=2)), np.abs(np.sum(n_q * direction, axis=2)),
                         np.abs(np.sum(n_p * n_q, axis=2))], axis=2)
    slots = np.minimum((features * bins).astype(np.int64), bins - 1) + bins * np.arange(3)
    rows = np.repeat(np.arange(len(points)), k * 3)
    simple = np.bincount(rows * 3 * bins + slots.ravel(), minlength=len(points) * 3 * bins)
    simple = simple.reshape(len(points), 3 * bins) / k
    return 0.5 * (simple + simple[neighbors].mean(axis=1))


@pytest.mark.parametrize("shape, k", [("blob", 5), ("blob", 24), ("sphere", 24), ("sphere", 96), ("plane", 12)])
def test_histogram_blocks_match_the_numpy_reference(shape, k):
    """The compiled descriptor block against the numpy one it replaced: the same histograms (Jacobi normals instead
    of eigh's could change a bin only within rounding of a bin edge); each feature's histogram sums to 1; bad
    inputs are refused."""
    from scipy.spatial import cKDTree

    from solver.kernels.descriptors import histogram_block
    rng = np.random.default_rng(k)
    points = rng.normal(size=(600, 3))
    if shape == "sphere":
        points /= np.linalg.norm(points, axis=1, keepdims=True)
    elif shape == "plane":
        points[:, 2] = 0.1 * np.sin(3 * points[:, 0])
    _, idx = cKDTree(points).query(points, k=k + 1)
    actual = histogram_block(points, idx[:, 1:], 8)
    expected = _histogram_reference(points, idx[:, 1:], 8)
    np.testing.assert_array_equal(actual, expected)
    np.testing.assert_allclose(actual.reshape(-1, 3, 8).sum(axis=2), 1.0, rtol=1e-12)
    with pytest.raises(ValueError, match="out of range"):
        histogram_block(points, np.full((600, 2), 600), 8)
    with pytest.raises(ValueError, match="finite"):
        histogram_block(np.where(np.arange(600)[:, None] == 7, np.nan, points), idx[:, 1:], 8)
    with pytest.raises(ValueError, match="bins"):
        histogram_block(points, idx[:, 1:], 0)


def test_histogram_blocks_of_collinear_neighbourhoods_are_still_histograms():
    """On a line every normal across it is a smallest eigenvector: Jacobi's and eigh's may differ there, so only the
    histograms' form is checked."""
    from solver.kernels.descriptors import histogram_block
    points = np.c_[np.linspace(0, 1, 200), np.zeros((200, 2))]
    idx = np.array([[(i + d) % 200 for d in range(1, 9)] for i in range(200)])
    actual = histogram_block(points, idx, 8)
    assert np.isfinite(actual).all()
    np.testing.assert_allclose(actual.reshape(-1, 3, 8).sum(axis=2), 1.0, rtol=1e-12)
