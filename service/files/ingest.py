"""Parse and validate an uploaded file, then store it as arrays. Runs in a separate process.

`choose_format` decides the format from the extension (or, without one, from the first
bytes). `ingest` loads the file with solver.load_surface (from memory, so a glTF can never
pull in files by relative URI), checks the vertex limit and writes `<id>.npz` atomically:
`vertices` (V, 3) float64, `faces` (F, 3) int64 (none for points), and `colors` (V, 3) float32
in [0, 1] (sRGB) only when the file has colors.
"""
from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

import solver

from .atomic import atomic_write_bytes
from .precheck import check_declared_sizes

PARSER_FAILURES = (ValueError, TypeError, IndexError, KeyError, AttributeError, AssertionError, OverflowError,
                   ZeroDivisionError, struct.error, UnicodeError)
"""What trimesh's loaders raise on malformed input (found by tests/service/test_hostile_files.py). Anything
else (MemoryError, OSError) is not the file's fault and keeps its own meaning."""


@dataclass(frozen=True)
class GeometryInfo:
    kind: str
    num_vertices: int
    num_faces: int
    bounds: list[list[float]]
    has_colors: bool = False


def choose_format(extension: str, head: bytes) -> str:
    """The file type to parse with; raises solver.UnsupportedFormatError."""
    if extension:
        return solver.format_from_name(f"upload.{extension}")
    sniffed = solver.sniff_format(head)
    if sniffed is None:
        raise solver.UnsupportedFormatError(
            "the file has no extension and its content is not a recognised format; "
            f"supported: {', '.join(solver.SUPPORTED_FORMATS)}")
    return sniffed


def ingest(upload_path: str, file_type: str, out_path: str, max_vertices: int) -> GeometryInfo:
    """Load and validate the upload, write the arrays to `out_path`; raises solver.InvalidGeometryError."""
    data = Path(upload_path).read_bytes()
    if file_type == "gltf":
        _refuse_external_references(data)
    check_declared_sizes(data, file_type, max_vertices)
    try:
        surface = solver.load_surface(data, file_type=file_type, name="upload")
    except solver.DeformregError:
        raise
    except PARSER_FAILURES as exc:  # the loader tripped on a malformed file outside its own guard
        raise solver.InvalidGeometryError(
            f"upload: could not read the {file_type.upper()} file ({type(exc).__name__}: {str(exc)[:160]})") from exc
    if len(surface.vertices) > max_vertices:
        raise solver.InvalidGeometryError(
            f"upload: {len(surface.vertices)} vertices exceed the limit of {max_vertices}")
    faces = surface.faces if surface.faces is not None else np.zeros((0, 3), dtype=np.int64)
    arrays = {"vertices": surface.vertices, "faces": faces}
    if surface.colors is not None:
        arrays["colors"] = surface.colors.astype(np.float32)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    atomic_write_bytes(Path(out_path), buffer.getvalue())
    return GeometryInfo(kind=surface.kind, num_vertices=int(len(surface.vertices)),
                        num_faces=int(len(faces)), bounds=surface.bounds.tolist(),
                        has_colors=surface.colors is not None)


def _refuse_external_references(data: bytes) -> None:
    """A .gltf may point at other files by URI; the service never follows them (upload a GLB instead)."""
    try:
        doc = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise solver.InvalidGeometryError(f"upload: the glTF file is not valid JSON ({exc})") from exc
    if not isinstance(doc, dict):
        raise solver.InvalidGeometryError("upload: the glTF file is not a JSON object")
    for key in ("buffers", "images"):
        items = doc.get(key) or []
        for item in items if isinstance(items, list) else []:
            uri = item.get("uri") if isinstance(item, dict) else None
            if isinstance(uri, str) and not uri.startswith("data:"):
                raise solver.InvalidGeometryError(
                    "upload: the glTF file refers to external files; embed its buffers as data: URIs "
                    "or upload it as GLB")


def load_stored(path: Path | BinaryIO) -> solver.Surface:
    """Read a geometry written by `ingest` (its path, or its bytes as a file) back as a Surface (no
    re-validation needed); colors (float64) when it has them."""
    with np.load(path, allow_pickle=False) as npz:
        vertices, faces = npz["vertices"], npz["faces"]
        colors = npz["colors"].astype(np.float64) if "colors" in npz.files else None
    return solver.Surface(vertices=vertices, faces=faces if len(faces) else None, colors=colors)
