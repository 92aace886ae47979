"""The fused template (solver.sequence.fuse): with no template given, frame 0's noisy points are refitted to the data
of all frames, pulled back through the inverse of each frame's deformation.

A bumpy bar bent over 6 frames, each frame the bar's vertices with fresh Gaussian noise (0.5 % of the diagonal per
coordinate) as a point cloud, so template point i's truth in frame t is the bent bar's vertex i. Bounds from measured
values with a margin (in the comments).
"""
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

import solver
from solver.deformation import NodeTransforms, rodrigues
from solver.graph import build_graph
from solver.sequence.fuse import local_rotations, mls_project, pull_back
from solver.target import closest_points_on_triangles

from .shapes import add_noise, bend, bumpy_bar, error_percent

FRAMES = 6
NOISE = 0.005


@pytest.fixture(scope="module")
def bar():
    return bumpy_bar(4)


@pytest.fixture(scope="module")
def truth(bar):
    return [bend(bar.vertices, a) if a > 0 else bar.vertices.copy() for a in np.linspace(0.0, 0.8, FRAMES)]


@pytest.fixture(scope="module")
def noisy(truth):
    return [trimesh.PointCloud(add_noise(v, NOISE, seed=10 + t)) for t, v in enumerate(truth)]


@pytest.fixture(scope="module")
def runs(noisy):
    return {mode: solver.register_sequence(None, noisy, {"fuse_template": mode}) for mode in ("auto", "off")}


def _surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> float:
    """Mean distance of `points` to the surface of `mesh`, in % of its diagonal: exact point-to-triangle distances
    (trimesh's closest_point needs rtree, which is not a test dependency). A point's nearest face corner bounds its
    distance d from above, so only the triangles whose centroid lies within d plus the largest centroid-to-corner
    reach can hold its closest point: those are the ones tried."""
    triangles = mesh.triangles                                          # (F, 3, 3)
    centroids = triangles.mean(axis=1)
    reach = float(np.linalg.norm(triangles - centroids[:, None], axis=2).max())
    bound, _ = cKDTree(triangles.reshape(-1, 3)).query(points)     # corners of faces: a vertex in none bounds nothing
    near = cKDTree(centroids).query_ball_point(points, bound + reach * (1 + 1e-9))
    rows = np.repeat(np.arange(len(points)), [len(n) for n in near])
    tri = triangles[np.concatenate([np.asarray(n, dtype=np.int64) for n in near])]     # (pairs, 3, 3)
    closest, _ = closest_points_on_triangles(points[rows], tri[:, 0], tri[:, 1], tri[:, 2])
    dist = np.full(len(points), np.inf)
    np.minimum.at(dist, rows, np.linalg.norm(closest - points[rows], axis=1))
    return float(dist.mean() / np.linalg.norm(np.ptp(mesh.vertices, axis=0)) * 100)


def _errors(result, truth) -> np.ndarray:
    return np.array([error_percent(f.vertices, g).mean() for f, g in zip(result.frames, truth)])


def test_pull_back_inverts_the_local_rigid_motion():
    """Points moved by a rigid motion of all nodes come back exactly: p = x + R̄ᵀ (q - f(x))."""
    rng = np.random.default_rng(0)
    points = rng.normal(size=(400, 3))
    graph = build_graph(points, None, 0.5, None, 4)
    rot = np.tile(rodrigues(np.array([[0.3, -0.2, 0.5]])), (graph.num_nodes, 1, 1))
    b = np.array([0.4, -1.0, 2.0])       # x -> R x + b at every node: t_j = R g_j + b - g_j
    transforms = NodeTransforms(graph.nodes, rot, graph.nodes @ rot[0].T + b - graph.nodes)
    np.testing.assert_allclose(local_rotations(transforms, graph), np.tile(rot[0], (len(points), 1, 1)),
                               atol=1e-12)
    offsets = rng.normal(scale=0.01, size=points.shape)
    data = (points + offsets) @ rot[0].T + b
    back = pull_back(points, graph, transforms, data, max_distance=1.0)
    np.testing.assert_allclose(back, points + offsets, atol=1e-10)


def test_mls_projection_denoises_along_the_normal_only():
    """A noisy plane's points projected onto the fit of a dense noisy copy: their heights shrink, their positions in
    the plane move little (only by the fitted normal's tilt; measured: height RMS 0.019 -> 0.004, in-plane shift
    at most 0.008, mean 0.001)."""
    rng = np.random.default_rng(1)
    cloud = np.c_[rng.uniform(-1, 1, (20000, 2)), rng.normal(scale=0.02, size=20000)]
    points = np.c_[rng.uniform(-0.8, 0.8, (500, 2)), rng.normal(scale=0.02, size=500)]
    fitted = mls_project(points, cloud, 96)
    assert np.sqrt(np.mean(fitted[:, 2] ** 2)) < 0.3 * np.sqrt(np.mean(points[:, 2] ** 2))
    shift = np.linalg.norm(fitted[:, :2] - points[:, :2], axis=1)
    assert shift.mean() < 0.004 and shift.max() < 0.02


