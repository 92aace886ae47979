"""Registration against synthetic ground truth: bend, twist and smooth warp of a bumpy bar,
each with the same vertices, a resampled point-cloud target, noise, outliers and a crop.

The error is the distance of each registered vertex to its true deformed position, in %
of the target's bounding-box diagonal. The bounds are set from measured values with a
margin (see the solver issue's note for the numbers).
"""
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import solver
from solver import InvalidGeometryError, InvalidLandmarksError, RegistrationCancelled

from .shapes import add_noise, add_outliers, bend, bumpy_bar, crop, error_percent, resample, smooth_warp, twist

DEFORMATIONS = {
    "bend": bend,
    "twist": twist,
    "warp": lambda v: smooth_warp(v, amplitude=0.02),
}

# (mean %, p95 %) bounds per target variant for the near-isometric bend and twist;
# measured values are about half of these (bend/twist: same 0.17/0.11, resampled 0.62/0.60,
# noise 0.79/0.81, outliers 0.62/0.57, crop 0.82/0.37 % mean)
BOUNDS = {
    "same": (0.5, 1.2),
    "resampled": (1.2, 2.5),
    "noise": (1.5, 3.5),
    "outliers": (1.5, 3.0),
    "crop": (1.5, 5.0),
}
# The warp stretches the bar by up to ~10%, which ARAP resists; measured (mean / p95 %) with the default
# robust ARAP: same vertices 1.74 / 4.47, resampled 1.87 / 3.12, noise 2.10 / 3.56, outliers 1.79 / 2.88,
# crop 0.89 / 4.46 (least-squares ARAP, arap_robust_strain=None: 1.58 / 4.02, 1.73, 1.93, 1.71, 0.76: an even
# stretch is where the robust kernel costs a little). regularizer="elastic" fits it (tests/solver/test_models.py).
WARP_BOUNDS = {"same": (2.0, 5.5)}
WARP_DEFAULT = (2.5, 5.0)


@pytest.fixture(scope="module")
def source():
    return bumpy_bar(3)


def _target(variant, deformed: trimesh.Trimesh):
    n = 3 * len(deformed.vertices)
    if variant == "same":
        return deformed
    if variant == "resampled":
        return resample(deformed, n, seed=5)
    if variant == "noise":
        return add_noise(resample(deformed, n, seed=5), 0.005)
    if variant == "outliers":
        return add_outliers(resample(deformed, n, seed=5), 0.1)
    if variant == "crop":
        return crop(deformed, 0.7)
    raise ValueError(variant)


@pytest.mark.parametrize("variant", list(BOUNDS))
@pytest.mark.parametrize("deformation", list(DEFORMATIONS))
def test_synthetic_ground_truth(source, deformation, variant):
    truth = DEFORMATIONS[deformation](source.vertices)
    initial = error_percent(source.vertices, truth).mean()
    target = _target(variant, trimesh.Trimesh(truth, source.faces, process=False))
    result = solver.register(source, target)
    err = error_percent(result.vertices, truth)
    if variant == "crop":  # what was cropped away is not measurable: score the part the target covers
        dist, _ = cKDTree(target.vertices).query(truth)
        err = err[dist < 1e-9]
    mean_bound, p95_bound = BOUNDS[variant] if deformation != "warp" else WARP_BOUNDS.get(variant, WARP_DEFAULT)
    assert result.vertices.shape == source.vertices.shape
    assert err.mean() < mean_bound, f"mean error {err.mean():.3f}% (started at {initial:.2f}%)"
    assert np.percentile(err, 95) < p95_bound
    assert err.mean() < 0.5 * initial


def test_result_fields_and_correspondences(source):
    truth = bend(source.vertices)
    result = solver.register(source, trimesh.Trimesh(truth, source.faces, process=False))
    n = len(source.vertices)
    assert result.target_points.shape == (n, 3) and result.weights.shape == (n,)
    assert np.all((result.weights >= 0) & (result.weights <= 1))
    assert result.weights.mean() > 0.9
    # accepted correspondences lie on the target and near the deformed vertices
    ok = result.weights > 0
    assert np.linalg.norm(result.target_points[ok] - result.vertices[ok], axis=1).mean() < 0.005 * np.linalg.norm(
        np.ptp(truth, axis=0))
    assert result.iterations == len(result.energy_history) > 0
    assert set(result.timings) >= {"prepare", "rigid", "graph", "deform", "finalize"}
    metrics = result.metrics()
    assert metrics["num_vertices"] == n and metrics["iterations"] == result.iterations


def test_scale_and_position_do_not_matter(source):
    truth = twist(source.vertices)
    base = solver.register(source, trimesh.Trimesh(truth, source.faces, process=False))
    scale, shift = 1000.0, np.array([5e4, -3e4, 1e4])
    moved = solver.register(trimesh.Trimesh(source.vertices * scale + shift, source.faces, process=False),
                            trimesh.Trimesh(truth * scale + shift, source.faces, process=False))
    np.testing.assert_allclose((moved.vertices - shift) / scale, base.vertices, atol=1e-6)


def test_rigid_prealignment_recovers_a_rotated_and_moved_target(source):
    rot = trimesh.transformations.rotation_matrix(0.5, [0.3, 1, 0.2])[:3, :3]
    truth = bend(source.vertices, 0.6) @ rot.T + [0.7, -0.4, 0.2]
    result = solver.register(source, trimesh.Trimesh(truth, source.faces, process=False))
    assert error_percent(result.vertices, truth).mean() < 0.5


def test_point_cloud_source_and_array_inputs(source):
    truth = bend(source.vertices)
    result = solver.register(np.asarray(source.vertices), trimesh.PointCloud(resample(
        trimesh.Trimesh(truth, source.faces, process=False), 2000)))
    assert error_percent(result.vertices, truth).mean() < 1.5


