"""Rigid fits, normals, boundaries, closest points and the deformation graph, each against ground truth."""
import numpy as np
import trimesh

from solver.deformation import rodrigues
from solver.geometry import Surface
from solver.graph import build_graph
from solver.normals import mesh_boundary_vertices, point_cloud_normals
from solver.rigid import horn_rigid
from solver.target import closest_points_on_triangles, prepare_target


def test_horn_recovers_a_known_rigid_motion():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 3))
    rot = rodrigues(np.array([[0.4, -1.1, 2.0]]))[0]
    t = np.array([1.0, -2.0, 0.5])
    r_est, t_est = horn_rigid(p, p @ rot.T + t)
    np.testing.assert_allclose(r_est, rot, atol=1e-10)
    np.testing.assert_allclose(t_est, t, atol=1e-10)
    # weights: a wild outlier with zero weight changes nothing
    q = p @ rot.T + t
    q[0] += 100
    w = np.ones(100)
    w[0] = 0
    r_est, t_est = horn_rigid(p, q, w)
    np.testing.assert_allclose(r_est, rot, atol=1e-10)


def test_point_cloud_normals_on_a_sphere_point_outward():
    pts = trimesh.creation.icosphere(4).vertices
    normals, boundary, _ = point_cloud_normals(pts, k=12)
    cos = np.einsum("ij,ij->i", normals, pts / np.linalg.norm(pts, axis=1, keepdims=True))
    assert cos.min() > 0.99
    assert not boundary.any()


def test_boundaries_of_an_open_patch():
    g = np.stack(np.meshgrid(np.linspace(0, 1, 30), np.linspace(0, 1, 30)), -1).reshape(-1, 2)
    pts = np.column_stack([g, 0.05 * np.sin(3 * g[:, 0])])
    on_edge = (g.min(1) < 1e-9) | (g.max(1) > 1 - 1e-9)
    _, boundary, _ = point_cloud_normals(pts, k=10)
    assert boundary[on_edge].mean() > 0.9
    assert boundary[~on_edge].mean() < 0.1
    mesh = trimesh.creation.icosphere(2)
    assert not mesh_boundary_vertices(len(mesh.vertices), mesh.faces).any()
    half = mesh.submesh([np.flatnonzero(mesh.triangles_center[:, 2] > 0)], append=True)
    flags = mesh_boundary_vertices(len(half.vertices), half.faces)
    assert flags.any() and np.abs(half.vertices[flags, 2]).max() < 0.5


def _brute_force_distance(mesh, queries):
    """Distance to the surface by trimesh's per-triangle closest point, over every (query, triangle) pair."""
    tri = np.repeat(mesh.triangles[None], len(queries), axis=0).reshape(-1, 3, 3)
    pts = np.repeat(queries, len(mesh.triangles), axis=0)
    closest = trimesh.triangles.closest_point(tri, pts)
    return np.linalg.norm(closest - pts, axis=1).reshape(len(queries), -1).min(axis=1)


def test_closest_points_on_triangles_match_brute_force():
    mesh = trimesh.creation.icosphere(2)
    q = np.random.default_rng(1).normal(size=(500, 3)) * 0.8
    tri = mesh.vertices[mesh.faces]
    pts, bary = closest_points_on_triangles(q[:, None, :], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2])
    ours = np.linalg.norm(pts - q[:, None], axis=2).min(1)
    np.testing.assert_allclose(ours, _brute_force_distance(mesh, q), atol=1e-12)
    np.testing.assert_allclose(bary.sum(-1), 1.0, atol=1e-12)
    assert bary.min() >= -1e-12


def test_target_projection_is_closer_than_vertices():
    mesh = trimesh.creation.icosphere(2)
    tgt = prepare_target(Surface(mesh.vertices, mesh.faces), 10, 10**6)
    from solver.correspondence import closest_on_target
    q = np.random.default_rng(2).normal(size=(300, 3))
    q = q / np.linalg.norm(q, axis=1, keepdims=True) * 1.05
    p_proj, n_proj, _, d_proj = closest_on_target(tgt, q, project=True)
    _, _, _, d_vert = closest_on_target(tgt, q, project=False)
    ref = _brute_force_distance(mesh, q)
    assert np.all(d_proj <= d_vert + 1e-12)
    assert np.abs(d_proj - ref).max() < 0.02 * np.abs(d_vert - ref).max() + 1e-9 or np.allclose(d_proj, ref, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(n_proj, axis=1), 1.0, atol=1e-9)


