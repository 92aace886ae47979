"""solver.meshing: a triangle mesh through oriented points (surface nets on the points' signed distance).

Random samplings of a unit sphere (closed) and of the sphere with a cap cut off (open), clean and with 0.5 % noise;
the bounds come from measured values with a margin (in the comments)."""
import numpy as np
import pytest

from solver.meshing import CELL_SPACINGS, TRIM_CELLS, MeshingError, mesh_from_points, sample_spacing
from solver.normals import point_cloud_normals


def _sphere(count: int, seed: int, noise: float = 0.0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(count, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return p + noise * rng.normal(size=p.shape)


def _normals(points):
    normals = point_cloud_normals(points, 12)
    return normals[0] if isinstance(normals, tuple) else normals


def _edge_counts(faces):
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    pairs, counts = np.unique(edges, axis=0, return_counts=True)
    return pairs, counts


def _volume(vertices, faces):
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("fd,fd->f", a, np.cross(b, c)).sum() / 6.0)


@pytest.mark.parametrize("noise", [0.0, 0.005])
def test_a_sampled_sphere_gives_a_closed_outward_mesh_on_it(noise):
    """Measured over 3 seeds, 3000 points: the vertices 0.0018 (clean) / 0.0029 (noisy) from the sphere, the volume
    4.19-4.21 (4.189), 0-20 boundary edges of about 15 000."""
    points = _sphere(3000, seed=3, noise=noise)
    vertices, faces = mesh_from_points(points, _normals(points))
    assert faces.dtype == np.int64 and faces.min() >= 0 and faces.max() < len(vertices)
    assert len(np.unique(faces)) == len(vertices)                       # no unused vertex
    radial = np.abs(np.linalg.norm(vertices, axis=1) - 1.0)
    assert radial.mean() < 0.004 and radial.max() < 0.03, (radial.mean(), radial.max())
    _, counts = _edge_counts(faces)
    assert (counts == 1).sum() < 0.005 * len(counts), (counts == 1).sum()     # nearly closed
    assert _volume(vertices, faces) == pytest.approx(4.0 / 3.0 * np.pi, rel=0.02)   # > 0: the normals point out
    # about 1.7 vertices per point at the default cell (2 sample spacings)
    assert 0.8 * len(points) < len(vertices) < 3 * len(points)


def test_the_mesh_stops_where_the_data_stops():
    """A sphere with its cap above z = 0.3 cut off: the mesh ends within TRIM_CELLS cells of the cut (measured: 3.8
    nearest-point distances beyond it, 2 cells) and has no hole where there are points."""
    points = _sphere(16000, seed=4)
    points = points[points[:, 2] < 0.3]
    vertices, faces = mesh_from_points(points, _normals(points))
    cell = CELL_SPACINGS * sample_spacing(points)
    assert vertices[:, 2].max() < 0.3 + TRIM_CELLS * cell, (vertices[:, 2].max(), cell)
    assert vertices[:, 2].max() > 0.3 - cell                             # it reaches the cut
    pairs, counts = _edge_counts(faces)
    rim = np.unique(pairs[counts == 1])
    assert len(rim) > 0 and vertices[rim, 2].min() > 0.3 - 2 * cell, vertices[rim, 2].min()


def test_too_few_points_or_no_extent_is_a_typed_error():
    with pytest.raises(MeshingError, match="at least 4"):
        mesh_from_points(np.zeros((3, 3)), np.tile([0.0, 0.0, 1.0], (3, 1)))
    with pytest.raises(MeshingError, match="at least 4 distinct"):                  # all at one place
        mesh_from_points(np.zeros((10, 3)), np.tile([0.0, 0.0, 1.0], (10, 1)))


def test_bad_points_or_normals_are_a_typed_error_and_zero_normals_or_repeats_are_left_out():
    points = _sphere(3000, seed=5)
    normals = points.copy()
    with pytest.raises(MeshingError, match="finite"):
        mesh_from_points(np.vstack([points[:-1], [[np.nan, 0.0, 0.0]]]), normals)
    with pytest.raises(MeshingError, match=r"\(N, 3\)"):
        mesh_from_points(points, normals[:-3])
    with pytest.raises(MeshingError, match="far outlier"):
        mesh_from_points(np.vstack([points[:-1], [[1e7, 1e7, 1e7]]]), normals)
    with pytest.raises(MeshingError, match="positive"):
        mesh_from_points(points, normals, cell=-1.0)
    reference, faces = mesh_from_points(points, normals)
    # normals of any length, repeated points and points without a normal give the same mesh
    zeroed = np.vstack([normals * 7.0, np.zeros((5, 3))])
    again, again_faces = mesh_from_points(np.vstack([points, points[:5]]), zeroed)
    np.testing.assert_allclose(again, reference, atol=1e-12)
    np.testing.assert_array_equal(again_faces, faces)
