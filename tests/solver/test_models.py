"""The deformation models (elastic, tps, per-vertex) and the robust kernels, against synthetic ground truth.

The smooth warp stretches the bumpy bar by up to ~10 %: ARAP resists the stretch and ends
near 1.6 % mean error on the same vertices (tests/solver/test_registration.py), the elastic
model fits it (measured 0.015 % same vertices, 0.99 % on a resampled point cloud; tps 0.045 /
0.94 %). Bounds are those numbers with a margin.
"""
import numpy as np
import pytest
import trimesh

import solver
from solver import InvalidGeometryError
from solver.robust import ROBUST_FLOOR_SPACINGS, kernel_scales, kernel_weights

from .shapes import add_outliers, bend, bumpy_bar, elbow, error_percent, resample, smooth_warp


@pytest.fixture(scope="module")
def source():
    return bumpy_bar(3)


@pytest.fixture(scope="module")
def small():
    return bumpy_bar(2)


@pytest.fixture(scope="module")
def warp(source):
    truth = smooth_warp(source.vertices, amplitude=0.02)
    target = trimesh.Trimesh(truth, source.faces, process=False)
    arap = solver.register(source, target, {"stretch_refinement": False})  # ARAP alone (tests/solver/test_stretch.py)
    return truth, target, error_percent(arap.vertices, truth).mean()


@pytest.mark.parametrize("regularizer, bound", [("elastic", 0.15), ("tps", 0.3)])
def test_stretching_models_fit_a_stretch_that_arap_resists(source, warp, regularizer, bound):
    truth, target, arap = warp
    model = error_percent(solver.register(source, target, params={"regularizer": regularizer}).vertices, truth)
    assert model.mean() < bound, f"{regularizer}: mean {model.mean():.3f}% (arap {arap:.3f}%)"
    assert model.mean() < 0.25 * arap


def test_elastic_on_a_resampled_point_cloud(source, warp):
    truth, target, _ = warp
    result = solver.register(source, resample(target, 3 * len(truth), seed=5), params={"regularizer": "elastic"})
    err = error_percent(result.vertices, truth)
    assert err.mean() < 1.4 and np.percentile(err, 95) < 2.5


@pytest.mark.parametrize("kind, bound", [("mesh", 1.2), ("points", 1.6)])
def test_robust_arap_bends_at_the_joint(source, kind, bound):
    """An elbow (rigid arms, a short joint): least-squares ARAP spreads the bend over the arms and the surface
    slides (measured 1.64 % mean on the mesh, 2.15 % on a resampled cloud); robust ARAP concentrates it
    (0.94 / 1.30 %)."""
    truth = elbow(source.vertices)
    target = trimesh.Trimesh(truth, source.faces, process=False)
    if kind == "points":
        target = resample(target, 3 * len(truth), seed=5)
    alone = {"stretch_refinement": False}  # ARAP's two forms themselves (the refinement: tests/solver/test_stretch.py)
    plain = error_percent(solver.register(source, target, {**alone, "arap_robust_strain": None}).vertices,
                          truth).mean()
    robust = error_percent(solver.register(source, target, alone).vertices, truth).mean()   # the default: 0.3
    assert robust < bound and robust < 0.7 * plain, f"robust {robust:.3f} %, plain {plain:.3f} %"


def test_elastic_keeps_an_isometric_bend(small):
    truth = bend(small.vertices)
    result = solver.register(small, trimesh.Trimesh(truth, small.faces, process=False),
                             params={"regularizer": "elastic"})
    assert error_percent(result.vertices, truth).mean() < 0.5


def test_per_point_only_and_refine_register(small):
    truth = bend(small.vertices)
    target = trimesh.Trimesh(truth, small.faces, process=False)
    for mode in ("only", "refine"):
        result = solver.register(small, target, params={"per_point": mode})
        assert result.num_nodes == len(small.vertices)
        assert error_percent(result.vertices, truth).mean() < 0.5, mode


def test_per_point_is_refused_above_its_limit(small):
    with pytest.raises(InvalidGeometryError, match="per_point_max_points"):
        solver.register(small, small, params={"per_point": "only", "per_point_max_points": 100})


@pytest.fixture(scope="module")
def outliers(source):
    truth = bend(source.vertices)
    deformed = trimesh.Trimesh(truth, source.faces, process=False)
    target = add_outliers(resample(deformed, 3 * len(truth), seed=5), 0.3)
    return truth, target, error_percent(solver.register(source, target).vertices, truth).mean()


def test_least_squares_with_30_percent_outliers(outliers):
    """The target's outlier test removes most of the uniform outliers itself (the spread and planarity test,
    solver.target.knn_inliers): measured 0.72 % mean (1.09 with the 3x median test alone)."""
    assert outliers[2] < 0.85


@pytest.mark.parametrize("kernel", ["welsch", "geman_mcclure"])
def test_robust_kernels_with_30_percent_outliers(source, outliers, kernel):
    """Measured: none 0.72 %, welsch 0.76 %, geman_mcclure 0.71 % mean (with the 3x median outlier test alone, which
    kept a third of these outliers: 1.09, 0.84, 0.71; the kernels then did what the outlier test does now)."""
    truth, target, plain = outliers
    err = error_percent(solver.register(source, target, params={"robust_kernel": kernel}).vertices, truth)
    assert err.mean() < 1.15 * plain and err.mean() < 0.9, f"{kernel} {err.mean():.3f}% vs none {plain:.3f}%"
    assert np.percentile(err, 95) < 2.2


def test_kernel_weights_and_scales():
    d = np.array([0.0, 0.5, 1.0, 2.0, 10.0])
    welsch = kernel_weights("welsch", d, 1.0)
    gm = kernel_weights("geman_mcclure", d, 1.0)
    np.testing.assert_allclose(welsch, np.exp(-0.5 * d**2))
    np.testing.assert_allclose(gm, 1.0 / (1.0 + d**2) ** 2)
    for w in (welsch, gm):
        assert w[0] == 1.0 and np.all(np.diff(w) < 0) and w[-1] < 1e-3
    np.testing.assert_array_equal(kernel_weights("none", d, 1.0), np.ones(5))
    scales = kernel_scales(4.0, 0.25, 5, node_spacing=0.04, sample_spacing=0.001)
    np.testing.assert_allclose(scales, 0.04 * 4.0 * (1 / 16) ** (np.arange(5) / 4))
    assert kernel_scales(4.0, 0.25, 3, 0.04, sample_spacing=0.02)[-1] == ROBUST_FLOOR_SPACINGS * 0.02


def test_model_params_are_validated():
    from pydantic import ValidationError
    for bad in ({"regularizer": "rigid"}, {"robust_kernel": "huber"}, {"per_point": "yes"},
                {"elastic_rigidity": 0}, {"elastic_rigidity": 0.1},
                {"robust_scale_start": 1, "robust_scale_end": 2}):
        with pytest.raises(ValidationError):
            solver.RegistrationParams(**bad)
    np.testing.assert_allclose(solver.RegistrationParams(elastic_rigidity_start=1.0, elastic_rigidity=0.01,
                                                         stiffness_stages=3).rigidity_schedule(), [1.0, 0.1, 0.01])


def test_sequences_refuse_the_pair_only_models():
    from pydantic import ValidationError

    from solver.sequence import SequenceParams
    for field, value in (("regularizer", "elastic"), ("per_point", "refine"), ("robust_kernel", "welsch")):
        with pytest.raises(ValidationError, match="sequences track with the ARAP model"):
            SequenceParams(registration={field: value})
    assert SequenceParams(registration={"regularizer": "arap"}).registration.regularizer == "arap"
