"""Loading every supported format keeps vertex order; bad input raises a typed, readable error."""

import numpy as np
import pytest
import trimesh

import solver
from solver import InvalidGeometryError, InvalidLandmarksError, UnsupportedFormatError


@pytest.fixture(scope="module")
def mesh():
    m = trimesh.creation.icosphere(2)
    rng = np.random.default_rng(0)
    order = rng.permutation(len(m.vertices))  # an order trimesh would not produce itself
    inverse = np.argsort(order)
    return trimesh.Trimesh(m.vertices[order], inverse[m.faces], process=False)


@pytest.mark.parametrize("fmt", ["ply", "obj", "off", "stl", "glb"])
def test_mesh_formats_round_trip_in_order(mesh, fmt, tmp_path):
    path = tmp_path / f"m.{fmt}"
    mesh.export(path)
    surface = solver.load_surface(path)
    assert surface.kind == "mesh"
    if fmt == "stl":  # STL stores triangle soup: three vertices per face, in face order
        np.testing.assert_allclose(surface.vertices, mesh.vertices[mesh.faces].reshape(-1, 3), atol=1e-6)
    else:
        np.testing.assert_allclose(surface.vertices, mesh.vertices, atol=1e-6)
        np.testing.assert_array_equal(surface.faces, mesh.faces)


def test_point_formats(tmp_path, mesh):
    xyz = tmp_path / "p.xyz"
    np.savetxt(xyz, mesh.vertices)
    s = solver.load_surface(xyz)
    assert s.kind == "points" and s.faces is None
    np.testing.assert_allclose(s.vertices, mesh.vertices)
    ply = tmp_path / "p.ply"
    trimesh.PointCloud(mesh.vertices).export(ply)
    s = solver.load_surface(ply)
    assert s.kind == "points"
    np.testing.assert_allclose(s.vertices, mesh.vertices, atol=1e-6)


def test_a_folder_is_not_a_geometry_file(tmp_path):
    (tmp_path / "frames.ply").mkdir()
    for folder in (tmp_path, tmp_path / "frames.ply"):
        with pytest.raises(InvalidGeometryError, match="is a folder"):
            solver.load_surface(folder)


def test_load_from_bytes_needs_file_type(mesh):
    data = mesh.export(file_type="ply")
    assert solver.load_surface(data, file_type="ply").kind == "mesh"
    with pytest.raises(UnsupportedFormatError):
        solver.load_surface(data)


@pytest.mark.parametrize("payload,fmt", [
    (b"", "ply"), (b"", "obj"), (b"", "xyz"), (b"\x00\xff garbage \x13" * 50, "ply"),
    (b"\x00\xff garbage" * 50, "glb"), (b"not numbers at all\n", "xyz"), (b"1 2\n3 4\n", "xyz"),
    (b"OFF\n3 1 0\n0 0 0\n1 0 0\n", "off"),
])
def test_garbage_and_truncated_files_raise_typed_errors(payload, fmt):
    with pytest.raises(InvalidGeometryError):
        solver.load_surface(payload, file_type=fmt)


def test_truncated_binary_ply(mesh):
    data = mesh.export(file_type="ply")
    with pytest.raises(InvalidGeometryError):
        solver.load_surface(data[: len(data) // 2], file_type="ply")


def test_unknown_extension():
    with pytest.raises(UnsupportedFormatError, match="unsupported file type"):
        solver.format_from_name("shape.docx")
    with pytest.raises(UnsupportedFormatError):
        solver.format_from_name("../../x")


@pytest.mark.parametrize("vertices,faces,message", [
    (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 0, 0], [0, 1, 1]]), None, "NaN or infinite"),
    (np.array([[0, 0, 0], [1, 0, 0], [np.inf, 0, 0], [0, 1, 1]]), None, "NaN or infinite"),
    (np.zeros((3, 3)), None, "at least"),
    (np.ones((10, 3)), None, "zero extent"),
    (np.eye(4, 3), np.array([[0, 1, 7]]), "face indices"),
    (np.eye(4, 3), np.array([[0, 1, -1]]), "face indices"),
    (np.zeros((5, 2)), None, "shape"),
    (np.eye(4, 3) * 1e160, None, "exceed"),                     # finite, but its squared distances are not
])
def test_validation_messages(vertices, faces, message):
    with pytest.raises(InvalidGeometryError, match=message):
        solver.validate_surface(vertices, faces)


def test_as_surface_accepts_all_input_kinds(mesh):
    assert solver.as_surface(mesh).kind == "mesh"
    assert solver.as_surface(trimesh.PointCloud(mesh.vertices)).kind == "points"
    assert solver.as_surface(mesh.vertices.tolist()).kind == "points"
    with pytest.raises(InvalidGeometryError):
        solver.as_surface("not geometry")


def test_landmark_files(tmp_path, mesh):
    target = solver.as_surface(mesh)
    p = tmp_path / "lm.txt"
    p.write_text("0 5\n3 7\n")
    idx, pts = solver.load_landmarks(p, target)
    np.testing.assert_array_equal(idx, [0, 3])
    np.testing.assert_allclose(pts, mesh.vertices[[5, 7]])
    p.write_text("1 0.5 0.5 0.5\n")
    idx, pts = solver.load_landmarks(p)
    assert idx.tolist() == [1] and pts.shape == (1, 3)
    p.write_text("0 99999\n")
    with pytest.raises(InvalidLandmarksError):
        solver.load_landmarks(p, target)
