"""Sequences: a bumpy bar bent progressively over a few frames, with exact ground truth; FD checks of the
trajectory terms; the joint solvers against each other.

Errors are in % of each frame's bounding-box diagonal (mean over template vertices). Bounds are set from
measured values with a margin (measured: clean 0.05-0.19 % per frame; cropped frames without the causal
prior 0.81 refined vs 1.14 tracked, 0.17 with it; 1 % noise, refined below tracked).
"""
import numpy as np
import pydantic
import pytest
import trimesh
from scipy import sparse

import solver
from solver import InvalidGeometryError, InvalidLandmarksError
from solver.deformation import NodeTransforms, rodrigues
from solver.energies import ArapTerm, PointPairTerm
from solver.reused_factor import ReusedFactor, StageFactors, factor_spd
from solver.sequence.joint import BlockJacobi, JointPreconditioner, pcg, solve_joint
from solver.sequence.noise import (
    MAD_TO_SIGMA,
    MIN_POINTS_PER_NODE,
    NOISE_CLEAN,
    NOISE_MAX_FACTOR,
    NOISE_NOISY,
    residual_noise,
    stiffness_for_noise,
)
from solver.sequence.pose_arap import PoseArapTerm
from solver.sequence.tracking import extrapolate
from solver.sequence.trajectory import (
    FramesTerm,
    SequenceTransforms,
    TrajectoryTerm,
    TranslationPriorTerm,
)

from .fd import check_term
from .shapes import add_noise, bend, bumpy_bar, crop, elbow, error_percent, resample

FRAMES = 6


@pytest.fixture(scope="module")
def bar():
    return bumpy_bar(3)


@pytest.fixture(scope="module")
def truth(bar):
    return [bend(bar.vertices, a) if a > 0 else bar.vertices.copy() for a in np.linspace(0.0, 0.8, FRAMES)]


@pytest.fixture(scope="module")
def clean_result(bar, truth):
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth]
    records = []
    # the stretch refinement off: the bent bar's outer side stretches, and 'auto' keeps the elastic motion and
    # tracks again (tests/solver/test_sequence_stretch.py); these tests are about the ARAP stages
    result = solver.register_sequence(bar, frames, solver.SequenceParams(keep_tracking=True, refine_stretch="off"),
                                      progress=records.append)
    return result, records


def _errors(result, truth, tracked=False):
    return np.array([error_percent(f.tracked_vertices if tracked else f.vertices, g).mean()
                     for f, g in zip(result.frames, truth)])


# --- the energies ----------------------------------------------------------------------------

def _random_sequence(seed=0, frames=5, m=7):
    rng = np.random.default_rng(seed)
    nodes = rng.normal(size=(m, 3))
    seq = SequenceTransforms([NodeTransforms(nodes, rodrigues(rng.normal(size=(m, 3)) * 0.5),
                                             rng.normal(size=(m, 3)) * 0.3) for _ in range(frames)])
    return rng, seq


@pytest.mark.parametrize("weights", [(2.0, 0.3), (1.0, 0.0), (0.0, 0.5)])
def test_trajectory_term_jacobian(weights):
    rng, seq = _random_sequence(1)
    term = TrajectoryTerm(seq.num_frames, seq.num_nodes, *weights)
    check_term(term, seq, rng, 6 * seq.num_nodes * seq.num_frames)
    # the energy is the sum of squared accelerations / velocities of g + t, per node over M
    p = seq.positions()
    acc = ((p[2:] - 2 * p[1:-1] + p[:-2]) ** 2).sum() * weights[0] / seq.num_nodes
    vel = ((p[1:] - p[:-1]) ** 2).sum() * weights[1] / seq.num_nodes
    r = term.residuals(seq)
    assert float(r @ r) == pytest.approx(acc + vel, rel=1e-12)
    assert term.per_frame_energy(seq).sum() == pytest.approx(acc + vel, rel=1e-12)


