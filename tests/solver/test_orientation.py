"""The orientation search of the rigid pre-alignment (solver.prealign, solver.orientation, solver.descriptors).

The bumpy bar (an ellipsoid 4 x 1 x 1 with random bumps) is symmetric in outline, so a rigid fit of the target
turned end over end converges to the bar's outline with its ends swapped; only the bumps tell the ends apart.
Bounds from measured values with a margin (in the comments).
"""
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import solver
from solver.descriptors import local_descriptors, voxel_sample, voxel_size_for
from solver.orientation import kabsch, rotation_angle
from solver.prealign import uniform_rotations

from .shapes import add_noise, bend, bumpy_bar, error_percent, resample


@pytest.fixture(scope="module")
def bar():
    return bumpy_bar(4)


def _turned(vertices: np.ndarray, rotvec) -> np.ndarray:
    return vertices @ Rotation.from_rotvec(rotvec).as_matrix().T + [0.3, -0.2, 0.1]


def test_kabsch_recovers_rotations_and_never_returns_a_reflection():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(6, 4, 3))
    rot = Rotation.random(6, random_state=1).as_matrix()
    q = np.einsum("bij,bkj->bki", rot, p) + [1.0, 2.0, 3.0]
    found, trans = kabsch(p, q)
    np.testing.assert_allclose(found, rot, atol=1e-12)
    np.testing.assert_allclose(trans, np.tile([1.0, 2.0, 3.0], (6, 1)), atol=1e-12)
    mirrored, _ = kabsch(p, p * [-1.0, 1.0, 1.0])           # a reflection fits best: a rotation comes back
    np.testing.assert_allclose(np.linalg.det(mirrored), 1.0, atol=1e-12)


def test_uniform_rotations_are_rotations_that_cover_so3():
    rots = uniform_rotations(64)
    np.testing.assert_allclose(rots @ rots.transpose(0, 2, 1), np.tile(np.eye(3), (64, 1, 1)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rots), 1.0, atol=1e-12)
    probes = Rotation.random(2000, random_state=3).as_matrix()
    cos = (np.einsum("aij,bij->ab", probes, rots) - 1.0) / 2.0
    nearest = np.degrees(np.arccos(np.clip(cos.max(axis=1), -1.0, 1.0)))
    assert nearest.max() < 60.0                              # measured: 58.3° over 20 000 probes


def test_descriptors_do_not_change_under_a_rotation(bar):
    points = np.asarray(bar.vertices)[voxel_sample(bar.vertices, voxel_size_for(bar.vertices, 800))]
    turned = _turned(points, [0.4, -1.9, 2.2])
    np.testing.assert_allclose(local_descriptors(turned), local_descriptors(points), atol=1e-9)


def test_voxel_size_keeps_about_the_asked_count(bar):
    size = voxel_size_for(bar.vertices, 1000)
    assert 800 <= len(voxel_sample(bar.vertices, size)) <= 1200


@pytest.mark.parametrize("kind, rotvec", [("mesh", [0.0, 0.0, np.pi]),           # end over end
                                          ("points", [2.0, 1.0, -0.5])])         # any angle, noisy points
def test_a_target_turned_end_over_end_is_found(bar, kind, rotvec):
    """Measured: mean 0.055 % (mesh) and 0.29 % (points, 0.3 % noise) with the search; 48.6 % and 14.3 % without it
    (the bar's ends swapped). The search's consensus: 0.34-0.55 for the true orientation, 0.002-0.02 for the
    given one's."""
    truth = _turned(bend(bar.vertices, 0.8), rotvec)
    target = (trimesh.Trimesh(truth, bar.faces, process=False) if kind == "mesh"
              else trimesh.PointCloud(add_noise(truth, 0.003)))
    found = solver.register(bar, target)
    assert found.orientation["kept"] == "searched"
    assert found.orientation["consensus_kept"] > 5 * found.orientation["consensus_given"]
    assert error_percent(found.vertices, truth).mean() < 0.5
    if kind == "mesh":
        plain = solver.register(bar, target, {"rigid_orientation_search": False})
        assert plain.orientation == {}
        assert error_percent(plain.vertices, truth).mean() > 10.0


