"""The stretch refinement (solver.stretch): after the ARAP solve, the softest stages again with the elastic model,
kept when it explains the target clearly better; so a stretching shape is fitted by the defaults and an articulated
one keeps ARAP's result."""
import json

import numpy as np
import pytest
import trimesh

import solver

from .shapes import bumpy_bar, elbow, error_percent, resample, sinusoid_field, smooth_warp


@pytest.fixture(scope="module")
def source():
    return bumpy_bar(3)


@pytest.fixture(scope="module")
def stretched(source):
    """A smooth warp that stretches the bar by up to ~10 %: ARAP alone resists it."""
    truth = smooth_warp(source.vertices, amplitude=0.02)
    return truth, trimesh.Trimesh(truth, source.faces, process=False)


def test_the_defaults_fit_a_stretch_that_arap_resists(source, stretched):
    """Measured: ARAP alone 1.74 % mean, the defaults (the elastic refinement kept, its score 0.008x ARAP's)
    0.012 %, regularizer='elastic' from the start 0.012 %."""
    truth, target = stretched
    arap = solver.register(source, target, {"stretch_refinement": False})
    result = solver.register(source, target)
    report = result.stretch
    assert report["kept"] == "elastic", report
    assert report["score_elastic"] < 0.5 * report["score_arap"]
    assert report["iterations"] > 0 and 0 < report["strain_elastic"]
    assert result.iterations == len(result.energy_history) and "stretch_assembly" in result.timings
    error = error_percent(result.vertices, truth).mean()
    assert error < 0.1 and error < 0.25 * error_percent(arap.vertices, truth).mean()
    assert json.loads(json.dumps(result.metrics()))["stretch"] == report
    assert arap.stretch == {} and "stretch" not in arap.timings


def _texture(points, seed):
    out = sinusoid_field(points, seed, (0.25, 0.5, 1.0), 0.3)
    out -= out.min(axis=0)
    return out / out.max(axis=0)


def test_a_colored_refinement_that_is_not_kept_runs_again_on_the_geometry(source, stretched, monkeypatch):
    """The same stretch, the target painted with another texture than the source: the colors hold the colored
    refinement off the stretch (measured: 0.96x ARAP's score, not kept; the result without the retry 3.77 % mean),
    the geometric retry fits it (0.013 %). With the right texture the colored refinement is kept and no retry
    runs."""
    truth, target = stretched
    colored = solver.Surface(source.vertices, source.faces, _texture(source.vertices, 3))
    wrong = solver.register(colored, solver.Surface(truth, source.faces, _texture(source.vertices, 9)))
    assert wrong.stretch["kept"] == "elastic" and not wrong.stretch["colors"], wrong.stretch
    assert wrong.stretch["colored_ratio"] >= solver.stretch.STRETCH_MARGIN
    assert "stretch_geometric_assembly" in wrong.timings
    assert error_percent(wrong.vertices, truth).mean() < 0.1
    right = solver.register(colored, solver.Surface(truth, source.faces, _texture(source.vertices, 3)))
    assert right.stretch["kept"] == "elastic" and right.stretch["colors"]
    assert "colored_ratio" not in right.stretch and "stretch_geometric_assembly" not in right.timings
    assert error_percent(right.vertices, truth).mean() < 0.1
    assert "polish_ratio" in right.stretch and "polish_ratio" not in wrong.stretch
    assert wrong.stretch["colored_iterations"] > 0 and wrong.stretch["iterations"] > 0
    monkeypatch.setattr(solver.stretch, "GEOMETRIC_RETRY", False)
    without = solver.register(colored, solver.Surface(truth, source.faces, _texture(source.vertices, 9)))
    assert without.stretch["kept"] == "arap" and without.stretch["colors"]
    assert error_percent(without.vertices, truth).mean() > 1.0