def _check_graph(graph, n):
    assert graph.point_nodes.shape[0] == n
    np.testing.assert_allclose(graph.point_weights.sum(1), 1.0, atol=1e-12)
    assert graph.point_weights.min() >= 0
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    m = graph.num_nodes
    adj = coo_matrix((np.ones(len(graph.edges)), (graph.edges[:, 0], graph.edges[:, 1])), shape=(m, m))
    assert connected_components(adj, directed=False)[0] == 1


def test_graph_covers_disconnected_pieces_and_isolated_points():
    a = trimesh.creation.icosphere(3)
    b = trimesh.creation.icosphere(2)
    b.vertices += [3.0, 0, 0]
    loose = np.array([[0, 5.0, 0], [7.0, 7.0, 7.0]])
    verts = np.vstack([a.vertices, b.vertices, loose])
    faces = np.vstack([a.faces, b.faces + len(a.vertices)])
    diag = np.linalg.norm(verts.max(0) - verts.min(0))
    graph = build_graph(verts / diag, faces, 0.05, None, 6)
    _check_graph(graph, len(verts))
    # a point is never blended from a node on the other sphere
    owner_piece = (graph.nodes[graph.point_nodes][..., 0] * diag > 1.5)
    on_b = np.zeros(len(verts), bool)
    on_b[len(a.vertices):len(a.vertices) + len(b.vertices)] = True
    used = graph.point_weights > 0
    assert np.all(owner_piece[on_b][used[on_b]])
    assert not np.any(owner_piece[:len(a.vertices)][used[:len(a.vertices)]])


def test_graph_on_point_cloud_and_node_count_is_deterministic():
    pts = trimesh.creation.icosphere(4).vertices
    g1 = build_graph(pts / 2, None, 0.1, None, 4)
    g2 = build_graph(pts / 2, None, 0.1, None, 4)
    _check_graph(g1, len(pts))
    np.testing.assert_array_equal(g1.node_index, g2.node_index)
    g3 = build_graph(pts / 2, None, 0.1, 50, 4)
    assert g3.num_nodes == 50


def test_graph_follows_the_surface_not_space():
    """Two parallel strips 0.02 apart but joined only at one end: points blend from their own strip."""
    u = np.linspace(0, 1, 60)
    v = np.linspace(0, 0.1, 6)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    strip = np.column_stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)])
    idx = np.arange(uu.size).reshape(60, 6)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    tris = np.vstack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    top = strip + [0, 0, 0.02]
    verts = np.vstack([strip, top])
    faces = np.vstack([tris, tris + len(strip)])
    # join the strips at u = 0 with a bridge of faces
    a, b = idx[0], idx[0] + len(strip)
    bridge = np.vstack([np.column_stack([a[:-1], a[1:], b[1:]]), np.column_stack([a[:-1], b[1:], b[:-1]])])
    faces = np.vstack([faces, bridge])
    graph = build_graph(verts, faces, 0.08, None, 4)
    node_on_top = graph.nodes[:, 2] > 0.01
    far = verts[:, 0] > 0.3
    point_top = verts[:, 2] > 0.01
    used = graph.point_weights > 0
    mixed = (node_on_top[graph.point_nodes] != point_top[:, None]) & used
    assert not mixed[far].any()


def test_large_targets_are_thinned_keeping_face_normals():
    mesh = trimesh.creation.icosphere(4)
    full = prepare_target(Surface(mesh.vertices, mesh.faces), 10, 10**6)
    thinned = prepare_target(Surface(mesh.vertices, mesh.faces), 10, 1000)
    assert len(thinned.points) == 1000 and thinned.faces is None
    # the kept points carry the normals computed from all faces
    from scipy.spatial import cKDTree
    _, j = cKDTree(full.points).query(thinned.points)
    np.testing.assert_allclose(thinned.normals, full.normals[j], atol=1e-12)
    assert thinned.spacing > full.spacing
    cloud = prepare_target(Surface(mesh.vertices, None), 10, 1500)
    assert len(cloud.points) == 1500


