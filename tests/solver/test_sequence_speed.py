"""The sequence's shortcuts for speed: they must give the results of the long way, or measurably no
worse ones against the ground truth.

- TargetCache: a mesh frame's boundary flags and vertex-face table come from a cache of recent connectivities.
- mesh_boundary_vertices: edges counted by integer keys.
- tracking.settled: a stage of a frame fit ends when the nodes have stopped moving as a whole (noisy frames).
"""
from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import trimesh

import solver
from solver.geometry import Surface
from solver.normals import mesh_boundary_vertices
from solver.sequence import tracking
from solver.sequence.tracking import TargetCache, settled

from .shapes import add_noise, bend, bumpy_bar, crop, error_percent, resample


@pytest.fixture(scope="module")
def bar():
    return bumpy_bar(3)


def test_mesh_boundary_vertices_counts_edges_used_once():
    mesh = trimesh.creation.icosphere(3)
    rng = np.random.default_rng(0)
    faces = mesh.faces[rng.random(len(mesh.faces)) < 0.6]           # holes everywhere
    counts = Counter(tuple(sorted(e)) for f in faces for e in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])))
    expected = np.zeros(len(mesh.vertices), dtype=bool)
    for (a, b), c in counts.items():
        if c == 1:
            expected[[a, b]] = True
    assert 0 < expected.sum() < len(expected)
    np.testing.assert_array_equal(mesh_boundary_vertices(len(mesh.vertices), faces), expected)
    assert not mesh_boundary_vertices(len(mesh.vertices), mesh.faces).any()     # closed
    assert not mesh_boundary_vertices(4, np.zeros((0, 3), dtype=np.int64)).any()


def test_target_cache_keeps_the_full_connectivity_across_cropped_frames(bar, monkeypatch):
    full = [trimesh.Trimesh(bend(bar.vertices, a), bar.faces, process=False) for a in (0.2, 0.4, 0.6, 0.8)]
    frames = [full[0], crop(full[1], 0.7), full[2], crop(full[3], 0.6), full[3]]
    calls = []
    real = tracking.prepare_target
    monkeypatch.setattr(tracking, "prepare_target", lambda *a: calls.append(1) or real(*a))
    cache = TargetCache(solver.SequenceParams())
    reg = solver.SequenceParams().registration
    for frame in frames:
        surface = Surface(np.asarray(frame.vertices), np.asarray(frame.faces))
        got = cache.prepare(surface)
        want = real(surface, reg.normal_neighbors, reg.max_target_points)
        for field in ("points", "normals", "boundary", "usable_index", "faces", "vertex_faces"):
            np.testing.assert_array_equal(getattr(got, field), getattr(want, field), err_msg=field)
        assert got.spacing == want.spacing
        np.testing.assert_array_equal(got.tree.data, want.tree.data)
    # full, crop 1, (full from the cache), crop 2, (full from the cache: crop 1 was evicted, not the full one)
    assert len(calls) == 3
    assert frames[1].vertices.shape != frames[0].vertices.shape


def test_settled_needs_small_motion_and_a_small_energy_drop():
    moved = np.full((100, 3), 1e-4)
    moved[0] = 3e-3                                   # one node jitters (above motion_tolerance), the rest are still
    assert settled(moved, 1.0, 0.995, 1e-3)
    assert not settled(moved, 1.0, 0.98, 1e-3)        # still converging
    assert not settled(10 * moved, 1.0, 0.995, 1e-3)  # still moving
    assert not settled(moved, 1.0, 0.995, None)
    assert not settled(np.zeros((0, 3)), 1.0, 1.0, 1e-3)


@pytest.mark.parametrize("first_frame, margin", [("least squares", 0.02), ("default", 0.05)])
def test_settled_stages_take_fewer_steps_on_noisy_frames_at_little_loss(bar, first_frame, margin):
    """tracking_rms_motion on a noisy bent bar, with the first frame registered by least-squares ARAP (as when the
    rule was tuned; measured 50 -> 48 steps, 0.632 -> 0.624 %, tracked 0.647 %) and by the default robust ARAP
    (measured 50 -> 49 steps, 0.615 -> 0.653 %: on this bar the rule moves the error by up to +0.04 %; on the
    crane, gallop and cow benchmarks by at most 0.003 % or for the better, bench/SEQUENCES.md)."""
    truth = [bend(bar.vertices, a) if a > 0 else bar.vertices.copy() for a in np.linspace(0.0, 0.4, 8)]
    frames = [add_noise(resample(trimesh.Trimesh(v, bar.faces, process=False), 3 * len(v), seed=t), 0.005, seed=t)
              for t, v in enumerate(truth)]
    first = solver.RegistrationParams(arap_robust_strain=None if first_frame == "least squares" else 0.3)
    assert first_frame == "least squares" or first == solver.RegistrationParams()
    runs = {}
    for rms in (None, solver.SequenceParams().tracking_rms_motion):
        # at the stiffness it was tuned at (0.1; the noise-adaptive default would take 0.3 on these frames)
        result = solver.register_sequence(bar, frames, solver.SequenceParams(keep_tracking=True, registration=first,
                                                                             tracking_rms_motion=rms,
                                                                             noise_stiffness=False))
        err = np.mean([error_percent(f.vertices, g).mean() for f, g in zip(result.frames, truth)])
        tracked = np.mean([error_percent(f.tracked_vertices, g).mean() for f, g in zip(result.frames, truth)])
        runs[rms] = (result.timings["tracking_solves"], err, tracked)
    (steps_all, err_all, _), (steps, err, tracked) = runs[None], runs[5e-4]
    assert steps < steps_all, runs
    assert err < err_all + margin, runs
    assert err < tracked < 0.75, runs


