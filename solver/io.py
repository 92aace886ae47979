"""Read surfaces from files: PLY, OBJ, OFF, STL, GLB/glTF, and XYZ text for points.

Vertex order is kept exactly (trimesh `process=False, maintain_order=True`), so a
correspondence by index survives a round trip.

Colors, when the file has them, become `Surface.colors` ((V, 3) in [0, 1], sRGB):
PLY `red green blue [alpha]` (uchar, or float in [0, 1]); OBJ `v x y z r g b`; glTF
`COLOR_0` (linear by the glTF specification, so converted to sRGB; read at full precision from a GLB of one
mesh primitive, at 8 bits per channel otherwise);
a glTF `baseColorTexture` or an OBJ material's `map_Kd` image sampled at the vertices' UVs
(an OBJ's .mtl and image are found only when loading from a path); XYZ columns 4-6 (see
`_load_xyz`). A vertex on a UV seam keeps the one UV the loader gives it: texture loading never
changes the vertex count or order.
"""
from __future__ import annotations

import io
import json
import os
import struct
from pathlib import Path
from typing import BinaryIO

import numpy as np
import trimesh

from .colors import linear_to_srgb, trimesh_colors, unit_values, validate_colors
from .errors import InvalidGeometryError, InvalidLandmarksError, UnsupportedFormatError
from .geometry import Surface, validate_surface

MESH_FORMATS = ("ply", "obj", "off", "stl", "glb", "gltf")
POINT_FORMATS = ("xyz",)
SUPPORTED_FORMATS = MESH_FORMATS + POINT_FORMATS


def format_from_name(filename: str) -> str:
    """The lower-case extension of `filename`, checked against SUPPORTED_FORMATS."""
    ext = Path(filename).suffix.lower().lstrip(".")
    if ext not in SUPPORTED_FORMATS:
        shown = ext or "(none)"
        raise UnsupportedFormatError(
            f"unsupported file type '{shown}'; supported: {', '.join(SUPPORTED_FORMATS)}"
        )
    return ext


def sniff_format(head: bytes) -> str | None:
    """Guess a format from the first bytes of a file, or None when unsure."""
    if head.startswith(b"glTF"):
        return "glb"
    if head.startswith(b"ply"):
        return "ply"
    if head.startswith(b"OFF") or head.startswith(b"COFF") or head.startswith(b"NOFF"):
        return "off"
    stripped = head.lstrip()
    if stripped.startswith(b"solid") or stripped.startswith(b"{"):
        return "stl" if stripped.startswith(b"solid") else "gltf"
    text = stripped[:200]
    if text.startswith((b"v ", b"#", b"o ", b"mtllib", b"g ")):
        return "obj"
    return None


def load_surface(source: str | os.PathLike | BinaryIO | bytes, file_type: str | None = None,
                 *, name: str = "geometry") -> Surface:
    """Load a mesh or point cloud from a path, a binary file object or bytes.

    `file_type` overrides the extension; it is required for file objects and bytes.
    Raises UnsupportedFormatError or InvalidGeometryError with a readable message.
    """
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            raise InvalidGeometryError(f"{name}: {path} is a folder, not a geometry file")
        file_type = file_type or format_from_name(path.name)
        with open(path, "rb") as fh:
            return _load_stream(fh, file_type, name)
    if file_type is None:
        raise UnsupportedFormatError(f"{name}: file_type is required when loading from a stream")
    if isinstance(source, (bytes, bytearray, memoryview)):
        source = io.BytesIO(bytes(source))
    return _load_stream(source, file_type.lower().lstrip("."), name)


def _load_stream(stream: BinaryIO, file_type: str, name: str) -> Surface:
    if file_type not in SUPPORTED_FORMATS:
        raise UnsupportedFormatError(f"{name}: unsupported file type '{file_type}'")
    if file_type == "xyz":
        return _load_xyz(stream, name)
    data = stream.read() if file_type == "glb" else None
    try:
        loaded = trimesh.load(io.BytesIO(data) if data is not None else stream, file_type=file_type,
                              process=False, maintain_order=True)
        if isinstance(loaded, trimesh.Scene):
            vertices, faces, colors = _flatten_scene(loaded, file_type, name)
        else:
            vertices, faces, colors = _arrays(loaded, file_type, name)
    except InvalidGeometryError:
        raise
    except Exception as exc:  # trimesh raises many unrelated types on corrupt input
        raise InvalidGeometryError(f"{name}: could not parse the {file_type.upper()} file ({_short(exc)})") from exc
    if colors is not None and data is not None:
        exact = _glb_color_0(data, len(vertices))
        colors = linear_to_srgb(exact) if exact is not None else colors
    return validate_surface(vertices, faces, colors, name=name)