def test_a_kept_colored_refinement_is_polished_when_that_covers_no_worse(source, stretched, monkeypatch):
    """The kept colored refinement runs once more with the colors from its result; the polish is kept when its
    coverage score is at most the refinement's (polished), else the refinement stands as it was. Both outcomes are
    forced by scaling the polish's score (the second comparison of the pass): on this converged refinement the
    polish's own score is 1.0000x the refinement's (measured; 0.0079 % either way)."""
    truth, _ = stretched
    colored = solver.Surface(source.vertices, source.faces, _texture(source.vertices, 3))
    painted = solver.Surface(truth, source.faces, _texture(source.vertices, 3))
    original = solver.stretch.coverage_scores

    def polish_scored_times(factor):
        calls = []

        def scores(*args, **kwargs):
            (reference, refined), noise = original(*args, **kwargs)
            calls.append(None)
            return [reference, refined * factor if len(calls) == 2 else refined], noise
        return scores

    monkeypatch.setattr(solver.stretch, "COLORED_POLISH", False)
    unpolished = solver.register(colored, painted)
    assert unpolished.stretch["kept"] == "elastic" and unpolished.stretch["colors"], unpolished.stretch
    assert "polish_ratio" not in unpolished.stretch and "stretch_polish_assembly" not in unpolished.timings
    monkeypatch.setattr(solver.stretch, "COLORED_POLISH", True)
    monkeypatch.setattr(solver.stretch, "coverage_scores", polish_scored_times(2.0))
    rejected = solver.register(colored, painted)
    report = rejected.stretch
    assert not report["polished"] and report["polish_ratio"] > 1 and report["polish_iterations"] > 0, report
    assert "stretch_polish_assembly" in rejected.timings and report["iterations"] == unpolished.stretch["iterations"]
    np.testing.assert_array_equal(rejected.vertices, unpolished.vertices)
    monkeypatch.setattr(solver.stretch, "coverage_scores", polish_scored_times(0.5))
    accepted = solver.register(colored, painted)
    report = accepted.stretch
    assert report["polished"] and report["colors"] and report["polish_ratio"] < 1, report
    assert report["iterations"] == unpolished.stretch["iterations"] + report["polish_iterations"]
    assert len(accepted.energy_history) == len(unpolished.energy_history) + report["polish_iterations"]
    assert error_percent(accepted.vertices, truth).mean() < 0.1


def test_a_stretch_against_a_point_cloud(source, stretched):
    """The same warp as points (3x the vertices): ARAP alone 1.87 %, the defaults 1.28 % (the elastic refinement
    scored 0.74x ARAP's; regularizer='elastic' from the start 0.81 %)."""
    truth, target = stretched
    points = resample(target, 3 * len(truth), seed=5)
    result = solver.register(source, points)
    assert result.stretch["kept"] == "elastic", result.stretch
    assert error_percent(result.vertices, truth).mean() < 1.45


@pytest.mark.parametrize("kind", ["mesh", "points"])
def test_an_articulated_bend_keeps_the_arap_result(source, kind):
    """An elbow (rigid arms, a short joint): the elastic refinement slides the arms' surface and covers the target no
    better (measured 1.39x and 1.01x ARAP's score on the mesh and the points), so robust ARAP's result is kept as
    it is (0.94 / 1.30 %)."""
    truth = elbow(source.vertices)
    target = trimesh.Trimesh(truth, source.faces, process=False)
    if kind == "points":
        target = resample(target, 3 * len(truth), seed=5)
    result = solver.register(source, target)
    assert result.stretch["kept"] == "arap", result.stretch
    alone = solver.register(source, target, {"stretch_refinement": False})
    np.testing.assert_array_equal(result.vertices, alone.vertices)


def test_the_refinement_is_for_arap_only(source, stretched):
    _, target = stretched
    result = solver.register(bumpy_bar(2), target, {"regularizer": "elastic", "stiffness_stages": 2})
    assert result.stretch == {}
