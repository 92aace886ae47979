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


def test_with_colors_the_geometry_decides_and_the_colors_polish(source, stretched, monkeypatch):
    """The same stretch with colors: the refinement runs on the geometry alone first, kept, then again with the
    photometric term from its result. With the target painted by the source's texture the colored polish is kept;
    painted with another texture, the colors would hold the surface off the stretch and the polish is not kept, so
    the geometric result stands. Without the polish (COLORED_POLISH False) only the geometric refinement runs.
    Measured: the right texture 0.008 % (the polish's score 0.65x the geometric one's), the wrong one 0.013 % (the
    polish 545x, not kept), without the polish 0.012 %."""
    truth, target = stretched
    colored = solver.Surface(source.vertices, source.faces, _texture(source.vertices, 3))
    right = solver.register(colored, solver.Surface(truth, source.faces, _texture(source.vertices, 3)))
    assert right.stretch["kept"] == "elastic" and right.stretch["colors"], right.stretch
    assert right.stretch["polish_ratio"] <= 1 / solver.stretch.STRETCH_MARGIN
    assert "stretch_assembly" in right.timings and "stretch_colored_assembly" in right.timings
    assert right.stretch["iterations"] > right.stretch["polish_iterations"] > 0
    assert right.color["used"] and error_percent(right.vertices, truth).mean() < 0.1
    wrong = solver.register(colored, solver.Surface(truth, source.faces, _texture(source.vertices, 9)))
    assert wrong.stretch["kept"] == "elastic" and not wrong.stretch["colors"], wrong.stretch
    assert wrong.stretch["polish_ratio"] > 1 / solver.stretch.STRETCH_MARGIN
    assert wrong.stretch["iterations"] > 0 and error_percent(wrong.vertices, truth).mean() < 0.1
    monkeypatch.setattr(solver.stretch, "COLORED_POLISH", False)
    alone = solver.register(colored, solver.Surface(truth, source.faces, _texture(source.vertices, 3)))
    assert alone.stretch["kept"] == "elastic" and not alone.stretch["colors"], alone.stretch
    assert "polish_ratio" not in alone.stretch and "stretch_colored_assembly" not in alone.timings
    assert error_percent(alone.vertices, truth).mean() < 0.1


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
