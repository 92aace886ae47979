"""Read surfaces from files: PLY, OBJ, OFF, STL, GLB/glTF, and XYZ text for points.

Vertex order is kept exactly (trimesh `process=False, maintain_order=True`), so a
correspondence by index survives a round trip.
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import BinaryIO

import numpy as np
import trimesh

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
    try:
        loaded = trimesh.load(stream, file_type=file_type, process=False, maintain_order=True)
        if isinstance(loaded, trimesh.Scene):
            loaded = _flatten_scene(loaded, file_type, name)
    except InvalidGeometryError:
        raise
    except Exception as exc:  # trimesh raises many unrelated types on corrupt input
        raise InvalidGeometryError(f"{name}: could not parse the {file_type.upper()} file ({_short(exc)})") from exc
    return _to_surface(loaded, file_type, name)


def _flatten_scene(scene: trimesh.Scene, file_type: str, name: str):
    """One mesh or one point cloud from a scene (transforms applied; several meshes are concatenated)."""
    parts = list(scene.dump()) if scene.geometry else []
    if not parts:
        raise InvalidGeometryError(f"{name}: the {file_type.upper()} file holds no geometry")
    meshes = [p for p in parts if isinstance(p, trimesh.Trimesh)]
    clouds = [p for p in parts if isinstance(p, trimesh.PointCloud)]
    if meshes and not clouds:
        return meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)
    if clouds and not meshes:
        return trimesh.PointCloud(np.vstack([c.vertices for c in clouds]))
    raise InvalidGeometryError(f"{name}: the file mixes meshes and point clouds; upload one kind")


def _to_surface(loaded, file_type: str, name: str) -> Surface:
    if isinstance(loaded, trimesh.Trimesh):
        faces = loaded.faces if len(loaded.faces) else None
        return validate_surface(loaded.vertices, faces, name=name)
    if isinstance(loaded, trimesh.PointCloud):
        return validate_surface(loaded.vertices, None, name=name)
    vertices = getattr(loaded, "vertices", None)
    if vertices is None:
        raise InvalidGeometryError(f"{name}: the {file_type.upper()} file holds no vertices")
    return validate_surface(vertices, None, name=name)


def _load_xyz(stream: BinaryIO, name: str) -> Surface:
    """Whitespace- or comma-separated text, one point per line; extra columns (normals, colours) are ignored."""
    try:
        text = stream.read().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidGeometryError(f"{name}: XYZ files must be UTF-8 text") from exc
    rows = []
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
    if not rows:
        raise InvalidGeometryError(f"{name}: the XYZ file holds no points")
    return validate_surface(np.asarray(rows), None, name=name)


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