def test_point_cloud_targets_are_the_input_points_in_spatial_order():
    """A cloud's prepared points are its (thinned) points reordered, with their colors and normals; the order does
    not depend on the input's: a shuffled cloud prepares to the same target."""
    rng = np.random.default_rng(3)
    mesh = trimesh.creation.icosphere(4)
    points = np.asarray(mesh.vertices) * (1 + 0.005 * rng.random((len(mesh.vertices), 1)))
    colors = rng.random((len(points), 3))
    prepared = prepare_target(Surface(points, None, colors), 10, 10**6)
    order = np.lexsort(prepared.points.T)
    np.testing.assert_array_equal(prepared.points[order], points[np.lexsort(points.T)])
    np.testing.assert_array_equal(prepared.colors[order], colors[np.lexsort(points.T)])
    outward = np.einsum("ij,ij->i", prepared.normals, prepared.points) > 0
    assert outward.all()
    shuffle = rng.permutation(len(points))
    step = np.linalg.norm(np.diff(prepared.points, axis=0), axis=1).mean()
    assert step < 0.2 * np.linalg.norm(np.diff(points[shuffle], axis=0), axis=1).mean()   # near in memory and space
    again = prepare_target(Surface(points[shuffle], None, colors[shuffle]), 10, 10**6)
    np.testing.assert_array_equal(again.points, prepared.points)
    np.testing.assert_allclose(again.normals, prepared.normals, atol=1e-12)
    _, j = prepared.tree.query(prepared.points[prepared.usable_index[:50]])
    np.testing.assert_array_equal(prepared.usable_index[j], prepared.usable_index[:50])


def test_backward_matches_reuse_the_forward_nearest_vertices():
    """backward_matches' many-to-one test with the forward query's nearest target vertices (nearest_target) gives
    the matches of its own query: on a mesh target (projected) and on a shuffled noisy cloud with outliers
    (usable_index a scattered subset), both with a flap off the surface whose points the test rejects."""
    from scipy.spatial import cKDTree

    from solver.correspondence import backward_matches, closest_on_target, forward_matches
    from solver.params import RegistrationParams
    rng = np.random.default_rng(7)
    sphere = trimesh.creation.icosphere(3)
    flap = sphere.vertices[sphere.vertices[:, 2] > 0.8] * 1.12                 # 0.12 outside the cap
    cloud = np.concatenate([sphere.vertices + 0.005 * rng.normal(size=sphere.vertices.shape), flap,
                            rng.uniform(-3, 3, size=(40, 3))])                    # + outliers: not usable
    cloud = cloud[rng.permutation(len(cloud))]
    mesh = trimesh.util.concatenate([sphere, trimesh.Trimesh(sphere.vertices * 1.12, sphere.faces).submesh(
        [np.flatnonzero(sphere.vertices[sphere.faces][:, :, 2].min(axis=1) > 0.8)], append=True)])
    src = sphere.vertices[::2] * 1.01
    normals = src / np.linalg.norm(src, axis=1, keepdims=True)
    local = np.arange(len(src))
    tree = cKDTree(src)
    boundary = np.zeros(len(src), dtype=bool)
    for surface, project in ((Surface(mesh.vertices, mesh.faces), True), (Surface(cloud, None), False)):
        tgt = prepare_target(surface, 10, 10**6)
        if not project:
            assert len(tgt.usable_index) < len(tgt.points) and not np.array_equal(
                tgt.usable_index, np.arange(len(tgt.usable_index)))
        params = RegistrationParams(surface_projection=project, max_distance=1.0, max_distance_median_factor=100.0)
        sample = tgt.usable_index[::2]
        closest = closest_on_target(tgt, src, project)
        plain = backward_matches(tgt, sample, local, src, normals, boundary, params, 0.01, tree)
        reused = backward_matches(tgt, sample, local, src, normals, boundary, params, 0.01, tree, closest[2])
        for field in ("source_index", "points", "normals", "weights"):
            np.testing.assert_array_equal(getattr(reused, field), getattr(plain, field))
        loose = backward_matches(tgt, sample, local, src, normals, boundary,
                                 params.model_copy(update={"reject_many_to_one": False}), 0.01, tree)
        assert loose.weights.sum() > plain.weights.sum() > 0       # the many-to-one test rejects (the flap, and more)
        fwd = forward_matches(tgt, local, src, normals, params, 0.01, tree)
        fwd_reused = forward_matches(tgt, local, src, normals, params, 0.01, tree, closest)
        np.testing.assert_array_equal(fwd.weights, fwd_reused.weights)
        np.testing.assert_array_equal(fwd.points, fwd_reused.points)