def test_gross_outliers_in_a_point_cloud_source_do_not_resize_the_solve(source):
    """Three points 30 diagonals away: the solver units come from the inliers (solver_frame), so the graph keeps
    its nodes and the registration its accuracy (before: 4 nodes instead of 273, 3.2 % mean error against 0.09)."""
    from solver.source import solver_frame
    truth = bend(source.vertices)
    diag = np.linalg.norm(np.ptp(source.vertices, axis=0))
    far = source.vertices.mean(0) + np.array([[30.0, 0, 0], [30.0, 1, 0], [30.0, 0, 1]]) * diag
    with_outliers = np.vstack([source.vertices, far])
    frame = solver_frame(solver.as_surface(with_outliers), 12)
    assert np.isclose(frame.scale, diag)
    target = trimesh.Trimesh(truth, source.faces, process=False)
    clean = solver.register(np.asarray(source.vertices), target)
    result = solver.register(with_outliers, target)
    assert result.metrics()["num_nodes"] >= 0.9 * clean.metrics()["num_nodes"]
    n = len(source.vertices)
    assert error_percent(result.vertices[:n], truth).mean() < 1.5 * error_percent(clean.vertices, truth).mean() + 0.1
    mesh = solver.as_surface(source)                                   # a mesh is sized by all its vertices
    assert solver_frame(mesh, 12).scale == mesh.diagonal


def test_landmarks_are_honoured(source):
    truth = bend(source.vertices, 1.0)
    idx = np.array([0, 100, 200, 300, 400, 500, 600])
    # landmarks that disagree with the geometry (shifted by 1% of the diagonal) must still pull
    diag = np.linalg.norm(np.ptp(truth, axis=0))
    shifted = truth[idx] + [0.01 * diag, 0, 0]
    params = solver.RegistrationParams(landmark_weight=1e4, landmark_decay=False)
    result = solver.register(source, trimesh.Trimesh(truth, source.faces, process=False), params=params,
                             landmarks=(idx, shifted))
    assert np.linalg.norm(result.vertices[idx] - shifted, axis=1).max() < 0.004 * diag


def test_inputs_are_left_untouched(source):
    target = trimesh.Trimesh(bend(source.vertices), source.faces, process=False)
    before_s, before_t = source.vertices.copy(), target.vertices.copy()
    solver.register(source, target)
    np.testing.assert_array_equal(source.vertices, before_s)
    np.testing.assert_array_equal(target.vertices, before_t)


def test_progress_reports_and_cancels(source):
    target = trimesh.Trimesh(bend(source.vertices), source.faces, process=False)
    seen = []
    solver.register(source, target, progress=seen.append)
    stages = [p.stage for p in seen]
    assert stages[0] == "rigid" and stages[-1] == "finalize" and "deform" in stages
    fractions = [p.fraction for p in seen]
    assert fractions == sorted(fractions) and 0 <= fractions[0] and fractions[-1] == 1.0

    def cancel(p):
        if p.stage == "deform" and p.iteration == 2:
            raise RegistrationCancelled("stop")

    with pytest.raises(RegistrationCancelled):
        solver.register(source, target, progress=cancel)


def test_bad_inputs_raise_typed_errors(source):
    with pytest.raises(InvalidGeometryError, match="source"):
        solver.register(np.zeros((2, 3)), source)
    with pytest.raises(InvalidGeometryError, match="target"):
        solver.register(source, np.full((10, 3), np.nan))
    with pytest.raises(InvalidLandmarksError):
        solver.register(source, source, landmarks=([10**6], [[0, 0, 0]]))
    with pytest.raises(InvalidLandmarksError):
        solver.register(source, source, landmarks=([0, 1], [[0, 0, 0]]))
    with pytest.raises(InvalidLandmarksError):
        solver.register(source, source, landmarks=([0], [[np.inf, 0, 0]]))


def test_params_reject_unknown_fields_and_bad_ranges():
    from pydantic import ValidationError
    with pytest.raises(ValidationError):
        solver.RegistrationParams(node_spacingg=0.1)
    with pytest.raises(ValidationError):
        solver.RegistrationParams(node_spacing=-1)
    with pytest.raises(ValidationError):
        solver.RegistrationParams(stiffness_start=1, stiffness_end=10)
    schedule = solver.RegistrationParams(stiffness_start=100, stiffness_end=1, stiffness_stages=3).stiffness_schedule()
    np.testing.assert_allclose(schedule, [100, 10, 1])


def test_disconnected_source_with_isolated_points():
    a = bumpy_bar(2)
    b = trimesh.creation.icosphere(2)
    b.vertices = b.vertices * 0.4 + [0, 2.0, 0]
    loose = np.array([[3.0, 3.0, 0.0], [-3.0, 2.5, 0.5]])
    verts = np.vstack([a.vertices, b.vertices, loose])
    faces = np.vstack([a.faces, b.faces + len(a.vertices)])
    src = trimesh.Trimesh(verts, faces, process=False)
    truth = verts + [0.05, 0.02, 0.0]
    result = solver.register(src, trimesh.Trimesh(truth, faces, process=False))
    assert np.isfinite(result.vertices).all() and result.vertices.shape == verts.shape
    both = len(a.vertices) + len(b.vertices)
    err = error_percent(result.vertices[:both], truth[:both])
    assert err.mean() < 0.5


def test_fast_preset_is_quicker_and_still_registers(source):
    truth = bend(source.vertices)
    target = trimesh.Trimesh(truth, source.faces, process=False)
    fast = solver.register(source, target, params=solver.RegistrationParams.fast())
    default = solver.register(source, target)
    assert fast.iterations < default.iterations
    assert error_percent(fast.vertices, truth).mean() < 0.5
