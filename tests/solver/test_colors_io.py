"""Per-vertex colors: Surface.colors validation, and colors read from every format (written here, loaded back,
values compared), textures sampled at the vertices' UVs, and colorless inputs unchanged."""
from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest
import trimesh
from PIL import Image

import solver
from solver.colors import linear_to_srgb, sample_texture, srgb_to_linear

RNG = np.random.default_rng(7)
CHECKER = np.array([[[255, 0, 0], [0, 255, 0]],
                    [[0, 0, 255], [255, 255, 255]]], dtype=np.uint8)
"""A 2x2 texture: top row red, green; bottom row blue, white."""
CENTRES = np.array([[0.25, 0.75], [0.75, 0.75], [0.25, 0.25], [0.75, 0.25]])
"""UVs (v up, as in OBJ) of the four texel centres, in CHECKER's order: red, green, blue, white."""


def _quad_grid() -> trimesh.Trimesh:
    """Four vertices, two triangles (a unit square)."""
    return trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.2]], [[0, 1, 3], [0, 3, 2]], process=False)


def _mesh_u8(mesh: trimesh.Trimesh) -> np.ndarray:
    colors = RNG.integers(0, 256, size=(len(mesh.vertices), 4), dtype=np.uint8)
    colors[:, 3] = 255
    return colors


# ------------------------------------------------------------------ Surface.colors
def test_surface_without_colors_is_unchanged():
    box = trimesh.creation.box()
    s = solver.as_surface(box)
    assert s.colors is None  # trimesh's default gray is not a color the mesh has
    assert solver.Surface(box.vertices).colors is None
    assert solver.validate_surface(box.vertices, box.faces).colors is None


def test_colors_are_validated_and_converted():
    v = RNG.random((6, 3))
    u8 = RNG.integers(0, 256, size=(6, 3), dtype=np.uint8)
    np.testing.assert_array_equal(solver.validate_surface(v, colors=u8).colors, u8 / 255.0)
    ints = u8.astype(np.int64).tolist()  # plain integer lists are 0-255 values too
    np.testing.assert_array_equal(solver.validate_surface(v, colors=ints).colors, u8 / 255.0)
    rgba = np.column_stack([u8 / 255.0, np.ones(6)])
    np.testing.assert_array_equal(solver.validate_surface(v, colors=rgba).colors, u8 / 255.0)
    f = RNG.random((6, 3))
    s = solver.validate_surface(v, colors=f)
    assert s.colors.dtype == np.float64 and s.colors.shape == (6, 3)
    np.testing.assert_array_equal(s.colors, f)
    assert s.colors is not f
    kept = solver.as_surface(s)
    np.testing.assert_array_equal(kept.colors, f)


@pytest.mark.parametrize("colors, message", [
    (np.zeros((5, 3)), "shape"),
    (np.zeros((6, 2)), "shape"),
    (np.zeros(6), "shape"),
    (np.full((6, 3), np.nan), "NaN"),
    (np.full((6, 3), 1.5), r"\[0, 1\]"),
    (np.full((6, 3), -0.1), r"\[0, 1\]"),
    (np.full((6, 3), 256), r"\[0, 255\]"),
    (np.full((6, 3), -1), r"\[0, 255\]"),
    (np.full((6, 3), "red"), "numbers"),
    (np.ones((6, 3), dtype=bool), "numbers"),
])
def test_bad_colors_raise_a_typed_error(colors, message):
    with pytest.raises(solver.InvalidGeometryError, match=message):
        solver.validate_surface(RNG.random((6, 3)), colors=colors, name="source")


def test_trimesh_objects_keep_their_real_colors():
    mesh = trimesh.creation.icosphere(1)
    colors = _mesh_u8(mesh)
    mesh.visual.vertex_colors = colors
    np.testing.assert_array_equal(solver.as_surface(mesh).colors, colors[:, :3] / 255.0)
    points = RNG.random((20, 3))
    cloud_colors = RNG.integers(0, 256, size=(20, 3), dtype=np.uint8)
    np.testing.assert_array_equal(solver.as_surface(trimesh.PointCloud(points, colors=cloud_colors)).colors,
                                  cloud_colors / 255.0)
    assert solver.as_surface(trimesh.PointCloud(points)).colors is None
    face_colored = trimesh.creation.box()
    face_colored.visual.face_colors = [255, 0, 0, 255]
    assert solver.as_surface(face_colored).colors is None  # face colors are not per-vertex