def test_trajectory_hessian_is_block_banded_in_time():
    _, seq = _random_sequence(2, frames=7, m=5)
    hess = TrajectoryTerm(seq.num_frames, seq.num_nodes, 1.0, 0.1).hessian.tocoo()
    block = 6 * seq.num_nodes
    assert np.abs(hess.row // block - hess.col // block).max() == 2


def test_translation_prior_and_stacked_frame_terms_jacobian():
    rng, seq = _random_sequence(3, frames=3, m=6)
    m = seq.num_nodes
    per_frame = []
    for _ in range(seq.num_frames):
        pts = rng.normal(size=(20, 3))
        pn = np.stack([rng.choice(m, 3, replace=False) for _ in range(20)])
        w = rng.random((20, 3))
        w /= w.sum(1, keepdims=True)
        normals = rng.normal(size=(20, 3))
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        edges = np.array([(i, j) for i in range(m) for j in range(m) if i != j and rng.random() < 0.5])
        per_frame.append([PointPairTerm(pts, pn, w, np.arange(20), rng.normal(size=(20, 3)), normals,
                                        rng.random(20), rng.random(20), m),
                          ArapTerm(edges, 2.0, 0.5, m),
                          TranslationPriorTerm(rng.normal(size=(m, 3)), 0.7)])
    check_term(FramesTerm(per_frame), seq, rng, 6 * m * seq.num_frames)
    prior = per_frame[0][2]
    check_term(prior, seq.frames[0], rng, 6 * m)


def test_pcg_matches_the_direct_solve():
    rng, seq = _random_sequence(4, frames=6, m=8)
    n = 6 * seq.num_nodes * seq.num_frames
    a = sparse.random(n, n, density=0.02, random_state=5)
    factors = [rng.normal(size=(48, 48)) * 0.3 for _ in range(seq.num_frames)]
    block = sparse.block_diag([np.eye(6 * seq.num_nodes) * 5 + b @ b.T for b in factors])
    matrix = (block + TrajectoryTerm(seq.num_frames, seq.num_nodes, 3.0, 0.1).hessian + 0.01 * (a @ a.T)).tocsr()
    rhs = rng.normal(size=n)
    direct, _ = solve_joint(matrix, rhs, 6 * seq.num_nodes, "direct")
    iterative, iterations = pcg(matrix, rhs, 6 * seq.num_nodes)
    np.testing.assert_allclose(iterative, direct, rtol=1e-6, atol=1e-8)
    assert 0 < iterations < 100


def _random_edges(rng, m):
    return np.array([(i, j) for i in range(m) for j in range(m) if i != j and rng.random() < 0.5])


def test_pose_arap_jacobian_and_its_reference():
    rng, seq = _random_sequence(7, frames=2, m=6)
    reference, state = seq.frames
    edges = _random_edges(rng, seq.num_nodes)
    term = PoseArapTerm(edges, 1.5, 0.3, seq.num_nodes, reference)
    check_term(term, state, rng, 6 * seq.num_nodes)
    # zero at the reference pose, and any rigid motion of it
    np.testing.assert_allclose(term.residuals(reference), 0.0, atol=1e-12)
    rot = rodrigues(np.array([[0.3, -0.2, 0.5]]))[0]
    shift = np.array([0.4, -1.0, 2.0])
    moved_x = (reference.nodes + reference.translations) @ rot.T + shift
    moved = NodeTransforms(reference.nodes, rot @ reference.rotations, moved_x - reference.nodes)
    np.testing.assert_allclose(term.residuals(moved), 0.0, atol=1e-12)
    # with the template as the reference it is the template ARAP
    rest = NodeTransforms.identity(reference.nodes)
    np.testing.assert_allclose(PoseArapTerm(edges, 1.5, 0.3, seq.num_nodes, rest).residuals(state),
                               ArapTerm(edges, 1.5, 0.3, seq.num_nodes).residuals(state), atol=1e-12)


def _spd(rng, n, scale=1.0):
    a = rng.normal(size=(n, n)) * scale
    return sparse.csr_matrix(a @ a.T + n * np.eye(n))


def test_reused_factor_solves_nearby_systems_and_refactors_when_stale():
    rng = np.random.default_rng(8)
    base = _spd(rng, 60)
    solve = ReusedFactor(tolerance=1e-10, max_iterations=25)
    for _ in range(6):                       # small changes: CG on the first factor
        matrix = (base + 0.02 * _spd(rng, 60, 0.3)).tocsr()
        rhs = rng.normal(size=60)
        np.testing.assert_allclose(matrix @ solve(matrix, rhs), rhs, atol=1e-8)
    assert solve.counts["factorizations"] == 1 and solve.counts["cg_iterations"] > 0
    far = _spd(rng, 60, 5.0)                 # a very different matrix: the factor is rebuilt
    rhs = rng.normal(size=60)
    np.testing.assert_allclose(far @ solve(far, rhs), rhs, atol=1e-8)
    assert solve.counts["factorizations"] == 2
    small = _spd(rng, 30)                    # another size: rebuilt too
    rhs = rng.normal(size=30)
    np.testing.assert_allclose(small @ solve(small, rhs), rhs, atol=1e-8)
    assert solve.counts["factorizations"] == 3
    stages = StageFactors()                  # one reused factor per stage key, counts summed
    for key in (1.0, 0.1, 1.0):
        np.testing.assert_allclose(small @ stages.stage(key)(small, rhs), rhs, atol=1e-8)
    assert stages.counts["factorizations"] == 2 and stages.counts["solves"] == 3
    assert stages.last_factor(0.1) is not None and stages.last_factor(5.0) is None


def test_joint_pcg_with_a_shared_block_factor_matches_the_direct_solve():
    rng = np.random.default_rng(9)
    frames, block = 5, 24
    blocks = [_spd(rng, block) for _ in range(frames)]
    coupling = TrajectoryTerm(frames, block // 6, 3.0, 0.1).hessian
    matrix = (sparse.block_diag(blocks) + coupling).tocsr()
    rhs = rng.normal(size=frames * block)
    direct, _ = solve_joint(matrix, rhs, block, "direct")
    # (tight CG tolerances: this checks the solver, not a Gauss-Newton step's needs)
    pre = JointPreconditioner(block, factor_spd(blocks[0]), tolerance=1e-10)
    shared, iterations = solve_joint(matrix, rhs, block, "pcg", pre)
    np.testing.assert_allclose(shared, direct, rtol=1e-6, atol=1e-8)
    assert 0 < iterations and pre.counts["refactors"] == 0
    # a useless shared factor (of a very different matrix): the blocks are factored, and kept for the next call
    pre = JointPreconditioner(block, factor_spd(_spd(rng, block, 30.0)), tolerance=1e-10)
    again = solve_joint(matrix, rhs, block, "pcg", pre)[0]
    np.testing.assert_allclose(again, direct, rtol=1e-6, atol=1e-8)
    assert pre.counts["refactors"] == 1 and isinstance(pre.current, BlockJacobi)
    np.testing.assert_allclose(solve_joint(matrix, 2 * rhs, block, "pcg", pre)[0], 2 * direct, rtol=1e-6, atol=1e-8)
    assert pre.counts["refactors"] == 1


def test_kept_block_factors_that_fail_sit_out_the_next_solves():
    """Block factors kept from an earlier matrix get the fresh factors' iterations plus REFACTOR_ITERATIONS; when
    they fail (the matrix changed too much), the blocks are factored again, CG going on from the kept one's iterate,
    and the kept factors are not tried on the next 1, then 2, ... solves; a shared factor that fails sets no such
    pause, and kept factors that succeed reset it. Every solve
    still converges."""
    from solver.sequence import joint

    rng = np.random.default_rng(10)
    frames, block = 4, 24
    coupling = TrajectoryTerm(frames, block // 6, 3.0, 0.1).hessian

    def system(scale):
        return (sparse.block_diag([_spd(rng, block, scale) for _ in range(frames)]) + coupling).tocsr()

    calls = []
    original = joint.pcg_with

    def recording(matrix, rhs, precondition, tolerance, max_iterations, start=None):
        x, taken, ok = original(matrix, rhs, precondition, tolerance, max_iterations, start)
        fresh = max_iterations == joint.PCG_MAX_ITERATIONS
        calls.append(("fresh" if fresh else "kept") + (" from kept" if start is not None else "")
                     + ("" if fresh or ok else " failed"))
        if not fresh:       # a shared factor before any fresh one has its own budget
            assert max_iterations == (joint.SHARED_MAX_ITERATIONS if pre.fresh_iterations is None
                                      else pre.fresh_iterations + joint.REFACTOR_ITERATIONS)
        return x, taken, ok

    pre = JointPreconditioner(block, tolerance=1e-10)
    rhs = rng.normal(size=frames * block)
    try:
        joint.pcg_with = recording
        for scale in (1.0, 30.0, 1.0, 30.0, 1.0, 1.0):     # each matrix unlike the one before
            matrix = system(scale)
            x, _ = pre.solve(matrix, rhs)
            np.testing.assert_allclose(matrix @ x, rhs, rtol=1e-7, atol=1e-7)
    finally:
        joint.pcg_with = original
    assert calls == ["fresh",                                  # nothing kept yet
                     "kept failed", "fresh from kept",         # fails, goes on from its iterate
                     "fresh",                                  # sits out 1 solve
                     "kept failed", "fresh from kept",
                     "fresh", "fresh"]                         # sits out 2
    assert pre.counts["refactors"] == 6

    # a shared factor that fails does not make the block factors sit out; kept ones that succeed reset the backoff
    calls.clear()
    matrix = system(1.0)
    pre = JointPreconditioner(block, factor_spd(_spd(rng, block, 30.0)), tolerance=1e-10)
    try:
        joint.pcg_with = recording
        for _ in range(2):
            x, _ = pre.solve(matrix, rhs)
            np.testing.assert_allclose(matrix @ x, rhs, rtol=1e-7, atol=1e-7)
    finally:
        joint.pcg_with = original
    assert calls[0] == "kept failed" and calls[1:] == ["fresh from kept", "kept"], calls
    assert pre.sit_out == 0 and pre.backoff == 1


def test_extrapolation_continues_a_constant_motion():
    rng, seq = _random_sequence(6, frames=1, m=4)
    base = seq.frames[0]
    turn = rodrigues(rng.normal(size=(4, 3)) * 0.1)
    step = rng.normal(size=(4, 3)) * 0.1
    one = NodeTransforms(base.nodes, turn @ base.rotations, base.translations + step)
    two = extrapolate(one, base)
    np.testing.assert_allclose(two.rotations, turn @ turn @ base.rotations, atol=1e-12)
    np.testing.assert_allclose(two.translations, base.translations + 2 * step, atol=1e-12)


# --- sequences ---------------------------------------------------------------------------------

def test_tracks_a_bending_bar(bar, truth, clean_result):
    result, records = clean_result
    err = _errors(result, truth)
    assert err.max() < 0.3, err
    assert err[-1] < 0.3 and err[-1] < err[1] + 0.25, err    # no growth beyond the deformation's own
    assert result.num_frames == FRAMES
    # the template is frame 0 itself: its rigid fit is settled, so the global matching is left out
    assert result.first_frame_global_matching == {"skipped": "settled", "kept": "first", "guided_solve": False}
    assert all(f.vertices.shape == bar.vertices.shape for f in result.frames)
    assert all(f.target_points.shape == bar.vertices.shape and f.weights.shape == (len(bar.vertices),)
               for f in result.frames)
    m = len(result.node_rest)
    assert result.node_trajectories.shape == (FRAMES, m, 3)
    assert all(np.isfinite(f.energies["total"]) for f in result.frames)
    # progress counts frames: one "track" record per frame after the first, in order
    tracked = [r.frame for r in records if r.stage == "track"]
    assert tracked == list(range(1, FRAMES))
    assert records[-1].stage == "finalize" and records[-1].fraction == 1.0
    fractions = [r.fraction for r in records]
    assert fractions == sorted(fractions)


def test_progress_shares_and_timings_name_the_stages(clean_result):
    """Each stage reports within its share of the fraction (solver.sequence.progress), and the timings hold every
    stage's wall time, the process time of the first frame (with what came before it), the tracking, the refinement
    and the whole, and the tracking's and refinement's counts."""
    from solver.sequence.progress import FIRST_END, TRACK_END, TRACK_SPAN
    result, records = clean_result
    first = [r.fraction for r in records if r.stage == "first"]
    assert first and 0.0 <= min(first) and max(first) <= FIRST_END
    track = [r.fraction for r in records if r.stage == "track"]
    assert track == pytest.approx([FIRST_END + TRACK_SPAN * t / (FRAMES - 1) for t in range(1, FRAMES)])
    refine = [r.fraction for r in records if r.stage == "refine"]
    assert refine and TRACK_END < min(refine) and max(refine) < 1.0
    assert [r.stage for r in records].index("track") > [r.stage for r in records].index("first")
    timings = result.timings
    stages = ["validate", "urshape", "first_frame", "tracking", "refine", "finalize"]
    cpu = ["cpu_first_frame", "cpu_tracking", "cpu_refine", "cpu_total"]
    counts = ["tracking_refits", "tracking_solves", "tracking_factorizations", "tracking_cg_iterations",
              "refine_passes", "refine_block_factorizations", "refine_cg_iterations"]
    assert set(stages + cpu + counts) <= set(timings)
    assert all(timings[k] >= 0 for k in stages + cpu)
    parts = timings["cpu_first_frame"] + timings["cpu_tracking"] + timings["cpu_refine"]
    assert parts <= timings["cpu_total"] * (1 + 1e-9) + 1e-9
    assert timings["refine_passes"] == len(result.energy_history)


def test_the_stages_run_alone_give_register_sequences_tracking(bar, truth, clean_result):
    """PreparedSequence, register_first_frame and a Tracker fed frame by frame: the tracked vertices of
    register_sequence (keep_tracking), bit for bit, one TrackedFrame per frame."""
    from solver.geometry import as_surface
    from solver.sequence.first_frame import register_first_frame
    from solver.sequence.parallel import Helper
    from solver.sequence.prepared import PreparedSequence
    from solver.sequence.tracker import Tracker
    result, _ = clean_result
    params = solver.SequenceParams(keep_tracking=True)
    surfaces = [as_surface(trimesh.Trimesh(v, bar.faces, process=False)) for v in truth]
    prepared = PreparedSequence(as_surface(bar), surfaces, None, params)
    first = register_first_frame(prepared, params.registration, in_frame0_pose=False)
    tracker = Tracker(first.source, first.graph, params, prepared.landmarks, first.target, first.transforms,
                      first.iterations, prepared.num_frames)
    with Helper() as helper:            # as register_sequence's tracking: each step's terms on two threads
        reports = [tracker.track(prepared.target(t), helper) for t in range(1, FRAMES)]
    assert [r.index for r in reports] == list(range(1, FRAMES))
    assert [r.steps for r in reports] == [f.iterations for f in result.frames[1:]]
    assert tracker.counts()["tracking_refits"] == sum(r.refit for r in reports) == result.timings["tracking_refits"]
    graph, frame = first.graph, prepared.frame
    for transforms, kept in zip(tracker.transforms, result.frames):
        moved = frame.back(transforms.apply(first.source.points, graph.point_nodes, graph.point_weights))
        np.testing.assert_array_equal(moved, kept.tracked_vertices)


def test_node_trajectories_follow_the_deformation(bar, truth, clean_result):
    result, _ = clean_result
    # a node sits on a template vertex: its trajectory stays close to that vertex's true path
    idx = np.array([int(np.argmin(np.linalg.norm(bar.vertices - g, axis=1))) for g in result.node_rest])
    diag = np.linalg.norm(bar.vertices.max(0) - bar.vertices.min(0))
    for t, g in enumerate(truth):
        off = np.linalg.norm(result.node_trajectories[t] - g[idx], axis=1) / diag * 100
        assert np.median(off) < 0.5


def test_refinement_fills_in_cropped_frames(bar, truth):
    frames = [crop(trimesh.Trimesh(v, bar.faces, process=False), 0.6) if t % 2 else
              trimesh.Trimesh(v, bar.faces, process=False) for t, v in enumerate(truth)]
    # the joint refinement alone (no causal prior while tracking): measured 0.81 refined vs 1.14 tracked
    result = solver.register_sequence(bar, frames, solver.SequenceParams(keep_tracking=True, causal_prior=False))
    refined, tracked = _errors(result, truth).mean(), _errors(result, truth, tracked=True).mean()
    assert refined < 0.85 * tracked, (refined, tracked)
    assert refined < 1.2
    # the defaults (causal prior while tracking, then the refinement): measured 0.17 %
    result = solver.register_sequence(bar, frames)
    assert _errors(result, truth).mean() < 0.5


def test_refinement_is_better_than_tracking_on_noisy_frames(bar, truth):
    frames = [add_noise(resample(trimesh.Trimesh(v, bar.faces, process=False), 3 * len(v), seed=t), 0.01, seed=t)
              for t, v in enumerate(truth)]
    result = solver.register_sequence(bar, frames, solver.SequenceParams(keep_tracking=True))
    refined, tracked = _errors(result, truth).mean(), _errors(result, truth, tracked=True).mean()
    assert refined < tracked, (refined, tracked)
    assert refined < 2.5


def test_residual_noise_is_the_robust_sigma_of_plane_offsets():
    rng = np.random.default_rng(0)
    count, sigma = 20000, 0.01
    nodes = np.zeros((1, 3))
    flat = np.c_[rng.uniform(-1, 1, (count, 2)), np.zeros(count)]
    offsets = rng.normal(scale=sigma, size=count)
    offsets[:500] = 1.0                                           # 2.5 % outliers: they move the median little
    plane_weight = np.ones(count)
    plane_weight[500:1000] = 0.0                                  # point-to-point pairs only: they do not count
    point_weight = np.zeros(count)
    point_weight[500:1000] = 1.0
    offsets[500:1000] = 5.0
    term = PointPairTerm(flat + offsets[:, None] * [0.0, 0.0, 1.0], np.zeros((count, 1), dtype=np.int64),
                         np.ones((count, 1)), np.arange(count), flat + rng.uniform(-1, 1, (count, 1)) * [1.0, 1.0, 0.0],
                         np.tile([0.0, 0.0, 1.0], (count, 1)), plane_weight, point_weight, 1)
    identity = NodeTransforms(nodes, np.eye(3)[None], np.zeros((1, 3)))
    np.testing.assert_allclose(term.plane_offsets(identity), offsets, atol=1e-12)
    plane = plane_weight > 0
    assert residual_noise(term, identity) == pytest.approx(MAD_TO_SIGMA * np.median(np.abs(offsets[plane])), rel=1e-12)
    assert residual_noise(term, identity) == pytest.approx(sigma, rel=0.06)
    assert stiffness_for_noise(0.1, 0.0) == stiffness_for_noise(0.1, NOISE_CLEAN) == 0.1
    assert stiffness_for_noise(0.1, 0.5 * (NOISE_CLEAN + NOISE_NOISY)) == pytest.approx(0.05 * (1 + NOISE_MAX_FACTOR))
    assert stiffness_for_noise(0.1, NOISE_NOISY) == pytest.approx(0.1 * NOISE_MAX_FACTOR)
    assert stiffness_for_noise(0.1, 1.0) == pytest.approx(0.1 * NOISE_MAX_FACTOR)
    assert stiffness_for_noise(0.5, 1.0) == 1.0            # not past ROBUST_ARAP_MAX_STIFFNESS (robust refinement)
    assert stiffness_for_noise(2.0, 1.0) == pytest.approx(2.0 * NOISE_MAX_FACTOR)


def test_frame_stiffness_follows_the_noise_of_the_frames(bar, truth, clean_result):
    """Clean frames keep stiffness_end; noisy point clouds get a stiffer graph, and a better result for it
    (measured on this bar, 0.5 % noise: 0.818 % with stiffness_end 0.1, 0.673 with the 0.3 chosen)."""
    result, _ = clean_result
    diag = float(np.linalg.norm(np.ptp(bar.vertices, axis=0)))
    assert result.frame_stiffness == pytest.approx(solver.RegistrationParams().stiffness_end)
    assert np.isnan(result.frame_noise)     # 642-vertex frames on a 273-node graph: too few points per node to tell
    assert result.metrics()["frame_stiffness"] == result.frame_stiffness
    frames = [add_noise(resample(trimesh.Trimesh(v, bar.faces, process=False), 3 * len(v), seed=t), 0.005, seed=t)
              for t, v in enumerate(truth)]
    adaptive = solver.register_sequence(bar, frames)
    assert 0.003 * diag < adaptive.frame_noise < 0.005 * diag
    assert adaptive.frame_stiffness == pytest.approx(0.1 * NOISE_MAX_FACTOR)
    fixed = solver.register_sequence(bar, frames, solver.SequenceParams(noise_stiffness=False))
    assert fixed.frame_stiffness == pytest.approx(0.1)
    assert _errors(adaptive, truth).mean() < 0.9 * _errors(fixed, truth).mean()
    chosen = solver.register_sequence(bar, frames[:3], solver.SequenceParams(tracking_stiffness=0.5,
                                                                             refine_iterations=0))
    assert chosen.frame_stiffness == 0.5
    # clean points resampled from the surface (measured sigma 0.0006 of the diagonal) count as clean
    clean_points = [resample(trimesh.Trimesh(v, bar.faces, process=False), 3 * len(v), seed=t)
                    for t, v in enumerate(truth[:3])]
    resampled = solver.register_sequence(bar, clean_points, solver.SequenceParams(refine_iterations=0))
    assert 0 < resampled.frame_noise < NOISE_CLEAN * diag
    assert resampled.frame_stiffness == pytest.approx(0.1)
    # no template: frame 0 is the template, so the noise is measured on frame 1's fit (its offsets hold the noise of
    # both noisy surfaces) and the stiffness raised from frame 2 on (measured 0.0030 x diagonal, 0.245); without the
    # fused template, which the motion of frame 2 changes, so frames 0 and 1 can be compared
    untemplated = solver.register_sequence(None, frames[:3], solver.SequenceParams(refine_iterations=0,
                                                                                   fuse_template="off"))
    assert 0.002 * diag < untemplated.frame_noise < 0.004 * diag
    assert 0.15 < untemplated.frame_stiffness < 0.1 * NOISE_MAX_FACTOR
    kept = solver.register_sequence(None, frames[:3], solver.SequenceParams(refine_iterations=0, fuse_template="off",
                                                                             noise_stiffness=False))
    assert kept.frame_noise == untemplated.frame_noise and kept.frame_stiffness == pytest.approx(0.1)
    for t in (0, 1):         # fit at stiffness_end either way; the raised stiffness fits frame 2
        np.testing.assert_array_equal(untemplated.frames[t].vertices, kept.frames[t].vertices)
    assert np.abs(untemplated.frames[2].vertices - kept.frames[2].vertices).max() > 1e-4 * diag
    # frames 0 and 1 report their energies at the raised stiffness too (their ARAP terms rebuilt)
    assert untemplated.frames[1].energies["arap"] != kept.frames[1].energies["arap"]
    clean = solver.register_sequence(None, clean_points, solver.SequenceParams(refine_iterations=0))
    assert 0 <= clean.frame_noise < NOISE_CLEAN * diag and clean.frame_stiffness == pytest.approx(0.1)
    # one frame and no template: nothing to measure (NaN, null in the metrics' JSON)
    single = solver.register_sequence(None, frames[:1])
    assert np.isnan(single.frame_noise) and single.frame_stiffness == pytest.approx(0.1)
    # about a node per point: the fit would follow the noise, so it is not measured
    sphere = trimesh.creation.icosphere(3)
    sparse_frames = [add_noise(sphere.vertices * [1 + 0.05 * t, 1, 1], 0.005, seed=t) for t in range(3)]
    dense_graph = solver.register_sequence(None, sparse_frames, solver.SequenceParams(refine_iterations=0))
    assert dense_graph.node_trajectories.shape[1] > len(sphere.vertices) / MIN_POINTS_PER_NODE
    assert np.isnan(dense_graph.frame_noise) and dense_graph.frame_stiffness == pytest.approx(0.1)


def test_robust_refinement_bends_at_the_joint(bar):
    """An elbow bending over 6 frames (rigid arms, a short joint): the least-squares refinement spreads the bend
    and makes the tracked frames worse (measured 0.396 % tracked -> 0.442 refined, worst frame 1.30); the robust
    one (the default, refine_robust_arap) concentrates it: 0.302 %, worst frame 1.05."""
    truth = [elbow(bar.vertices, a) for a in np.linspace(0.0, 1.2, 6)]
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth]
    runs = {robust: solver.register_sequence(bar, frames, solver.SequenceParams(keep_tracking=True,
                                                                                 refine_robust_arap=robust))
            for robust in (True, False)}
    robust, plain = (_errors(runs[k], truth).mean() for k in (True, False))
    tracked = _errors(runs[True], truth, tracked=True).mean()
    assert robust < 0.8 * plain and robust < 0.9 * tracked and robust < 0.36, (robust, plain, tracked)


def test_no_template_takes_the_first_frame_and_direct_equals_pcg(bar, truth):
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[:3]]
    results = [solver.register_sequence(None, frames, {"refine_iterations": 1, "refine_solver": method})
               for method in ("direct", "pcg")]
    np.testing.assert_allclose(results[0].template_vertices, bar.vertices)
    for a, b in zip(results[0].frames, results[1].frames):
        np.testing.assert_allclose(a.vertices, b.vertices, atol=1e-6 * 4)
    assert max(_errors(results[1], truth[:3])) < 0.3


def _stretch(v: np.ndarray, factor: float) -> np.ndarray:
    """Stretch along x by `factor` about the centre, and bend slightly (a non-isometric motion)."""
    c = v.mean(axis=0)
    out = (v - c) * np.array([factor, 1.0, 1.0]) + c
    return bend(out, 0.1 * (factor - 1.0) / 0.3)


def test_pose_arap_follows_a_growing_stretch_without_drift(bar):
    # the bar stretches by up to 30 % along x; ARAP against the template alone resists that
    truth = [bar.vertices.copy()] + [_stretch(bar.vertices, 1.0 + 0.06 * t) for t in range(1, FRAMES)]
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth]
    errs = {}
    for share in (0.0, 0.5):
        result = solver.register_sequence(bar, frames, {"pose_stiffness_share": share, "refine_iterations": 1,
                                                        "refine_stretch": "off"})     # the tracking's share alone
        errs[share] = _errors(result, truth)
    # measured: template ARAP only 0.56 % mean, growing to 1.89 % in the last frame; half on the pose
    # (tracking; the refinement pass keeps the template ARAP) 0.32 % mean, 0.37 % in frame 1, 0.43 % in the last
    assert errs[0.5][-1] < 0.5 * errs[0.0][-1], errs
    assert errs[0.5].mean() < errs[0.0].mean(), errs
    assert errs[0.5].max() < 0.6, errs
    assert errs[0.5][-1] < errs[0.5][1] + 0.2, errs            # no growth over the sequence
    assert set(result.frames[-1].energies) >= {"data", "arap", "trajectory", "total"}


