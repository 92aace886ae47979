"""The stretch refinement of sequences (solver.sequence.elastic): all frames again with affine nodes, kept when the
elastic motion covers the frames clearly better.

A bumpy bar that thickens unevenly along its length while it bends, its cross-section up to 1.5x at one end by the
last frame (the ARAP motion cannot follow it), against the bar moved rigidly, as noisy point clouds (the elastic
motion covers them no better). Ground truth: template vertex i is vertex i of every frame. Bounds from measured
values with a margin (in the comments).
"""
import numpy as np
import pytest
import trimesh

import solver
from solver.affine import AffineNodeTransforms
from solver.deformation import rodrigues
from solver.graph import build_graph
from solver.sequence.elastic import AffineSequenceTransforms, AffineTrajectoryTerm, score_ratio
from solver.sequence.fuse import pull_back

from .shapes import add_noise, bend, bumpy_bar, error_percent

FRAMES = 6


def inflate(v: np.ndarray, amount: float) -> np.ndarray:
    """The cross-section (y, z) scaled by 1 + amount x_n, x_n in [0, 1] from the bar's left end to its right."""
    x = v[:, 0]
    xn = (x - x.min()) / (x.max() - x.min())
    out = v.copy()
    out[:, 1:] *= (1 + amount * xn)[:, None]
    return out


@pytest.fixture(scope="module")
def bar():
    return bumpy_bar(3)


@pytest.fixture(scope="module")
def stretching(bar):
    return [bend(inflate(bar.vertices, 0.5 * a), 0.3 * a) if a > 0 else bar.vertices.copy()
            for a in np.linspace(0.0, 1.0, FRAMES)]


@pytest.fixture(scope="module")
def moving(bar):
    def rigid(v, a):
        return v @ rodrigues(np.array([[0.1 * a, 0.2 * a, 0.6 * a]]))[0].T + np.array([0.3, -0.2, 0.1]) * a
    return [rigid(bar.vertices, a) for a in np.linspace(0.0, 1.0, FRAMES)]


def _run(bar, truth, mode, noise=None):
    if noise is None:
        frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth]
    else:
        frames = [trimesh.PointCloud(add_noise(v, noise, seed=10 + t)) for t, v in enumerate(truth)]
    return solver.register_sequence(bar, frames, {"refine_stretch": mode})


def _mean_error(result, truth) -> float:
    return float(np.mean([error_percent(f.vertices, g).mean() for f, g in zip(result.frames, truth)]))


def test_a_stretching_sequence_keeps_the_elastic_motion_and_its_error_drops(bar, stretching):
    auto, off = _run(bar, stretching, "auto"), _run(bar, stretching, "off")
    report = auto.metrics()["stretch"]
    assert report["kept"] == "elastic" and report["passes"] >= 2
    assert report["window_ratio"] < 0.95 and report["first_pass_ratio"] < 0.95
    assert report["score_elastic"] < 0.8 * report["score_arap"]
    retrack = report["retrack"]          # tracked again with more ARAP against the previous pose, the better kept
    assert retrack["pose_stiffness_share"] == 0.8 and retrack["stretch"]["kept"] == "elastic"
    assert isinstance(retrack["kept"], bool) and "retrack" in auto.timings
    assert off.metrics()["stretch"] == {"kept": "arap", "passes": 0}
    assert "stretch" in auto.timings and "cpu_stretch" in auto.timings and "stretch" not in off.timings
    assert "elastic" in auto.frames[-1].energies and "arap" not in auto.frames[-1].energies
    trajectory = sum(f.energies["trajectory"] for f in auto.frames)      # the affine trajectory terms' energy
    assert trajectory > 0 and np.isfinite(trajectory)
    # measured: 0.132 -> 0.072 % mean, the last frame 0.159 -> 0.027 %
    assert _mean_error(auto, stretching) < 0.7 * _mean_error(off, stretching)
    assert error_percent(auto.frames[-1].vertices, stretching[-1]).mean() < 0.7 * error_percent(
        off.frames[-1].vertices, stretching[-1]).mean()


def test_a_sequence_that_does_not_stretch_stops_at_the_window_with_the_same_result(bar, moving):
    """The elastic pass on the last frames alone covers them no better: no joint pass runs, the ARAP motion stays."""
    auto, off = _run(bar, moving, "auto", noise=0.005), _run(bar, moving, "off", noise=0.005)
    report = auto.metrics()["stretch"]
    assert report["kept"] == "arap" and report["passes"] == 0 and report["window_ratio"] >= 0.95, report
    assert report["first_pass_ratio"] is None
    assert "retrack" not in report and "retrack" not in auto.timings and "stretch_window" in auto.timings
    for a, b in zip(auto.frames, off.frames):
        np.testing.assert_array_equal(a.vertices, b.vertices)
    assert auto.energy_history == off.energy_history


def test_a_short_sequence_that_does_not_stretch_stops_after_one_pass(bar, moving):
    """Three frames are no more than the window: the first joint pass decides (measured: its ratio 1.05 on the
    six frames)."""
    auto = _run(bar, moving[:3], "auto", noise=0.005)
    report = auto.metrics()["stretch"]
    assert report["window_ratio"] is None
    assert report["kept"] == "arap" and report["passes"] == 1 and report["first_pass_ratio"] >= 0.95, report


def test_on_keeps_the_elastic_motion_unmeasured(bar, moving):
    on, off = _run(bar, moving, "on"), _run(bar, moving, "off")
    report = on.metrics()["stretch"]
    assert report["kept"] == "elastic" and report["score_arap"] is None and report["first_pass_ratio"] is None
    assert "retrack" not in report                  # 'on' keeps the elastic motion of the first tracking
    # a rigid motion stays as well fitted (measured: 0.0131 % against ARAP's 0.0120 %)
    assert _mean_error(on, moving) < 1.25 * _mean_error(off, moving)