# ------------------------------------------------------------------ PLY
@pytest.mark.parametrize("alpha", [False, True])
def test_ply_mesh_uchar_colors_round_trip(tmp_path, alpha):
    mesh = trimesh.creation.icosphere(1)
    colors = _mesh_u8(mesh)
    if alpha:
        colors[:, 3] = RNG.integers(0, 256, len(colors))
    mesh.visual.vertex_colors = colors
    path = tmp_path / "mesh.ply"
    path.write_bytes(mesh.export(file_type="ply"))
    s = solver.load_surface(path)
    assert s.is_mesh
    np.testing.assert_allclose(s.vertices, mesh.vertices, atol=1e-6)  # PLY stores float32
    np.testing.assert_array_equal(s.colors, colors[:, :3] / 255.0)


def test_ply_point_cloud_colors_round_trip():
    points = RNG.random((30, 3))
    colors = RNG.integers(0, 256, size=(30, 3), dtype=np.uint8)
    data = trimesh.PointCloud(points, colors=colors).export(file_type="ply")
    s = solver.load_surface(data, file_type="ply")
    assert not s.is_mesh
    np.testing.assert_array_equal(s.colors, colors / 255.0)


def test_ply_float_colors():
    points = RNG.random((5, 3))
    colors = np.round(RNG.random((5, 3)) * 255) / 255  # what 8 bits keep
    rows = "\n".join(" ".join(f"{x:.9g}" for x in (*p, *c)) for p, c in zip(points, colors))
    text = ("ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
            f"property float red\nproperty float green\nproperty float blue\nend_header\n{rows}\n")
    s = solver.load_surface(text.encode(), file_type="ply")
    np.testing.assert_allclose(s.colors, colors, atol=1e-6)


# ------------------------------------------------------------------ OBJ
def test_obj_vertex_colors_round_trip():
    mesh = _quad_grid()
    colors = np.round(RNG.random((4, 3)) * 255) / 255
    lines = [f"v {x:.9g} {y:.9g} {z:.9g} {r:.9g} {g:.9g} {b:.9g}"
             for (x, y, z), (r, g, b) in zip(mesh.vertices, colors)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    s = solver.load_surface("\n".join(lines).encode(), file_type="obj")
    np.testing.assert_array_equal(s.faces, mesh.faces)
    np.testing.assert_allclose(s.colors, colors, atol=1e-9)


def test_obj_without_colors_has_none():
    mesh = trimesh.creation.icosphere(1)
    s = solver.load_surface(mesh.export(file_type="obj").encode(), file_type="obj")
    assert s.colors is None


# ------------------------------------------------------------------ glTF COLOR_0
def _glb_with_color(vertices: np.ndarray, faces: np.ndarray, color: np.ndarray, component: int,
                    normalized: bool, stride: int | None = None) -> bytes:
    """A minimal GLB: POSITION float, indices uint32, COLOR_0 of the given raw array and component type."""
    pos = np.ascontiguousarray(vertices, dtype=np.float32).tobytes()
    idx = np.ascontiguousarray(faces, dtype=np.uint32).tobytes()
    col = np.ascontiguousarray(color).tobytes()
    if stride is not None:  # interleave padding after every color
        width = color.shape[1] * color.itemsize
        rows = [col[i * width:(i + 1) * width] + b"\0" * (stride - width) for i in range(len(color))]
        col = b"".join(rows)

    def pad(b):
        return b + b"\0" * (-len(b) % 4)

    blob = pad(pos) + pad(idx) + pad(col)
    views = [{"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
             {"buffer": 0, "byteOffset": len(pad(pos)), "byteLength": len(idx)},
             {"buffer": 0, "byteOffset": len(pad(pos)) + len(pad(idx)), "byteLength": len(col)}]
    if stride is not None:
        views[2]["byteStride"] = stride
    kind = {3: "VEC3", 4: "VEC4"}[color.shape[1]]
    color_acc = {"bufferView": 2, "componentType": component, "count": len(color), "type": kind}
    if normalized:
        color_acc["normalized"] = True
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
           "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "COLOR_0": 2}, "indices": 1}]}],
           "accessors": [{"bufferView": 0, "componentType": 5126, "count": len(vertices), "type": "VEC3",
                          "min": vertices.min(0).tolist(), "max": vertices.max(0).tolist()},
                         {"bufferView": 1, "componentType": 5125, "count": faces.size, "type": "SCALAR"},
                         color_acc],
           "bufferViews": views, "buffers": [{"byteLength": len(blob)}]}
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    return (struct.pack("<III", 0x46546C67, 2, total) + struct.pack("<II", len(text), 0x4E4F534A) + text
            + struct.pack("<II", len(blob), 0x004E4942) + blob)


@pytest.mark.parametrize("component, dtype, scale, width, stride", [
    (5126, np.float32, 1.0, 3, None),
    (5126, np.float32, 1.0, 4, None),
    (5121, np.uint8, 255.0, 4, None),
    (5121, np.uint8, 255.0, 3, 4),
    (5123, np.uint16, 65535.0, 4, None),
    (5126, np.float32, 1.0, 3, 16),
])
def test_glb_color_0_round_trip(component, dtype, scale, width, stride):
    mesh = trimesh.creation.icosphere(1)
    linear = RNG.random((len(mesh.vertices), width))
    raw = (linear * scale).round().astype(dtype) if scale > 1 else linear.astype(dtype)
    data = _glb_with_color(mesh.vertices, mesh.faces, raw, component, normalized=scale > 1, stride=stride)
    s = solver.load_surface(data, file_type="glb")
    np.testing.assert_allclose(s.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(s.faces, mesh.faces)
    expected = linear_to_srgb(raw[:, :3].astype(np.float64) / scale)  # COLOR_0 is linear; Surface colors sRGB
    np.testing.assert_allclose(s.colors, expected, atol=1e-6)


def test_glb_of_several_meshes_keeps_colors_at_8_bits():
    a, b = trimesh.creation.icosphere(1), trimesh.creation.box()
    b.apply_translation([3, 0, 0])
    ca, cb = _mesh_u8(a), _mesh_u8(b)
    a.visual.vertex_colors, b.visual.vertex_colors = ca, cb
    s = solver.load_surface(trimesh.Scene([a, b]).export(file_type="glb"), file_type="glb")
    assert len(s.vertices) == len(a.vertices) + len(b.vertices)
    first_a = np.allclose(s.vertices[:len(a.vertices)], a.vertices, atol=1e-6)
    stacked = np.vstack([ca, cb] if first_a else [cb, ca])  # the scene's order
    np.testing.assert_allclose(s.colors, linear_to_srgb(stacked[:, :3] / 255.0), atol=1e-9)


def test_srgb_transfer_functions_are_inverse():
    x = np.linspace(0, 1, 1001)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-12)
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.21404, abs=1e-5)