def test_landmarks_and_input_checks(bar, truth):
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[:3]]
    idx = np.array([0, 10, 100, 200])
    pts = np.stack([g[idx] for g in truth[:3]])
    pts[1, 0] = np.nan                                              # a landmark missing in one frame
    result = solver.register_sequence(bar, frames, {"refine_iterations": 1}, landmarks=(idx, pts))
    assert "landmarks" in result.frames[0].energies
    with pytest.raises(InvalidLandmarksError):
        solver.register_sequence(bar, frames, landmarks=(idx, pts[:2]))
    with pytest.raises(InvalidLandmarksError):
        solver.register_sequence(bar, frames, landmarks=(np.array([0, 10, 100, 10**6]), pts))
    for bad in (np.inf, 1e300):                                     # not a missing landmark: an error
        wrong = pts.copy()
        wrong[2, 1, 0] = bad
        with pytest.raises(InvalidLandmarksError, match="landmark target points"):
            solver.register_sequence(bar, frames, landmarks=(idx, wrong))
    with pytest.raises(InvalidGeometryError):
        solver.register_sequence(bar, [])
    for single in (frames[0], truth[0]):                           # one geometry, not a list of frames
        with pytest.raises(InvalidGeometryError, match="frames"):
            solver.register_sequence(bar, single)
    with pytest.raises(InvalidGeometryError):
        solver.register_sequence(bar, [frames[0], np.zeros((2, 3))])
    with pytest.raises(pydantic.ValidationError):
        solver.SequenceParams(unknown_field=1)