def test_refinement_stops_when_the_nodes_stop_moving_as_a_whole():
    from solver.deformation import NodeTransforms
    from solver.sequence.refine import levelled_off
    from solver.sequence.trajectory import SequenceTransforms

    rng = np.random.default_rng(0)
    nodes = rng.normal(size=(200, 3))
    eye = np.broadcast_to(np.eye(3), (200, 3, 3)).copy()
    start = SequenceTransforms([NodeTransforms(nodes, eye, np.zeros((200, 3))) for _ in range(3)])

    def moved(rms, jitter):
        steps = []
        for _ in range(3):
            d = rng.normal(size=(200, 3))
            d *= rms / np.sqrt((d ** 2).sum(axis=1).mean())
            d[0] = jitter                                    # one poorly constrained node
            steps.append(NodeTransforms(nodes, eye, d))
        return SequenceTransforms(steps)

    params = solver.SequenceParams()
    assert params.refine_rms_motion == 3e-4
    # a 5 % energy drop, one node moving 2e-3 (above motion_tolerance 1e-3): only the RMS motion can stop it
    assert levelled_off(start, moved(1e-4, 2e-3), 1.0, 0.95, params)
    assert not levelled_off(start, moved(1e-3, 2e-3), 1.0, 0.95, params)
    assert not levelled_off(start, moved(1e-4, 2e-3), 1.0, 0.95, params.model_copy(update={"refine_rms_motion": None}))
    assert not levelled_off(start, moved(1e-4, 2e-3), 1.0, 0.95, params.model_copy(update={"refine_tolerance": 0.0}))


def test_reused_factor_with_two_slots_goes_back_to_the_older_factor():
    from scipy import sparse

    from solver.reused_factor import ReusedFactor

    rng = np.random.default_rng(3)
    n = 60

    def spd(scale):
        a = rng.normal(size=(n, n)) * scale
        return a @ a.T + n * np.eye(n)

    full, cropped = spd(1.0), spd(1.0) + np.diag(np.r_[np.full(n // 2, 40.0 * n), np.zeros(n - n // 2)])
    counts = {}
    for slots in (1, 2):
        solve = ReusedFactor(tolerance=1e-10, max_iterations=25, slots=slots)
        for kind in ("full", "full", "cropped", "full", "full", "cropped", "full"):
            base = full if kind == "full" else cropped
            matrix = sparse.csr_matrix(base + 0.02 * spd(0.3))
            rhs = rng.normal(size=n)
            np.testing.assert_allclose(matrix @ solve(matrix, rhs), rhs, atol=1e-8)
        counts[slots] = solve.counts["factorizations"]
    # one slot: every switch between the kinds refactors (1 + 4); two: each kind is factored once
    assert counts == {1: 5, 2: 2}, counts


def test_reused_factor_replaces_the_factor_that_failed():
    """A, B, then A2 (near A's diagonal, but A's factor no longer preconditions it): A2's new factor takes A's
    slot and B's stays, so B again needs no factorization (3 in all; evicting B instead gave 4)."""
    from scipy import sparse

    from solver.reused_factor import ReusedFactor

    rng = np.random.default_rng(5)
    n = 60
    a = rng.normal(size=(n, n))
    full = a @ a.T + n * np.eye(n)
    other = full + np.diag(np.r_[np.full(n // 2, 40.0 * n), np.zeros(n - n // 2)])
    shake = rng.normal(size=(n, n)) * 2.5
    shake = np.triu(shake, 1) + np.triu(shake, 1).T                  # symmetric, zero diagonal: same diagonal
    changed = full + shake
    assert np.linalg.eigvalsh(changed).min() > 0
    solve = ReusedFactor(tolerance=1e-10, max_iterations=10, slots=2)
    for matrix in (full, other, changed, other):
        matrix = sparse.csr_matrix(matrix)
        rhs = rng.normal(size=n)
        np.testing.assert_allclose(matrix @ solve(matrix, rhs), rhs, atol=1e-8)
    assert solve.counts["factorizations"] == 3, solve.counts