# ------------------------------------------------------------------ XYZ
def _xyz(points, extra, fmt="{:.9g}") -> bytes:
    return "\n".join(" ".join(fmt.format(x) for x in (*p, *e)) for p, e in zip(points, extra)).encode()


def test_xyz_colors_0_255_and_0_1():
    points = RNG.random((10, 3))
    u8 = RNG.integers(0, 256, size=(10, 3))
    u8[0] = [255, 2, 3]  # decides 0-255 ints
    s = solver.load_surface(_xyz(points, u8), file_type="xyz")
    np.testing.assert_array_equal(s.colors, u8 / 255.0)
    unit = RNG.random((10, 3)) * 0.9
    s = solver.load_surface(_xyz(points, unit), file_type="xyz")
    np.testing.assert_allclose(s.colors, unit, atol=1e-8)
    np.testing.assert_allclose(s.vertices, points, atol=1e-8)


def test_xyz_other_columns_are_not_colors():
    points = RNG.random((10, 3))
    normals = RNG.normal(size=(10, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    assert solver.load_surface(_xyz(points, normals), file_type="xyz").colors is None        # negative components
    assert solver.load_surface(_xyz(points, np.abs(normals)), file_type="xyz").colors is None  # unit rows
    assert solver.load_surface(_xyz(points, RNG.random((10, 3)) * 300), file_type="xyz").colors is None
    assert solver.load_surface(_xyz(points, [[]] * 10), file_type="xyz").colors is None
    ragged = _xyz(points[:5], RNG.integers(0, 256, (5, 3))) + b"\n" + _xyz(points[5:], [[]] * 5)
    assert solver.load_surface(ragged, file_type="xyz").colors is None  # not every line has them
    labels = _xyz(points, [["a", "b", "c"]] * 10, fmt="{}")
    assert solver.load_surface(labels, file_type="xyz").colors is None


# ------------------------------------------------------------------ textures
def test_bilinear_sampling_on_a_checker():
    np.testing.assert_array_equal(sample_texture(CHECKER, CENTRES), CHECKER.reshape(4, 3) / 255.0)
    halfway = sample_texture(CHECKER, np.array([[0.5, 0.75]]))  # between red and green
    np.testing.assert_allclose(halfway, [[0.5, 0.5, 0.0]])
    wrapped = sample_texture(CHECKER, CENTRES + 1.0)  # REPEAT
    np.testing.assert_allclose(wrapped, CHECKER.reshape(4, 3) / 255.0, atol=1e-12)


def _textured_quad(uv: np.ndarray) -> trimesh.Trimesh:
    mesh = _quad_grid()
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(CHECKER),
                                                   baseColorFactor=[1.0, 1.0, 1.0, 1.0])
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return mesh


def test_glb_base_color_texture_is_sampled():
    data = _textured_quad(CENTRES).export(file_type="glb")
    s = solver.load_surface(data, file_type="glb")
    assert len(s.vertices) == 4
    np.testing.assert_allclose(s.colors, CHECKER.reshape(4, 3) / 255.0, atol=1e-6)


def test_glb_base_color_factor_multiplies_in_linear_light():
    mesh = _quad_grid()
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(CHECKER),
                                                   baseColorFactor=[1.0, 0.5, 1.0, 1.0])
    mesh.visual = trimesh.visual.TextureVisuals(uv=CENTRES, material=material)
    s = solver.load_surface(mesh.export(file_type="glb"), file_type="glb")
    expected = CHECKER.reshape(4, 3) / 255.0
    expected[:, 1] = linear_to_srgb(srgb_to_linear(expected[:, 1]) * (128 / 255))  # trimesh keeps 8-bit factors
    np.testing.assert_allclose(s.colors, expected, atol=1e-6)