def test_progress_may_cancel(bar, truth):
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[:4]]

    class Stop(Exception):
        pass

    def progress(record):
        if record.stage == "track" and record.frame == 2:
            raise Stop

    with pytest.raises(Stop):
        solver.register_sequence(bar, frames, progress=progress)


def test_hierarchical_urshape_fills_a_part_the_first_frame_lacks(bar, truth):
    # frame 0 lacks the bar's far end (x > cut); frames 1 and 2 are whole
    frames = [crop(trimesh.Trimesh(truth[0], bar.faces, process=False), 0.75)] + \
             [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[1:3]]
    quick = {"stiffness_stages": 3, "max_iterations": 8}
    params = {"urshape": True, "urshape_method": "hierarchical", "refine_iterations": 1, "registration": quick}
    stages = []
    result = solver.register_sequence(None, frames, params, progress=lambda p: stages.append((p.stage, p.frame)))
    # the urshape's two merges (frames 0+1, then that with 2) report their steps, before frame 0's registration
    merging = [frame for stage, frame in stages if stage == "urshape"]
    assert merging[0] == 0 and merging[-1] == 1 and merging == sorted(merging)
    assert [stage for stage, _ in stages].index("first") == len(merging)

    class Stop(Exception):
        pass

    def stop_while_merging(p):
        if p.stage == "urshape" and p.frame == 1:
            raise Stop

    with pytest.raises(Stop):           # a cancel reaches the urshape's registrations
        solver.register_sequence(None, frames, params, progress=stop_while_merging)
    first = len(frames[0].vertices)
    assert len(result.template_vertices) > first
    np.testing.assert_allclose(result.template_vertices[:first], frames[0].vertices)   # frame 0 kept as it is
    assert (result.template_origin[:first, 0] == 0).all() and (result.template_origin[first:, 0] > 0).all()
    # the urshape, deformed into frame 2, covers the whole bar: every true vertex has a template point near it
    from scipy.spatial import cKDTree
    diag = np.linalg.norm(truth[2].max(0) - truth[2].min(0))
    covered, _ = cKDTree(result.frames[2].vertices).query(truth[2])
    assert covered.max() / diag < 0.05
    alone, _ = cKDTree(frames[0].vertices).query(truth[0])     # the first frame alone leaves the end uncovered
    assert alone.max() / diag > 0.1
    _frame0_points_stay(result, frames[0], diag)