def test_a_target_given_aligned_keeps_the_given_orientation_bit_for_bit(bar):
    truth = _turned(bend(bar.vertices, 0.8), [0.3, 0.0, 0.0])
    target = trimesh.PointCloud(add_noise(truth, 0.003))
    searched = solver.register(bar, target)
    plain = solver.register(bar, target, {"rigid_orientation_search": False})
    assert searched.orientation["kept"] == "given"
    np.testing.assert_array_equal(searched.vertices, plain.vertices)
    assert rotation_angle(searched.rigid_transform[:3, :3], plain.rigid_transform[:3, :3]) == 0.0


def test_a_settled_fit_skips_the_search_and_changes_nothing(bar, monkeypatch):
    """A target that the given orientation already fits as closely as the target's own points lie to each other
    (the bar slightly bent and moved) needs no search, nor, without colors, a global matching: both are skipped, and
    the result is what the search and the global matching would have kept, bit for bit (measured: the largest
    distance 0.78x the target's spacing). With colors the global matching runs (a settled fit can still be slid
    along the surface, which only the color guides see: tests/solver/test_color_guides.py's spun sphere). The same
    bar turned end over end is not settled: the search runs and turns it."""
    import solver.prealign as prealign

    target = trimesh.Trimesh(_turned(bend(bar.vertices, 0.05), [0.02, 0.0, 0.0]), bar.faces, process=False)
    settled = solver.register(bar, target)
    assert settled.orientation["settled"] and settled.orientation["fit"] <= prealign.SETTLED_FIT
    assert "candidates" not in settled.orientation
    assert settled.global_matching == {"skipped": "settled", "kept": "first", "guided_solve": False}
    assert "global" not in settled.timings
    gray = np.full((len(bar.vertices), 3), 0.5)
    colored = solver.register(solver.Surface(bar.vertices, bar.faces, gray),
                              solver.Surface(target.vertices, target.faces, gray))
    assert colored.orientation["settled"] and "kept" in colored.global_matching
    monkeypatch.setattr(prealign, "SETTLED_FIT", 0.0)
    searched = solver.register(bar, target)
    assert searched.orientation["kept"] == "given" and not searched.orientation["settled"]
    assert searched.global_matching["kept"] == "first"
    np.testing.assert_array_equal(searched.vertices, settled.vertices)

    turned = trimesh.Trimesh(_turned(bend(bar.vertices, 0.8), [0.0, 0.0, np.pi]), bar.faces, process=False)
    found = solver.register(bar, turned)
    assert not found.orientation["settled"] and found.orientation["kept"] == "searched"


def test_a_noisy_cloud_of_the_same_surface_is_settled_and_a_turned_one_is_not(bar, monkeypatch):
    """A point cloud sampled at random on the bar (as many points as vertices, 0.5 % noise) in its own place: the
    fit's largest distance is a few spacings (random samples leave gaps) but within CLOUD_GAP_SCALE x the local
    gaps, so the search is skipped, and what it would have kept is the same rigid transform bit for bit (measured:
    fit 0.51; at most 0.87 over the samplings, noise levels and sequences of prealign.CLOUD_GAP_SCALE's docstring).
    The clean cloud turned end over end is not settled (measured fit 1.49) and the search turns it back. A mesh
    target's floor is its spacing alone."""
    import solver.prealign as prealign
    from solver.geometry import Surface
    from solver.target import prepare_target

    cloud = add_noise(resample(bar, len(bar.vertices), seed=5), 0.005, seed=6)
    target = prepare_target(Surface(cloud, None), 12, 10**6)
    rot, trans, _, report = prealign.rigid_icp(bar.vertices, target, 30, search=True)
    assert report["settled"] and report["fit"] <= 0.8
    monkeypatch.setattr(prealign, "SETTLED_FIT", 0.0)
    rot_s, trans_s, _, searched = prealign.rigid_icp(bar.vertices, target, 30, search=True)
    assert searched["kept"] == "given" and not searched["settled"]
    np.testing.assert_array_equal(rot_s, rot)
    np.testing.assert_array_equal(trans_s, trans)
    monkeypatch.undo()

    clean = resample(bar, len(bar.vertices), seed=5)
    turned = prepare_target(Surface(_turned(clean, [0.0, 0.0, np.pi]), None), 12, 10**6)
    _, _, _, report = prealign.rigid_icp(bar.vertices, turned, 30, search=True)
    assert not report["settled"] and report["fit"] > 1.3
    assert report["kept"] == "searched" and report["turned_deg"] > 170

    mesh = prepare_target(Surface(bar.vertices, bar.faces), 12, 10**6)
    moved = bar.vertices + [0.0, 0.0, 0.5 * prealign.sampling_floor(mesh.points, mesh.tree)]
    assert prealign.settled_fit(moved, mesh.points, mesh.tree) == pytest.approx(0.5, rel=0.05)