def _write_textured_obj(folder, uv_lines: list[str], faces: list[str]) -> None:
    verts = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "v 1 1 0.2"]
    (folder / "quad.obj").write_text("\n".join(["mtllib quad.mtl", *verts, *uv_lines, "usemtl checker", *faces]))
    (folder / "quad.mtl").write_text("newmtl checker\nKd 1 1 1\nmap_Kd checker.png\n")
    Image.fromarray(CHECKER).save(folder / "checker.png")


def test_obj_mtl_texture_is_sampled(tmp_path):
    # quad vertices (0,0) (1,0) (0,1) (1,1) get the texel centres blue, white, red, green
    uv = [f"vt {u} {v}" for u, v in CENTRES[[2, 3, 0, 1]]]
    _write_textured_obj(tmp_path, uv, ["f 1/1 2/2 4/4", "f 1/1 4/4 3/3"])
    s = solver.load_surface(tmp_path / "quad.obj")
    np.testing.assert_array_equal(s.faces, _quad_grid().faces)
    np.testing.assert_allclose(s.colors, CHECKER.reshape(4, 3)[[2, 3, 0, 1]] / 255.0, atol=1e-9)
    # from bytes the .mtl and image cannot be found: the geometry loads, without colors
    assert solver.load_surface((tmp_path / "quad.obj").read_bytes(), file_type="obj").colors is None


def test_uv_seams_do_not_change_the_vertex_count_or_order(tmp_path):
    # vertex 1 has two UVs (a seam): the loader keeps 4 vertices in file order, one UV each
    uv = [f"vt {u} {v}" for u, v in CENTRES] + ["vt 0.9 0.1"]
    _write_textured_obj(tmp_path, uv, ["f 1/1 2/2 4/4", "f 1/5 4/4 3/3"])
    textured = solver.load_surface(tmp_path / "quad.obj")
    plain = _quad_grid()
    np.testing.assert_array_equal(textured.vertices, plain.vertices)
    np.testing.assert_array_equal(textured.faces, plain.faces)
    assert textured.colors.shape == (4, 3)
    glb = solver.load_surface(_textured_quad(RNG.random((4, 2))).export(file_type="glb"), file_type="glb")
    np.testing.assert_allclose(glb.vertices, plain.vertices, atol=1e-6)


def test_an_undecodable_texture_leaves_the_geometry_without_colors():
    mesh = _quad_grid()
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(CHECKER))
    mesh.visual = trimesh.visual.TextureVisuals(uv=CENTRES, material=material)
    data = mesh.export(file_type="glb")
    png = io.BytesIO()
    Image.fromarray(CHECKER).save(png, format="PNG")
    start = data.find(png.getvalue()[:16])
    assert start > 0
    broken = data[:start + 16] + b"\0" * (len(png.getvalue()) - 16) + data[start + len(png.getvalue()):]
    s = solver.load_surface(broken, file_type="glb")
    assert len(s.vertices) == 4 and s.colors is None


def test_textured_parts_of_a_scene_are_sampled_in_scene_order():
    a, b = _textured_quad(CENTRES), _textured_quad(CENTRES[::-1])
    b.apply_translation([3, 0, 0])
    s = solver.load_surface(trimesh.Scene([a, b]).export(file_type="glb"), file_type="glb")
    assert len(s.vertices) == 8
    first_a = np.allclose(s.vertices[:4], a.vertices, atol=1e-6)
    texels = CHECKER.reshape(4, 3) / 255.0
    expected = np.vstack([texels, texels[::-1]] if first_a else [texels[::-1], texels])
    np.testing.assert_allclose(s.colors, expected, atol=1e-6)


def test_a_texture_over_the_pixel_limit_is_not_decoded(monkeypatch):
    monkeypatch.setattr(solver.colors, "MAX_TEXTURE_PIXELS", 3)
    s = solver.load_surface(_textured_quad(CENTRES).export(file_type="glb"), file_type="glb")
    assert len(s.vertices) == 4 and s.colors is None