@pytest.mark.parametrize("method", ["grown", "hierarchical"])
def test_an_urshape_is_not_pulled_off_frame_0_by_the_parts_frame_0_lacks(bar, truth, method):
    """Point clouds, frame 0 missing 45 % of the bar: the urshape stays in frame 0's pose (before, the rigid
    pre-alignment onto frame 0 moved it by 4 % of the diagonal, and frame 0's own points never came back)."""
    keep = truth[0][:, 0] < np.quantile(truth[0][:, 0], 0.55)
    frames = [truth[0][keep]] + [v for v in truth[1:5]]
    params = {"urshape": True, "urshape_method": method, "refine_iterations": 1,
              "registration": {"stiffness_stages": 3, "max_iterations": 8}}
    result = solver.register_sequence(None, frames, params)
    diag = np.linalg.norm(truth[0].max(0) - truth[0].min(0))
    _frame0_points_stay(result, trimesh.PointCloud(frames[0]), diag)


def _frame0_points_stay(result, frame0, diag):
    """An urshape is in frame 0's pose: frame 0's own points land on themselves in frame 0; onto a point-cloud frame
    0 there is no rigid pre-alignment (the parts frame 0 lacks pulled it 4 % of the diagonal off)."""
    if isinstance(frame0, trimesh.PointCloud):
        np.testing.assert_array_equal(result.rigid_transform, np.eye(4))
    first = len(frame0.vertices)
    off = np.linalg.norm(result.frames[0].vertices[:first] - frame0.vertices, axis=1).mean() / diag * 100
    assert off < 0.3, off