def test_forward_many_to_one_test_queries_only_matches_it_could_reject():
    """The forward many-to-one test (the source point b nearest the match c of p within RECIPROCAL_SPACINGS
    spacings + RECIPROCAL_SLACK x |c - p| of p) gives the result of querying every match, while it queries only
    the matches far enough from their point that it could fail (|b - p| ≤ 2 |c - p| always): near, far and piled-up
    matches, some excluded beforehand."""
    from scipy.spatial import cKDTree

    from solver.correspondence import RECIPROCAL_SLACK, RECIPROCAL_SPACINGS, _reciprocal_keep
    rng = np.random.default_rng(11)
    src = trimesh.creation.icosphere(3).vertices                                  # (642, 3), spacing ~0.1
    spacing = 0.02
    directions = rng.normal(size=src.shape)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    reach = rng.choice([0.001, 0.02, 0.05, 0.2, 0.6], size=len(src))              # up to 30 spacings
    matched = src + directions * reach[:, None]
    matched[:60] = src[0] + [0.0, 0.0, 0.3]                                       # a pile of far matches
    dist = np.linalg.norm(matched - src, axis=1)
    candidates = rng.random(len(src)) < 0.8

    class CountingTree(cKDTree):
        queried = 0

        def query(self, x, *args, **kwargs):
            CountingTree.queried += len(x)
            return super().query(x, *args, **kwargs)

    _, back = cKDTree(src).query(matched, k=1)
    reference = np.linalg.norm(src[back] - src, axis=1) <= RECIPROCAL_SPACINGS * spacing + RECIPROCAL_SLACK * dist
    ours = _reciprocal_keep(src, matched, dist, spacing, CountingTree(src), candidates)
    np.testing.assert_array_equal(ours[candidates], reference[candidates])
    assert ours[~candidates].all()                      # not asked: left to the other tests
    assert reference[candidates].any() and not reference[candidates].all()
    sure = 2.0 * dist <= RECIPROCAL_SPACINGS * spacing + RECIPROCAL_SLACK * dist
    assert 0 < CountingTree.queried == np.count_nonzero(candidates & ~sure)


def test_kdtree_answers_as_scipys_ckdtree():
    """solver.spatial.KDTree (pykdtree where available) against cKDTree: the same neighbours and distances for
    k = 1 and k > 1, split over threads or not, one point, fewer points than k (index N, infinite distance), and
    the cKDTree fallback."""
    from scipy.spatial import cKDTree

    import solver.spatial as spatial
    rng = np.random.default_rng(5)
    data, queries = rng.normal(size=(3000, 3)), rng.normal(size=(4500, 3))
    reference = cKDTree(data)
    for fast in (spatial._SET_THREADS, None):
        saved, spatial._SET_THREADS = spatial._SET_THREADS, fast
        try:
            tree = spatial.KDTree(data)
            for k in (1, 6):
                for workers in (1, 2, -1):
                    dist, idx = tree.query(queries, k=k, workers=workers)
                    want_dist, want_idx = reference.query(queries, k=k)
                    np.testing.assert_array_equal(idx, want_idx)
                    np.testing.assert_array_equal(dist, want_dist)
                    assert idx.dtype == np.intp and dist.shape == want_dist.shape
            dist, idx = tree.query(queries[0])
            assert np.ndim(dist) == 0 and int(idx) == reference.query(queries[0])[1]
            small = spatial.KDTree(data[:3])
            dist, idx = small.query(queries[:4], k=5)
            want_dist, want_idx = cKDTree(data[:3]).query(queries[:4], k=5)
            np.testing.assert_array_equal(idx, want_idx)
            np.testing.assert_array_equal(dist, want_dist)
            assert tree.n == 3000 and tree.data.shape == (3000, 3)
        finally:
            spatial._SET_THREADS = saved