def test_a_turned_cloud_denser_in_one_part_is_not_settled(bar):
    """The bar as a cloud whose last 30 % along its length is sampled 5x sparser, turned end over end: one gap
    size for the whole cloud (its sparse part's) let the turned fit pass as settled, skipping the search and the
    global matching (47 % of the diagonal off). Each point's own neighbourhood's gaps do not (measured fit 2.0), and
    the search turns it back; the same cloud in its own place is settled (measured 0.87)."""
    import solver.prealign as prealign
    from solver.geometry import Surface
    from solver.target import prepare_target

    points = resample(bar, len(bar.vertices), seed=5)
    x = points[:, 0]
    uneven = points[(x < np.quantile(x, 0.7)) | (np.random.default_rng(0).random(len(points)) < 0.2)]
    turned = prepare_target(Surface(_turned(uneven, [0.0, 0.0, np.pi]), None), 12, 10**6)
    _, _, _, report = prealign.rigid_icp(bar.vertices, turned, 30, search=True)
    assert not report["settled"] and report["fit"] > 1.5
    assert report["kept"] == "searched" and report["turned_deg"] > 170
    same = prepare_target(Surface(uneven, None), 12, 10**6)
    assert prealign.rigid_icp(bar.vertices, same, 30, search=True)[3]["settled"]


def test_a_turn_that_fits_most_points_is_not_settled():
    """An ellipsoid on an icosphere's tessellation (which maps onto itself under a half turn about z) with bumps on
    one end only (16 % of the vertices), turned end over end: 80 % of the points fit exactly (the trimmed distance
    0.02x the target's spacing), the bumps do not (the largest distance 6.8x). Not settled: the search runs and
    turns it back (measured: exact to 1e-16; skipped, 1.5 units off)."""
    sphere = trimesh.creation.icosphere(4)
    rng = np.random.default_rng(7)
    centres = sphere.vertices[rng.choice(np.flatnonzero(sphere.vertices[:, 0] > 0.55), 6, replace=False)]
    height = rng.uniform(0.15, 0.25, 6) * rng.choice([-1, 1], 6)
    bump = np.exp(-((sphere.vertices[:, None, :] - centres[None]) ** 2).sum(-1) / (2 * 0.12**2)) @ height
    vertices = sphere.vertices * (1 + bump)[:, None] * [2.0, 0.5, 0.5]
    source = trimesh.Trimesh(vertices, sphere.faces, process=False)
    truth = _turned(vertices, [0.0, 0.0, np.pi])
    result = solver.register(source, trimesh.Trimesh(truth, sphere.faces, process=False),
                             {"stretch_refinement": False, "global_matching": False})
    assert not result.orientation["settled"] and result.orientation["fit"] > 3.0
    assert result.orientation["kept"] == "searched"
    assert np.abs(result.vertices - truth).max() < 1e-6


@pytest.mark.parametrize("count, size", [(1, 0.1), (2000, 0.05), (20000, 0.01), (3000, 1e-9)])
def test_voxel_sample_keeps_the_first_point_of_every_voxel(count, size):
    """Against a row-wise unique of the voxel indices, also where the voxels outnumber an int64 (1e-9)."""
    points = np.random.default_rng(count).random((count, 3)) * [2.0, 1.0, 0.3]
    keys = np.floor((points - points.min(axis=0)) / size).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    np.testing.assert_array_equal(voxel_sample(points, size), np.sort(first))