def test_rigid_carry_moves_points_with_their_neighbourhood():
    from solver.sequence.urshape import rigid_carry
    rng = np.random.default_rng(3)
    start = rng.normal(size=(200, 3))
    rot, shift = rodrigues(np.array([[0.3, -1.2, 0.7]]))[0], np.array([0.5, -2.0, 1.0])
    queries = rng.normal(size=(30, 3)) * 1.5                      # also outside the points' hull
    np.testing.assert_allclose(rigid_carry(queries, start, start @ rot.T + shift), queries @ rot.T + shift,
                               atol=1e-10)
    assert rigid_carry(np.zeros((0, 3)), start, start).shape == (0, 3)


def test_grown_urshape_takes_a_missing_part_from_the_first_frame_showing_it(bar, truth):
    """urshape_method 'grown': frame 0 lacks the bar's far end, frames 1-3 are whole; the part comes from frame 1,
    carried back through the tracking and registered onto frame 0 (measured: 1.3 % of the diagonal from its true
    place in frame 0's pose, the bar's end bent further than the rest), and the grown template covers the whole bar
    in every frame."""
    from scipy.spatial import cKDTree
    frames = [crop(trimesh.Trimesh(truth[0], bar.faces, process=False), 0.75)] + \
             [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[1:4]]
    params = {"urshape": True, "urshape_method": "grown", "refine_iterations": 1,
              "registration": {"stiffness_stages": 3, "max_iterations": 8}}
    stages = []
    result = solver.register_sequence(None, frames, params, progress=lambda p: stages.append(p.stage))
    first = len(frames[0].vertices)
    template, origin = result.template_vertices, result.template_origin
    assert len(template) > first
    np.testing.assert_allclose(template[:first], frames[0].vertices)
    assert (origin[:first, 0] == 0).all() and (origin[first:, 0] == 1).all()
    diag = np.linalg.norm(truth[0].max(0) - truth[0].min(0))
    placed = np.linalg.norm(template[first:] - truth[0][origin[first:, 1]], axis=1) / diag * 100
    assert placed.mean() < 2.0, placed.mean()
    for f, g in zip(result.frames, truth):
        covered, _ = cKDTree(f.vertices).query(g)
        assert covered.max() / diag < 0.05
    assert stages[0] == "urshape" and "first" in stages and stages.index("first") > stages.index("urshape")
    _frame0_points_stay(result, frames[0], diag)