_GLTF_COMPONENTS = {5126: np.dtype("<f4"), 5121: np.dtype("u1"), 5123: np.dtype("<u2")}


def _glb_color_0(data: bytes, count: int) -> np.ndarray | None:
    """The COLOR_0 of a GLB whose only mesh has one primitive, untextured, as (count, 3) linear float64 at full
    precision (trimesh keeps 8 bits); None for anything else (then trimesh's colors stand)."""
    try:
        length, kind = struct.unpack_from("<II", data, 12)
        if kind != 0x4E4F534A:
            return None
        doc = json.loads(data[20:20 + length])
        (mesh,) = doc["meshes"]
        (primitive,) = mesh["primitives"]
        if "material" in primitive and "baseColorTexture" in (
                doc["materials"][primitive["material"]].get("pbrMetallicRoughness") or {}):
            return None
        acc = doc["accessors"][primitive["attributes"]["COLOR_0"]]
        view = doc["bufferViews"][acc["bufferView"]]
        offset = 20 + length
        blen, bkind = struct.unpack_from("<II", data, offset)
        if bkind != 0x004E4942 or view.get("buffer", 0) != 0 or acc.get("sparse") or acc["count"] != count:
            return None
        dtype = _GLTF_COMPONENTS[acc["componentType"]]
        width = {"VEC3": 3, "VEC4": 4}[acc["type"]]
        stride = view.get("byteStride") or width * dtype.itemsize
        start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
        if start + (count - 1) * stride + width * dtype.itemsize > min(view["byteLength"] + view.get("byteOffset", 0),
                                                                       blen):
            return None
        binary = np.frombuffer(data, dtype=np.uint8, count=blen, offset=offset + 8)
        raw = np.ndarray((count, width), dtype=dtype, buffer=binary, offset=start, strides=(stride, dtype.itemsize))
    except (KeyError, ValueError, TypeError, IndexError, AttributeError, struct.error):
        return None
    return unit_values(raw[:, :3].copy())


def _flatten_scene(scene: trimesh.Scene, file_type: str, name: str):
    """(vertices, faces or None, colors or None) of one mesh or one point cloud from a scene (transforms applied;
    several parts are stacked in order, faces offset; colors only when every part has them)."""
    textured = {}  # the colors of textured geometries, taken before dump() copies them (a copy decodes the image)
    for key, geometry in scene.geometry.items():
        if getattr(getattr(geometry, "visual", None), "kind", None) == "texture":
            textured[key] = _arrays(geometry, file_type, name)[2]
            geometry.visual = trimesh.visual.ColorVisuals()
    parts = list(scene.dump()) if scene.geometry else []
    if not parts:
        raise InvalidGeometryError(f"{name}: the {file_type.upper()} file holds no geometry")
    meshes = [p for p in parts if isinstance(p, trimesh.Trimesh)]
    clouds = [p for p in parts if isinstance(p, trimesh.PointCloud)]
    if bool(meshes) == bool(clouds):
        raise InvalidGeometryError(f"{name}: the file mixes meshes and point clouds; upload one kind")
    pieces = []
    for part in meshes or clouds:
        vertices, faces, colors = _arrays(part, file_type, name)
        key = part.metadata.get("name")
        pieces.append((vertices, faces, textured[key] if key in textured else colors))
    if len(pieces) == 1:
        return pieces[0]
    vertices = np.vstack([v for v, _, _ in pieces])
    faces = None
    if meshes:  # what trimesh.util.concatenate did, without merging the visuals (textures)
        offsets = np.cumsum([0] + [len(v) for v, _, _ in pieces[:-1]])
        faces = np.vstack([np.asarray(f if f is not None else np.zeros((0, 3)), dtype=np.int64).reshape(-1, 3) + o
                           for (_, f, _), o in zip(pieces, offsets)])
    colors = None
    if all(c is not None for _, _, c in pieces):
        colors = np.vstack([c for _, _, c in pieces])
    return vertices, faces, colors