def test_the_fused_template_is_closer_to_the_true_surface(bar, noisy, runs):
    """Without a template the noisy frames fuse by default (measured: frame 0's points 0.41 % of the diagonal from
    the true surface, the fused template 0.13 %); the result's fused_template is in frame 0's pose, the template
    as given stays frame 0's points."""
    fused, plain = runs["auto"], runs["off"]
    assert plain.fused_template is None
    assert fused.fused_template is not None and fused.fused_template.shape == noisy[0].vertices.shape
    np.testing.assert_array_equal(fused.template_vertices, noisy[0].vertices)
    before = _surface_distance(bar, noisy[0].vertices)
    after = _surface_distance(bar, fused.fused_template)
    assert after < 0.5 * before, (before, after)
    assert "fuse" in fused.timings and "cpu_fuse" in fused.timings and "fuse" not in plain.timings


def test_the_registered_frames_error_drops(truth, runs):
    """Each frame's vertices are the fused template deformed: their error against the truth drops in every frame
    (measured: mean 1.156 -> 1.052 %, frame 0 0.797 -> 0.664; the template's tangential noise stays in both)."""
    fused, plain = (_errors(runs[k], truth) for k in ("auto", "off"))
    assert fused.mean() < 0.95 * plain.mean(), (fused, plain)
    assert np.all(fused < plain), (fused, plain)


def test_clean_frames_and_a_given_template_are_not_fused(bar, truth):
    """Clean frames (measured noise below the clean level) and a given template keep 'auto' off: the same result
    bit for bit as 'off'."""
    frames = [trimesh.Trimesh(v, bar.faces, process=False) for v in truth[:3]]
    params = {"refine_iterations": 2}
    auto = solver.register_sequence(None, frames, params)
    off = solver.register_sequence(None, frames, {**params, "fuse_template": "off"})
    assert auto.fused_template is None
    for a, b in zip(auto.frames, off.frames):
        np.testing.assert_array_equal(a.vertices, b.vertices)
    given = solver.register_sequence(bar, [trimesh.PointCloud(add_noise(v, NOISE, seed=t))
                                           for t, v in enumerate(truth[:3])], params)
    assert given.fused_template is None


def test_a_point_cloud_template_is_meshed_through_the_fused_points(bar, noisy, runs):
    """mesh_template 'auto' meshes the template used when it is a point cloud and none was given: the fused one
    (solver.meshing), in frame 0's pose. Measured: the mesh 0.129 % of the diagonal from the true surface (the
    fused points 0.143 %, frame 0's noisy points 0.390 %), the true vertices 0.137 % from the mesh; without fusing,
    the mesh through frame 0's points 0.258 %."""
    fused, plain = runs["auto"], runs["off"]
    for run in (fused, plain):
        assert run.template_mesh_faces is not None and run.template_mesh_faces.shape[1] == 3
        assert run.metrics()["template_mesh"] == {"vertices": len(run.template_mesh_vertices),
                                                  "faces": len(run.template_mesh_faces)}
        assert "mesh" in run.timings and "cpu_mesh" in run.timings
    through_fused = _surface_distance(bar, fused.template_mesh_vertices)
    through_frame0 = _surface_distance(bar, plain.template_mesh_vertices)
    assert through_fused < 0.75 * _surface_distance(bar, noisy[0].vertices), through_fused
    assert through_fused < through_frame0, (through_fused, through_frame0)
    # it covers the bar: every true vertex lies near the mesh
    mesh = trimesh.Trimesh(fused.template_mesh_vertices, fused.template_mesh_faces, process=False)
    assert _surface_distance(mesh, bar.vertices) < 1.0


def test_the_template_mesh_follows_every_frame(bar, truth, runs):
    """template_mesh_frames: the mesh deformed into each frame lies on that frame's true surface as closely as the
    frame's vertices do (measured: 0.128-0.162 % of the diagonal, the frames' vertices 0.143-0.173)."""
    result = runs["auto"]
    assert result.template_mesh_frames.shape == (len(truth), *result.template_mesh_vertices.shape)
    for t, v in enumerate(truth):
        true = trimesh.Trimesh(v, bar.faces, process=False)
        mesh_off = _surface_distance(true, result.template_mesh_frames[t])
        assert mesh_off < 0.25 and mesh_off < 1.2 * _surface_distance(true, result.frames[t].vertices), (t, mesh_off)


def test_a_mesh_template_or_off_is_not_meshed(bar, truth, noisy):
    params = {"refine_iterations": 1}
    given = solver.register_sequence(bar, noisy[:3], params)
    assert given.template_mesh_faces is None and given.metrics()["template_mesh"] is None
    off = solver.register_sequence(None, noisy[:3], {**params, "mesh_template": "off"})
    assert off.template_mesh_vertices is None and "mesh" not in off.timings
    on = solver.register_sequence(trimesh.PointCloud(truth[0]), noisy[:3], {**params, "mesh_template": "on"})
    assert on.template_mesh_faces is not None


def test_points_that_give_no_mesh_say_why(truth, noisy):
    """A point-cloud template with a far outlier (mesh_template 'on'): the sequence runs, the mesh is left out and
    the result says why."""
    cloud = np.vstack([truth[0], [[1e7, 1e7, 1e7]]])
    result = solver.register_sequence(trimesh.PointCloud(cloud), noisy[:2],
                                      {"refine_iterations": 1, "mesh_template": "on"})
    assert result.template_mesh_faces is None and "far outlier" in result.template_mesh_error
    assert result.metrics()["template_mesh"] == {"error": result.template_mesh_error}