@pytest.mark.parametrize("method", ["grown", "hierarchical"])
def test_an_urshape_leaves_out_the_outliers_of_a_point_cloud_frame(bar, truth, method):
    """Frame 0 lacks the bar's end; frame 1 is a point cloud with 40 gross outliers around the bar. The end is
    added, the outliers are not: every template point lies near the true bar (without the outlier test both methods
    took outliers, the farthest 48 % of the diagonal off the bar)."""
    from scipy.spatial import cKDTree
    rng = np.random.default_rng(7)
    diag = np.linalg.norm(truth[1].max(0) - truth[1].min(0))
    center = truth[1].mean(0)
    directions = rng.normal(size=(40, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    outliers = center + directions * diag * rng.uniform(0.4, 0.6, size=(40, 1))
    frames = [crop(trimesh.Trimesh(truth[0], bar.faces, process=False), 0.75),
              trimesh.PointCloud(np.vstack([truth[1], outliers]))] + \
             [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[2:4]]
    params = {"urshape": True, "urshape_method": method, "refine_iterations": 0,
              "registration": {"stiffness_stages": 3, "max_iterations": 8}}
    result = solver.register_sequence(None, frames, params)
    first = len(frames[0].vertices)
    template = result.template_vertices
    assert len(template) > first + 20                                          # the bar's end came in
    off, _ = cKDTree(truth[0]).query(template)
    assert off.max() / diag < 0.05, off.max() / diag                            # and nothing far from the bar
    assert not np.isin(result.template_origin[first:, 1], np.arange(len(truth[1]), len(truth[1]) + 40)).any()


def test_a_grown_urshape_of_complete_frames_is_the_first_frame(bar, truth):
    """Nothing is missing from frame 0: the tracking's small errors are not taken for missing parts (points are
    added only where they are far from the template in its own pose too), so the template is frame 0's mesh."""
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[:4]]
    result = solver.register_sequence(None, frames, {"urshape": True, "refine_iterations": 0,
                                                     "registration": {"stiffness_stages": 3, "max_iterations": 8}})
    np.testing.assert_allclose(result.template_vertices, truth[0])
    np.testing.assert_array_equal(result.template_faces, bar.faces)


def test_urshape_conflicts_are_refused_before_any_work(bar, truth):
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[:3]]
    with pytest.raises(InvalidGeometryError, match="urshape"):
        solver.register_sequence(bar, frames, {"urshape": True})
    landmarks = (np.array([0, 1]), np.zeros((3, 2, 3)))
    with pytest.raises(InvalidLandmarksError, match="urshape"):
        solver.register_sequence(None, frames, {"urshape": True}, landmarks=landmarks)
    with pytest.raises(InvalidLandmarksError):                       # checked before frame 0's registration
        solver.register_sequence(None, frames, None, landmarks=(np.array([0]), np.zeros((2, 1, 3))),
                                 progress=lambda p: pytest.fail("no work before the landmarks are checked"))


def test_gross_outliers_in_frame_0_do_not_collapse_the_graph(bar, truth):
    """No template, frame 0 a point cloud with 3 points far off: the graph is sized by the inliers (it had 2 nodes
    and 0.5-1.5 % errors on frames 1-3), and the bar is tracked as without them."""
    diag = np.linalg.norm(truth[0].max(0) - truth[0].min(0))
    far = truth[0].mean(0) + np.array([[30.0, 0, 0], [30.0, 1, 0], [30.0, 0, 1]]) * diag
    frames = [np.vstack([truth[0], far])] + list(truth[1:4])
    quick = {"refine_iterations": 1, "registration": {"stiffness_stages": 3, "max_iterations": 8}}
    clean = solver.register_sequence(None, list(truth[:4]), quick)
    result = solver.register_sequence(None, frames, quick)
    assert result.node_rest.shape[0] >= 0.9 * clean.node_rest.shape[0]
    n = len(truth[0])
    for f, c, g in zip(result.frames, clean.frames, truth):
        assert np.linalg.norm(f.vertices[:n] - g, axis=1).mean() / diag < 2 * np.linalg.norm(
            c.vertices - g, axis=1).mean() / diag + 0.002
