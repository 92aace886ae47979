"""The sequence solver's speed machinery: pieces of a tracking step on two threads, frames prepared ahead,
the block-diagonal assembly of the refinement, and the refinement stopping when a pass changes little.
Each is checked against the plain computation it replaces."""
import numpy as np
import pytest
import trimesh
from scipy import sparse

import solver
from solver.deformation import NodeTransforms, rodrigues
from solver.energies import ArapTerm, PointPairTerm, normal_equations_all
from solver.sequence import parallel
from solver.sequence.parallel import Helper, Prefetch
from solver.sequence.tracking import TwoThreadTerms, split_by_points
from solver.sequence.trajectory import block_diagonal

from .shapes import bend, bumpy_bar


def _pairs(seed=0, points=40, pairs=70, m=9):
    rng = np.random.default_rng(seed)
    pn = np.stack([rng.choice(m, 3, replace=False) for _ in range(points)])
    w = rng.random((points, 3))
    w /= w.sum(1, keepdims=True)
    normals = rng.normal(size=(pairs, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    term = PointPairTerm(rng.normal(size=(points, 3)), pn, w, rng.integers(0, points, pairs),
                         rng.normal(size=(pairs, 3)), normals, rng.random(pairs), rng.random(pairs), m)
    transforms = NodeTransforms(rng.normal(size=(m, 3)), rodrigues(rng.normal(size=(m, 3)) * 0.4),
                                rng.normal(size=(m, 3)) * 0.2)
    edges = np.array([(i, j) for i in range(m) for j in range(m) if i != j and rng.random() < 0.5])
    return term, transforms, edges


def test_block_diagonal_is_scipys():
    rng = np.random.default_rng(1)
    blocks = []
    for n in (5, 1, 8):
        a = sparse.random(n, n, density=0.4, random_state=rng, format="csr")
        blocks.append((a + a.T).tocsr())
    blocks.append(sparse.csr_matrix((3, 3)))                       # an empty block keeps its place
    ours = block_diagonal(blocks)
    theirs = sparse.block_diag(blocks, format="csr")
    assert ours.shape == theirs.shape == (17, 17)
    assert abs(ours - theirs).max() == 0.0
    np.testing.assert_array_equal(ours.toarray(), theirs.toarray())


def test_data_term_split_by_points_sums_to_the_whole():
    term, transforms, edges = _pairs()
    parts = split_by_points(term, 2)
    assert sum(len(p.targets) for p in parts) == len(term.targets)
    h, g, e = term.normal_equations(transforms)
    hs, gs, es = zip(*(p.normal_equations(transforms) for p in parts))
    np.testing.assert_allclose((hs[0] + hs[1]).toarray(), h.toarray(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(gs[0] + gs[1], g, rtol=1e-12, atol=1e-12)
    assert np.isclose(es[0] + es[1], e, rtol=1e-12)
    # with the regularizers, on two threads, as one term: the same normal equations and residuals
    terms = [term, ArapTerm(edges, 0.3, 0.5, 9), ArapTerm(edges[::2], 0.2, 0.5, 9)]
    with Helper(threads=2) as helper:
        two = TwoThreadTerms(terms, helper)
        h2, g2, e2 = two.normal_equations(transforms)
    h1, g1, e1 = normal_equations_all(terms, transforms)
    np.testing.assert_allclose(h2.toarray(), h1.toarray(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g2, g1, rtol=1e-12, atol=1e-12)
    assert np.isclose(e2, e1, rtol=1e-12)
    np.testing.assert_allclose(np.sort(two.residuals(transforms)),
                               np.sort(np.concatenate([t.residuals(transforms) for t in terms])))
    # as tracking runs it: JᵀJ as a NormalOperator, the data term factored, regularizers on the ARAP pattern
    from solver.sequence.arap_pattern import ArapPattern, PatternArapTerm
    pattern = ArapPattern(edges, 9)
    weights = np.random.default_rng(3).uniform(0.2, 2.0, len(edges))
    terms = [term, PatternArapTerm(edges, 0.3, 0.5, 9, pattern, weights), ArapTerm(edges[::2], 0.2, 0.5, 9)]
    h1, g1, e1 = normal_equations_all(terms, transforms)
    with Helper(threads=2) as helper:
        op, g2, e2 = TwoThreadTerms(terms, helper, pattern).normal_operator(transforms)
    x = np.random.default_rng(4).normal(size=h1.shape[0])
    np.testing.assert_allclose(op @ x, h1 @ x, rtol=1e-12, atol=1e-12 * np.abs(h1 @ x).max())
    np.testing.assert_allclose(op.diagonal(), h1.diagonal(), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(op.tocsr().toarray(), h1.toarray(), atol=1e-12 * abs(h1).max())
    np.testing.assert_allclose(g2, g1, rtol=1e-12, atol=1e-12 * np.abs(g1).max())
    assert np.isclose(e2, e1, rtol=1e-12) and len(op.parts) == 2      # one factored part per half


def test_prefetch_runs_ahead_in_order_and_raises_where_asked():
    calls = []

    def fn(i):
        calls.append(i)
        if i == 4:
            raise ValueError("frame 4")
        return i * i

    with Prefetch(fn, 6, ahead=2, start=1) as ahead:
        assert ahead.get(1) == 1
        assert sorted(ahead.futures) == [2, 3]                         # the next two already under way
        assert [ahead.get(i) for i in (2, 3)] == [4, 9]
        with pytest.raises(ValueError, match="frame 4"):
            ahead.get(4)
    assert calls == sorted(calls) and calls[:4] == [1, 2, 3, 4]         # one thread, in index order
    with Prefetch(fn, 3, ahead=0) as inline:                           # ahead 0: computed when asked
        assert inline.get(2) == 4


@pytest.fixture(scope="module")
def bar_frames():
    bar = bumpy_bar(3)
    truth = [bend(bar.vertices, a) if a > 0 else bar.vertices.copy() for a in np.linspace(0.0, 0.5, 4)]
    return bar, [trimesh.Trimesh(v, bar.faces, process=False) for v in truth]


def test_threads_give_the_results_of_one_thread(bar_frames, monkeypatch):
    bar, frames = bar_frames
    params = solver.SequenceParams(refine_iterations=1)
    threaded = solver.register_sequence(bar, frames, params)
    monkeypatch.setattr(parallel, "STEP_THREADS", 1)
    monkeypatch.setattr(parallel, "PREFETCH_AHEAD", 0)
    monkeypatch.setattr(parallel, "FRAME_THREADS", 1)
    single = solver.register_sequence(bar, frames, params)
    diag = np.linalg.norm(bar.vertices.max(0) - bar.vertices.min(0))
    for a, b in zip(threaded.frames, single.frames):
        np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-9 * diag)
        assert a.iterations == b.iterations


@pytest.fixture
def pools(monkeypatch) -> list:
    """max_workers of every thread pool solver.sequence.parallel starts while the test runs."""
    started: list = []
    real_pool = parallel.ThreadPoolExecutor

    class CountingPool(real_pool):
        def __init__(self, max_workers=None, **kw):
            started.append(max_workers)
            super().__init__(max_workers=max_workers, **kw)

    monkeypatch.setattr(parallel, "ThreadPoolExecutor", CountingPool)
    return started


def test_a_thread_budget_bounds_the_threads_and_keeps_the_results(bar_frames, monkeypatch, pools):
    """threads=1 starts no thread at all; threads=2 runs per-frame work on at most 2; the results are those of
    the default, and the budget reaches the helper and prefetch threads."""
    import threading
    bar, frames = bar_frames
    params = solver.SequenceParams(refine_iterations=1)
    seen_budgets = set()

    real_frame_threads = parallel.frame_threads

    def recording_frame_threads():
        if threading.current_thread() is not threading.main_thread():
            seen_budgets.add(parallel.current_budget())
        return real_frame_threads()

    default = solver.register_sequence(bar, frames, params)
    assert bool(pools) == (parallel.STEP_THREADS > 1)                # by default, threads where there are cores
    pools.clear()
    one = solver.register_sequence(bar, frames, params, threads=1)
    assert pools == []
    two = solver.register_sequence(bar, frames, params, threads=2)
    assert pools and max(pools) <= 2
    assert (one.threads, two.threads, default.threads) == (1, 2, parallel.FRAME_THREADS)
    assert one.metrics()["threads"] == 1
    for a, b, c in zip(default.frames, one.frames, two.frames):
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.vertices, c.vertices)
    # a helper's work sees its caller's budget (contextvars copied into the thread)
    monkeypatch.setattr(parallel, "frame_threads", recording_frame_threads)
    with parallel.thread_budget(3), Helper(threads=2) as helper:
        assert helper.submit(parallel.frame_threads).result() == 3
    assert seen_budgets == {3}
    for bad in (0, -2, 1.5, True, "2"):
        with pytest.raises(ValueError, match="threads"):
            solver.register_sequence(bar, frames, params, threads=bad)
    assert solver.register_sequence(bar, frames[:2], params, threads=np.int64(1)).threads == 1


def test_the_budget_reaches_a_grown_urshapes_tracking_and_the_kdtree_queries(bar_frames, pools):
    """register_sequence inside a budget (the grown urshape's tracking runs, a caller's thread_budget) keeps it:
    threads=1 starts no pool anywhere, and large KD-tree batches take the budget instead of every core."""
    from solver import spatial
    from solver.threads import thread_budget
    bar, frames = bar_frames
    cut = frames[0].vertices[:, 0] < np.quantile(frames[0].vertices[:, 0], 0.8)
    first = trimesh.Trimesh(frames[0].vertices, frames[0].faces[cut[frames[0].faces].all(axis=1)], process=False)
    first.remove_unreferenced_vertices()
    params = {"urshape": True, "refine_iterations": 1, "registration": {"stiffness_stages": 3, "max_iterations": 8}}
    result = solver.register_sequence(None, [first] + frames[1:], params, threads=1)
    assert pools == [] and result.threads == 1
    with thread_budget(1):
        assert solver.register_sequence(bar, frames[:2], {"refine_iterations": 1}).threads == 1
        assert spatial.query_workers(10**6) == 1 and spatial.query_workers(10) == 1
    assert pools == []
    with thread_budget(3):
        assert spatial.query_workers(10**6) == 3
    assert spatial.query_workers(10**6) == -1 and spatial.query_workers(10) == 1


def test_refinement_stops_when_a_pass_changes_little(bar_frames):
    bar, frames = bar_frames
    off = {"refine_stretch": "off"}                 # the ARAP refinement's passes alone in the energy history
    every = solver.register_sequence(bar, frames, {"refine_iterations": 3, "refine_tolerance": 0.0, **off})
    assert every.timings["refine_passes"] == 3 and len(every.energy_history) == 3
    # a pass that lowers the energy by less than half of it ends the refinement: one pass
    early = solver.register_sequence(bar, frames, {"refine_iterations": 3, "refine_tolerance": 0.5, **off})
    assert early.timings["refine_passes"] == 1 and len(early.energy_history) == 1
    assert early.energy_history[0] >= every.energy_history[-1] * (1 - 1e-9)


def test_a_frame_ending_high_is_refit_only_when_frame_t_minus_1_starts_lower():
    from solver.sequence.tracker import REFIT_ENERGY_RATIO, refit_needed
    asked = []

    def better(answer):
        def ask():
            asked.append(answer)
            return answer
        return ask

    high = [5.0, 4.0 * REFIT_ENERGY_RATIO]                     # well above the last frame's energy 1.0
    assert not refit_needed(high, 2, 8, 1.0, better(False))     # e.g. a cropped frame: same start, same end
    assert refit_needed(high, 2, 8, 1.0, better(True))          # a poor extrapolated start
    assert asked == [False, True]
    # a fit that used its budget and is still converging is refit without the start test; a levelled-off one not
    assert refit_needed([3.0, 2.0, 1.5], 8, 8, 1.0, better(False)) and asked == [False, True]
    assert not refit_needed([3.0, 1.5, 1.499], 8, 8, 1.0, better(False))
    assert not refit_needed([], 0, 8, 1.0, better(True))


def test_arap_normal_equations_on_the_fixed_pattern_are_the_generic_ones():
    from solver.sequence.arap_pattern import ArapPattern, PatternArapTerm, PatternPoseArapTerm
    from solver.sequence.pose_arap import PoseArapTerm
    _, transforms, edges = _pairs(3, m=9)
    rng = np.random.default_rng(4)
    reference = NodeTransforms(transforms.nodes, rodrigues(rng.normal(size=(9, 3)) * 0.3), rng.normal(size=(9, 3)))
    pattern = ArapPattern(edges, 9)
    for generic, ours in ((ArapTerm(edges, 0.4, 0.05, 9), PatternArapTerm(edges, 0.4, 0.05, 9, pattern)),
                          (PoseArapTerm(edges, 0.2, 0.05, 9, reference),
                           PatternPoseArapTerm(edges, 0.2, 0.05, 9, reference, pattern))):
        h1, g1, e1 = generic.normal_equations(transforms)
        h2, g2, e2 = ours.normal_equations(transforms)
        np.testing.assert_allclose(h2.toarray(), h1.toarray(), rtol=1e-12, atol=1e-12 * abs(h1).max())
        np.testing.assert_allclose(g2, g1, rtol=1e-12, atol=1e-12 * np.abs(g1).max())
        assert np.isclose(e2, e1, rtol=1e-12)
        np.testing.assert_array_equal(ours.residuals(transforms), generic.residuals(transforms))


def test_weighted_arap_on_the_fixed_pattern_is_the_generic_weighted_term():
    """The refinement's robust ARAP: PatternArapTerm with edge weights against ArapTerm with the same weights
    (whose weighted Jacobian tests/solver/test_jacobians.py checks against finite differences)."""
    from solver.sequence.arap_pattern import ArapPattern, PatternArapTerm
    _, transforms, edges = _pairs(5, m=9)
    weights = np.random.default_rng(6).uniform(0.05, 2.0, len(edges))
    generic = ArapTerm(edges, 0.4, 0.05, 9, edge_weights=weights)
    ours = PatternArapTerm(edges, 0.4, 0.05, 9, ArapPattern(edges, 9), edge_weights=weights)
    h1, g1, e1 = generic.normal_equations(transforms)
    h2, g2, e2 = ours.normal_equations(transforms)
    np.testing.assert_allclose(h2.toarray(), h1.toarray(), rtol=1e-12, atol=1e-12 * abs(h1).max())
    np.testing.assert_allclose(g2, g1, rtol=1e-12, atol=1e-12 * np.abs(g1).max())
    assert np.isclose(e2, e1, rtol=1e-12)
    plain = PatternArapTerm(edges, 0.4, 0.05, 9, ArapPattern(edges, 9))
    assert not np.allclose(plain.normal_equations(transforms)[0].toarray(), h2.toarray())


def test_regularizers_summed_on_the_pattern_are_the_sum_of_their_normal_equations():
    from solver.sequence.arap_pattern import ArapPattern, PatternArapTerm, PatternPoseArapTerm, PatternSum
    from solver.sequence.trajectory import TranslationPriorTerm
    landmarks, transforms, edges = _pairs(5, m=9)
    rng = np.random.default_rng(6)
    reference = NodeTransforms(transforms.nodes, rodrigues(rng.normal(size=(9, 3)) * 0.3), rng.normal(size=(9, 3)))
    pattern = ArapPattern(edges, 9)
    terms = [PatternArapTerm(edges, 0.4, 0.05, 9, pattern), landmarks,
             PatternPoseArapTerm(edges, 0.2, 0.05, 9, reference, pattern),
             TranslationPriorTerm(rng.normal(size=(9, 3)), 0.3), TranslationPriorTerm(rng.normal(size=(9, 3)), 0.01)]
    summed = PatternSum(terms, pattern)
    assert len(summed.on_pattern) == 2 and len(summed.priors) == 2 and summed.others == [landmarks]
    h1, g1, e1 = normal_equations_all(terms, transforms)
    h2, g2, e2 = summed.normal_equations(transforms)
    np.testing.assert_allclose(h2.toarray(), h1.toarray(), rtol=1e-12, atol=1e-12 * abs(h1).max())
    np.testing.assert_allclose(g2, g1, rtol=1e-12, atol=1e-12 * np.abs(g1).max())
    assert np.isclose(e2, e1, rtol=1e-12)
    np.testing.assert_array_equal(summed.residuals(transforms),
                                  np.concatenate([t.residuals(transforms) for t in terms]))


def test_point_ranges_and_a_shared_deformation_change_no_bit_of_the_data_term(monkeypatch):
    """split_by_points' parts (PointPairTerm.point_range) are the terms built from their pairs, and a data term
    that takes its deformed points from a shared deformation of all the given points (DataSample.deformation) has
    the residuals and normal equations of one that deforms its own, bit for bit."""
    from types import SimpleNamespace

    from solver.sequence.tracking import DEFORMATIONS_KEPT, DataSample
    term, transforms, edges = _pairs(seed=5, points=60, pairs=90)
    parts = split_by_points(term, 3)
    lo = 0
    for part in parts:
        hi = lo + len(part.points)
        pick = (term.pair_point >= lo) & (term.pair_point < hi)
        built = PointPairTerm(term.points, term.point_nodes, term.point_weights, term.pair_point[pick],
                              term.targets[pick], term.normals[pick], term.plane_weight[pick],
                              term.point_weight[pick], term.num_nodes)
        for field in ("points", "point_nodes", "point_weights", "pair_point", "targets", "normals", "plane_weight",
                      "point_weight"):
            np.testing.assert_array_equal(getattr(part, field), getattr(built, field))
        np.testing.assert_array_equal(part.source_index, term.source_index[lo:hi])     # rows of the given points
        lo = hi
    assert lo == len(term.points)

    rng = np.random.default_rng(6)
    m, n = 9, 80
    nodes_of = np.stack([rng.choice(m, 3, replace=False) for _ in range(n)])
    weights_of = rng.random((n, 3))
    weights_of /= weights_of.sum(1, keepdims=True)
    src = SimpleNamespace(points=rng.normal(size=(n, 3)), normals=rng.normal(size=(n, 3)),
                          boundary=np.zeros(n, dtype=bool))
    graph = SimpleNamespace(point_nodes=nodes_of, point_weights=weights_of, edges=edges, num_nodes=m)
    sample = DataSample(src, graph, n)
    pairs = rng.integers(0, n, 150)
    args = (sample.rest, sample.nodes_of, sample.weights_of, pairs, rng.normal(size=(150, 3)),
            rng.normal(size=(150, 3)), rng.random(150) * (rng.random(150) > 0.2), rng.random(150), m)
    own, shared = PointPairTerm(*args), PointPairTerm(*args)
    shared.shared_deformation = sample.deformation
    assert len(own.points) < n                                     # a subset of the sample takes part
    np.testing.assert_array_equal(shared.residuals(transforms), own.residuals(transforms))
    for a, b in zip(shared.normal_equations(transforms), own.normal_equations(transforms)):
        dense = [m.toarray() if sparse.issparse(m) else m for m in (a, b)]
        np.testing.assert_array_equal(*dense)
    x = rng.normal(size=6 * m)
    np.testing.assert_array_equal(shared.normal_operator(transforms)[0] @ x, own.normal_operator(transforms)[0] @ x)
    np.testing.assert_array_equal(sample.deformation(transforms)[1],
                                  transforms.apply(sample.rest, sample.nodes_of, sample.weights_of))
    # kept by identity, the most recent first out last
    assert sample.deformation(transforms)[0] is sample.deformation(transforms)[0]
    others = [transforms.updated(rng.normal(size=6 * m) * 0.01) for _ in range(DEFORMATIONS_KEPT)]
    first = sample.deformation(transforms)[0]
    for t in others:
        sample.deformation(t)
    assert sample.deformation(transforms)[0] is not first          # evicted, computed again
    sample.keep_deformations(2 * DEFORMATIONS_KEPT)
    kept = [sample.deformation(t)[0] for t in others]
    assert all(sample.deformation(t)[0] is a for t, a in zip(others, kept))
    # least recently used out first: a hit keeps an entry
    sample.keep_deformations(DEFORMATIONS_KEPT)
    again = sample.deformation(others[0])[0]
    sample.deformation(transforms)
    assert sample.deformation(others[0])[0] is again and sample.deformation(others[1])[0] is not kept[1]
    # no more entries than DEFORMATION_CACHE_BYTES hold
    from solver.sequence import tracking
    entry = n * (3 * 3 + 3) * 8
    monkeypatch.setattr(tracking, "DEFORMATION_CACHE_BYTES", (DEFORMATIONS_KEPT + 2) * entry)
    sample.keep_deformations(1000)
    assert sample._kept == DEFORMATIONS_KEPT + 2
    monkeypatch.setattr(tracking, "DEFORMATION_CACHE_BYTES", entry // 2)   # the bytes win, down to one entry
    sample.keep_deformations(DEFORMATIONS_KEPT)
    assert sample._kept == 1


def test_node_transforms_cannot_change_under_a_cache():
    """The deformation cache keys on the transforms object: its arrays are read-only and its fields fixed."""
    import dataclasses
    _, transforms, _ = _pairs()
    with pytest.raises(ValueError):
        transforms.translations[0, 0] = 1.0
    with pytest.raises(ValueError):
        transforms.rotations[0] = np.eye(3)
    with pytest.raises(dataclasses.FrozenInstanceError):
        transforms.translations = np.zeros_like(transforms.translations)
    stepped = transforms.updated(np.full(transforms.translations.size * 2, 0.01))
    copied = transforms.copy()
    for other in (stepped, copied):
        assert not np.shares_memory(other.translations, transforms.translations)
        assert not other.translations.flags.writeable and not other.rotations.flags.writeable
    np.testing.assert_allclose(stepped.translations, transforms.translations + 0.01)