def _arrays(loaded, file_type: str, name: str):
    """(vertices, faces or None, colors (V, 3) float in [0, 1] or None) of one loaded trimesh geometry."""
    if isinstance(loaded, trimesh.Trimesh):
        faces = loaded.faces if len(loaded.faces) else None
    elif isinstance(loaded, trimesh.PointCloud):
        faces = None
    else:
        vertices = getattr(loaded, "vertices", None)
        if vertices is None:
            raise InvalidGeometryError(f"{name}: the {file_type.upper()} file holds no vertices")
        return vertices, None, None
    vertices = np.asarray(loaded.vertices, dtype=np.float64)
    colors = trimesh_colors(loaded)
    if colors is not None:
        colors = validate_colors(colors, len(vertices), name=name)
        if file_type in ("glb", "gltf") and loaded.visual.kind == "vertex":
            colors = linear_to_srgb(colors)  # COLOR_0 is linear; textures are sRGB already
    return vertices, faces, colors


def _load_xyz(stream: BinaryIO, name: str) -> Surface:
    """Whitespace- or comma-separated text, one point per line: `x y z`, optionally more columns.

    Columns 4-6 are read as colors when every line has them and their values say so: all in [0, 1] ->
    0-1 floats; otherwise all integers in [0, 255] -> 0-255 values. Anything else there (normals with
    negative components, other attributes) is ignored, and so are unit-length rows that are not all
    integers (normals, which also lie in [0, 1] when no component is negative). Further columns are
    ignored. A cloud whose 0-255 colors are all 0 or 1 reads as 0-1 floats.
    """
    try:
        text = stream.read().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidGeometryError(f"{name}: XYZ files must be UTF-8 text") from exc
    rows = []
    extra: list[list[str]] = []  # columns 4-6 of every line, while every line has them
    every_line_has_extra = True
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        fields = line.split()
        if len(fields) < 3:
            raise InvalidGeometryError(f"{name}: line {lineno} has {len(fields)} values, expected at least 3")
        try:
            rows.append([float(f) for f in fields[:3]])
        except ValueError as exc:
            raise InvalidGeometryError(f"{name}: line {lineno} is not numeric") from exc
        if every_line_has_extra and len(fields) >= 6:
            extra.append(fields[3:6])
        else:
            every_line_has_extra = False
    if not rows:
        raise InvalidGeometryError(f"{name}: the XYZ file holds no points")
    return validate_surface(np.asarray(rows), None, _xyz_colors(extra if every_line_has_extra else None), name=name)


def _xyz_colors(columns: list[list[str]] | None) -> np.ndarray | None:
    """Columns 4-6 as colors in [0, 1] when they read as colors (see _load_xyz), else None."""
    if not columns:
        return None
    try:
        values = np.array(columns, dtype=np.float64)
    except ValueError:
        return None
    if not np.isfinite(values).all() or values.min() < 0:
        return None
    integral = bool(np.all(values == np.round(values)))
    if values.max() <= 1.0:
        if not integral and np.allclose(np.linalg.norm(values, axis=1), 1.0, atol=1e-3):
            return None  # unit normals
        return values
    if integral and values.max() <= 255:
        return values / 255.0
    return None


def load_landmarks(path: str | os.PathLike, target: Surface | None = None):
    """Read a landmark file: one pair per line.

    Either `source_index x y z` (a target point), or `source_index target_index` (a target
    vertex, which needs `target`). Returns (source_indices (L,) int64, target_points (L, 3)).
    """
    try:
        table = np.loadtxt(path, ndmin=2, comments="#", delimiter=None)
    except ValueError as exc:
        raise InvalidLandmarksError(f"landmark file {path}: not a numeric table") from exc
    if table.shape[1] == 4:
        idx, pts = table[:, 0], table[:, 1:4]
    elif table.shape[1] == 2:
        if target is None:
            raise InvalidLandmarksError("landmark pairs of vertex indices need the target surface")
        tidx = table[:, 1]
        if np.any(tidx != np.round(tidx)) or tidx.min() < 0 or tidx.max() >= len(target.vertices):
            raise InvalidLandmarksError("landmark target indices out of range")
        idx, pts = table[:, 0], target.vertices[tidx.astype(np.int64)]
    else:
        raise InvalidLandmarksError(f"landmark file {path}: expected 2 or 4 columns, got {table.shape[1]}")
    if np.any(idx != np.round(idx)):
        raise InvalidLandmarksError("landmark source indices must be integers")
    return idx.astype(np.int64), np.asarray(pts, dtype=np.float64)


def _short(exc: Exception) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text[:200]
