"""Global matching's acceptance of the guided solve against a noisy point-cloud target with uniform outliers: the
coverage score (solver.global_matching.coverage_scores) measures beyond the noise floor and leaves out what neither
solve explains, and the target's outlier test (solver.target.knn_inliers) tightens with the spread of the k-NN
distances, so neither the noise nor the outliers decide which solve is kept."""
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

import solver
from solver.geometry import Surface
from solver.global_matching import GUIDED_MARGIN, coverage_scores
from solver.target import knn_inliers, point_cloud_inliers

from .shapes import error_percent, resample, striding_body

NOISE = 0.003
"""Target noise: Gaussian, this fraction of the diagonal per coordinate."""


def _noisy_cloud(mesh: trimesh.Trimesh, outlier_share: float, seed: int = 5) -> np.ndarray:
    """Points sampled on `mesh` (as many as its vertices) with NOISE, plus `outlier_share` of the final count
    uniform in their bounding box."""
    rng = np.random.default_rng(seed)
    diag = np.linalg.norm(np.ptp(mesh.vertices, axis=0))
    points = resample(mesh, len(mesh.vertices), seed=3) + rng.normal(scale=NOISE * diag, size=(len(mesh.vertices), 3))
    count = int(round(outlier_share / (1 - outlier_share) * len(points)))
    return np.vstack([points, rng.uniform(points.min(axis=0), points.max(axis=0), size=(count, 3))])


@pytest.fixture(scope="module")
def striding():
    rest, swung = striding_body(0.0), striding_body(0.7)
    clean = solver.register(rest, _noisy_cloud(swung, 0.0))
    return rest, swung, error_percent(clean.vertices, swung.vertices).mean(), clean.global_matching


def test_local_matching_alone_puts_a_leg_on_the_other(striding):
    """The premise: without the global step a leg ends on the other leg's place."""
    rest, swung, _, _ = striding
    result = solver.register(rest, _noisy_cloud(swung, 0.0), {"global_matching": False})
    error = error_percent(result.vertices, swung.vertices)
    assert np.percentile(error, 95) > 20  # measured 31 %


@pytest.mark.parametrize("outlier_share", [0.0, 0.05, 0.10, 0.20])
def test_the_guided_solve_is_kept_whatever_the_outliers(striding, outlier_share):
    """Noisy points (0.3 % of the diagonal) with 0-20 % uniform outliers: the guided solve is kept clearly (the old
    score, a capped mean over all usable points, gave ratios 0.6-0.75 here and kept the first solve at 20 %, where
    a third of the outliers also passed the 3x k-NN test), and the error stays within 1.2x of the clean cloud's
    (measured 1.18 clean; 1.11, 1.04, 1.18 with 5, 10, 20 %)."""
    rest, swung, clean_error, clean_report = striding
    if outlier_share == 0.0:
        report, error = clean_report, clean_error
    else:
        result = solver.register(rest, _noisy_cloud(swung, outlier_share))
        report, error = result.global_matching, error_percent(result.vertices, swung.vertices).mean()
    assert report["guided_solve"] and report["kept"] == "guided", report
    assert report["score_guided"] < 0.75 * GUIDED_MARGIN * report["score_first"], report
    assert 0 < report["noise_scale"] < 3 * NOISE  # solver units: the source diagonal
    assert error < 1.2 * clean_error and clean_error < 1.5, (error, clean_error)


def _plane_points(count: int, noise: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0, 1, (count, 2)), rng.normal(scale=noise, size=count)])


def test_coverage_scores_charge_neither_the_noise_nor_what_no_solve_explains():
    """Target: a noisy unit square (z = 0) and points far above it. Surface 1 is the square; surface 2 the same mesh
    with half of it folded up. The noise and the far points count for neither: surface 1 scores ~0, not a noise-level
    share of surface 2's."""
    n = 41
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    grid = np.column_stack([u.ravel(), v.ravel(), np.zeros(n * n)])
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    faces = np.concatenate([np.stack([i, i + n, i + n + 1], 1), np.stack([i, i + n + 1, i + 1], 1)])
    folded = grid.copy()  # the same mesh with its half u > 0.5 folded up, away from the square
    folded[:, 2] = np.maximum(folded[:, 0] - 0.5, 0.0) * 2
    folded[:, 0] = np.minimum(folded[:, 0], 0.5)
    square = _plane_points(4000, 0.005, 0)
    far = np.random.default_rng(1).uniform([0, 0, 0.3], [0.4, 1, 0.6], (1000, 3))  # far from both surfaces
    points = np.vstack([square, far])
    tgt = SimpleNamespace(points=points, usable_index=np.arange(len(points)), spacing=0.016)
    (full_score, half_score), noise = coverage_scores(tgt, faces, [grid, folded])
    assert 0.004 < noise < 0.007  # the plane's noise, sigma 0.005
    assert full_score < 0.01 * half_score
    # the far points did not enter: the same scores without them
    quiet = SimpleNamespace(points=square, usable_index=np.arange(len(square)), spacing=0.016)
    (full_quiet, half_quiet), _ = coverage_scores(quiet, faces, [grid, folded])
    assert half_score == pytest.approx(half_quiet, rel=0.05) and full_score == pytest.approx(full_quiet, abs=1e-4)


def test_outliers_dense_enough_to_pass_the_3x_test_are_caught():
    """A unit sphere sampled evenly (8000 points, noise 0.3 % of the diagonal) with 2000 outliers (20 %) uniform in
    its bounding box: of those more than 0.2 from the sphere the 3x median test alone kept a third (measured 0.33),
    with the spread and planarity test 0.013; of those 0.1-0.2 off, 0.90 against 0.36; no sphere point is lost."""
    rng = np.random.default_rng(0)
    surface = resample(trimesh.creation.icosphere(5), 8000, seed=1) + rng.normal(scale=0.003 * 2 * np.sqrt(3),
                                                                                  size=(8000, 3))
    outliers = rng.uniform(-1, 1, (2000, 3))
    off = np.abs(np.linalg.norm(outliers, axis=1) - 1)
    inliers = point_cloud_inliers(Surface(np.vstack([surface, outliers]), None), 12)
    assert inliers[:8000].all()
    assert inliers[8000:][off > 0.2].mean() < 0.03
    assert inliers[8000:][(off > 0.1) & (off <= 0.2)].mean() < 0.5
    assert knn_inliers(np.ones(10)).all()


def test_a_sparser_part_of_the_surface_is_not_taken_for_outliers():
    """One half of the sphere 6x sparser than the other (its k-NN distances 2.4x the median, past the spread
    bound): its points lie on a plane locally, so they stay (the 3x test alone drops the same 16 of its 4715)."""
    rng = np.random.default_rng(0)
    surface = resample(trimesh.creation.icosphere(5), 8000, seed=1) + rng.normal(scale=0.003 * 2 * np.sqrt(3),
                                                                                  size=(8000, 3))
    uneven = np.vstack([surface[surface[:, 0] > 0.0], surface[surface[:, 0] <= 0.0][::6]])
    assert (~point_cloud_inliers(Surface(uneven, None), 12)).sum() <= 16