def test_fuse_rounds_after_a_kept_elastic_motion_refine_it_elastically(bar, moving):
    """Without a template on noisy frames, fuse_rounds 2 refines the kept elastic motion again on the fused template
    (its own passes, kept as they are) before the second fit."""
    noisy = [trimesh.PointCloud(add_noise(v, 0.005, seed=20 + t)) for t, v in enumerate(moving)]
    once = solver.register_sequence(None, noisy, {"refine_stretch": "on", "fuse_template": "on"})
    twice = solver.register_sequence(None, noisy, {"refine_stretch": "on", "fuse_template": "on", "fuse_rounds": 2})
    assert once.fused_template is not None and twice.fused_template is not None
    assert twice.metrics()["stretch"]["kept"] == "elastic"
    assert len(twice.energy_history) > len(once.energy_history)
    assert not np.allclose(twice.fused_template, once.fused_template)


def test_the_affine_trajectory_term_is_linear_with_its_jacobian():
    """r(x + δ) - r(x) = J δ exactly (the term is linear); the residuals are the second and first differences in time
    of the translations and of the matrices times the spacing."""
    rng = np.random.default_rng(3)
    frames, nodes, spacing = 4, 5, 0.2
    positions = rng.normal(size=(nodes, 3))
    seq = AffineSequenceTransforms([AffineNodeTransforms(positions, np.eye(3) + 0.1 * rng.normal(size=(nodes, 3, 3)),
                                                         rng.normal(size=(nodes, 3))) for _ in range(frames)])
    term = AffineTrajectoryTerm(frames, nodes, acceleration_weight=0.5, velocity_weight=0.1, spacing=spacing)
    step = 1e-3 * rng.normal(size=12 * nodes * frames)
    np.testing.assert_allclose(term.residuals(seq.updated(step)) - term.residuals(seq), term.jacobian @ step,
                               atol=1e-12)
    r = term.residuals(seq)
    t = np.stack([f.translations for f in seq.frames])
    a = np.stack([f.matrices.reshape(nodes, 9) for f in seq.frames])
    acceleration = np.concatenate([(a[2:] - 2 * a[1:-1] + a[:-2]) * spacing, t[2:] - 2 * t[1:-1] + t[:-2]], axis=2)
    velocity = np.concatenate([(a[1:] - a[:-1]) * spacing, t[1:] - t[:-1]], axis=2)
    expected = np.concatenate([np.sqrt(0.5 / nodes) * acceleration.reshape(-1),
                               np.sqrt(0.1 / nodes) * velocity.reshape(-1)])
    np.testing.assert_allclose(r, expected, atol=1e-12)
    hess, grad, energy = term.normal_equations(seq)
    np.testing.assert_allclose(energy, r @ r)
    np.testing.assert_allclose(grad, term.jacobian.T @ r, atol=1e-12)
    # each frame's share: every row split evenly over the frames its stencil touches; the shares sum to r·r
    share = term.per_frame_energy(seq)
    np.testing.assert_allclose(share.sum(), r @ r)
    rows = acceleration.reshape(frames - 2, -1) ** 2 * 0.5 / nodes
    expected_first = rows[0].sum() / 3 + (velocity.reshape(frames - 1, -1)[0] ** 2).sum() * 0.1 / nodes / 2
    np.testing.assert_allclose(share[0], expected_first)


def test_pull_back_inverts_an_affine_motion():
    """With affine nodes the fused template's pull-back uses the inverse matrix: p = x + A⁻¹ (q - f(x))."""
    rng = np.random.default_rng(0)
    points = rng.normal(size=(400, 3))
    graph = build_graph(points, None, 0.5, None, 4)
    a = np.array([[1.3, 0.2, 0.0], [-0.1, 0.8, 0.3], [0.0, 0.1, 1.1]])
    b = np.array([0.4, -1.0, 2.0])            # x -> A x + b at every node: t_j = A g_j + b - g_j
    transforms = AffineNodeTransforms(graph.nodes, np.tile(a, (graph.num_nodes, 1, 1)),
                                      graph.nodes @ a.T + b - graph.nodes)
    offsets = rng.normal(scale=0.01, size=points.shape)
    data = (points + offsets) @ a.T + b
    back = pull_back(points, graph, transforms, data, max_distance=1.0)
    np.testing.assert_allclose(back, points + offsets, atol=1e-10)


def test_the_stretch_passes_are_reported_as_progress(bar, stretching):
    records = []
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in stretching]
    result = solver.register_sequence(bar, frames, {"refine_stretch": "auto"}, progress=records.append)
    stretch = [r for r in records if r.stage == "stretch"]
    assert len(stretch) == result.metrics()["stretch"]["passes"] >= 2
    assert [r.stage_name for r in stretch[:2]] == ["stretch refinement pass 1/5", "stretch refinement pass 2/5"]
    stages = [r.stage for r in records]
    assert stages.index("stretch") > max(i for i, s in enumerate(stages) if s == "refine")
    again = [r.stage_name for r in records if r.stage == "retrack"]
    assert "tracking again for the stretch, tracking frame 2/6" in again
    assert any(name.startswith("tracking again for the stretch, stretch refinement pass 1/") for name in again)
    assert stages.index("retrack") > stages.index("stretch") and stages[-1] == "finalize"


def test_zero_scores_count_as_no_gain():
    assert score_ratio(0.0, 0.0) == 1.0 and score_ratio(0.0, 1e-9) == float("inf")
    assert score_ratio(2.0, 1.0) == 0.5
