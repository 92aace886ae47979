"""Allocation bombs: refuse a file whose headers declare more than it holds, before any parser allocates.

A few hundred bytes can declare 10^9 PLY vertices, a 4 GB glTF buffer, or an accessor of 10^9
elements that a loader would zero-fill. `check_declared_sizes(data, file_type, max_vertices)`
reads only the headers and raises solver.InvalidGeometryError when

- PLY: an element's rows cannot fit in the bytes after the header (binary: the fixed row size;
  ASCII: at least two characters per value), or the vertex element passes max_vertices;
- OFF: the header's vertex count passes max_vertices, or vertices plus faces outnumber the lines;
- glTF / GLB: a buffer claims more bytes than the file carries, a bufferView reaches past its
  buffer, an accessor reaches past its bufferView, or an accessor with no data (zero-filled or
  sparse) declares more elements than MAX_ELEMENTS_PER_VERTEX * max_vertices; and (not a size,
  but the loader trips on it) a POSITION accessor that is not VEC3 or indices that are not SCALAR;
- XYZ: more non-comment lines than max_vertices.

OBJ and STL need no check: their loaders allocate in proportion to the bytes actually present
(binary STL's triangle count is checked against the file length by the loader). What remains
(text parsers' own overhead) is bounded by the parser processes' memory cap.
"""
from __future__ import annotations

import json
import re
import struct
from typing import Any

from solver import InvalidGeometryError

MAX_PLY_HEADER_BYTES = 1 << 20
MAX_ELEMENTS_PER_VERTEX = 8
"""An accessor may hold indices (3 per triangle, about 2 triangles per vertex) and not only positions."""

_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2, "uint16": 2,
              "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
_GLTF_COMPONENT = {5120: 1, 5121: 1, 5122: 2, 5123: 2, 5125: 4, 5126: 4}
_GLTF_TYPE = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}


def _bad(detail: str) -> InvalidGeometryError:
    return InvalidGeometryError(f"upload: {detail}")


def check_declared_sizes(data: bytes, file_type: str, max_vertices: int) -> None:
    check = {"ply": _check_ply, "off": _check_off, "glb": _check_glb, "gltf": _check_gltf,
             "xyz": _check_xyz}.get(file_type)
    if check is not None:
        check(data, max_vertices)


# ---------------------------------------------------------------------- PLY
def _check_ply(data: bytes, max_vertices: int) -> None:
    end = data.find(b"end_header", 0, MAX_PLY_HEADER_BYTES)
    if end < 0:
        return  # no header the loader could read either: it fails on its own, without allocating
    newline = data.find(b"\n", end)
    body = len(data) - (newline + 1 if newline >= 0 else len(data))
    lines = data[:end].decode("latin-1").splitlines()
    binary = any(line.strip().startswith("format binary") for line in lines)
    elements: list[list[Any]] = []  # [name, count, fixed bytes per row, values per row]
    for line in lines:
        words = line.split()
        if len(words) == 3 and words[0] == "element":
            try:
                count = int(words[2])
            except ValueError:
                raise _bad(f"the PLY header's element line '{line.strip()[:80]}' has no row count") from None
            if count < 0:
                raise _bad(f"the PLY header declares {count} rows of '{words[1][:40]}'")
            elements.append([words[1], count, 0, 0])
        elif words[:1] == ["property"] and elements:
            el = elements[-1]
            el[3] += 1
            if len(words) >= 5 and words[1] == "list":
                el[2] += _PLY_SIZES.get(words[2], 1)  # the count of an empty list, at least
            elif len(words) >= 3:
                el[2] += _PLY_SIZES.get(words[1], 1)
    for name, count, row_bytes, values in elements:
        if name == "vertex" and count > max_vertices:
            raise _bad(f"the PLY header declares {count} vertices; the limit is {max_vertices}")
        need = count * (row_bytes if binary else 2 * max(values, 1))
        if count and values == 0 and binary:
            need = count  # rows of nothing: nonsense at any size but a small one
        if need > body:
            raise _bad(f"the PLY header declares {count} rows of '{name[:40]}' (at least {need} bytes), "
                       f"but only {body} bytes follow the header")


# ---------------------------------------------------------------------- OFF
_OFF_COUNTS = re.compile(rb"^\s*[CN]?OFF\s*(?:#[^\n]*)?\n(?:\s*#[^\n]*\n|\s*\n)*\s*(\d+)\s+(\d+)", re.ASCII)


def _check_off(data: bytes, max_vertices: int) -> None:
    m = _OFF_COUNTS.match(data[:4096])
    if m is None:
        return
    vertices, faces = int(m.group(1)), int(m.group(2))
    if vertices > max_vertices:
        raise _bad(f"the OFF header declares {vertices} vertices; the limit is {max_vertices}")
    lines = data.count(b"\n") + 1
    if vertices + faces > lines:
        raise _bad(f"the OFF header declares {vertices} vertices and {faces} faces, but the file has "
                   f"only {lines} lines")


# ---------------------------------------------------------------------- XYZ
def _check_xyz(data: bytes, max_vertices: int) -> None:
    if data.count(b"\n") < max_vertices:
        return
    points = sum(1 for line in data.splitlines() if line.strip() and not line.lstrip().startswith(b"#"))
    if points > max_vertices:
        raise _bad(f"the XYZ file has {points} points; the limit is {max_vertices}")


# ---------------------------------------------------------------------- glTF
def _check_glb(data: bytes, max_vertices: int) -> None:
    if len(data) < 20 or data[:4] != b"glTF":
        return
    json_len, json_type = struct.unpack_from("<I4s", data, 12)
    if json_type != b"JSON" or 20 + json_len > len(data):
        raise _bad("the GLB file's JSON chunk is missing or longer than the file")
    doc = _json(data[20:20 + json_len])
    rest = 20 + json_len
    bin_len = 0
    if rest + 8 <= len(data):
        length, kind = struct.unpack_from("<I4s", data, rest)
        if kind == b"BIN\x00":
            bin_len = min(length, len(data) - rest - 8)
    _check_gltf_doc(doc, max_vertices, glb_bin_bytes=bin_len)


def _check_gltf(data: bytes, max_vertices: int) -> None:
    _check_gltf_doc(_json(data), max_vertices, glb_bin_bytes=None)


def _json(raw: bytes) -> dict:
    try:
        doc = json.loads(raw)
    except (UnicodeDecodeError, ValueError) as exc:
        raise _bad(f"the glTF JSON is not valid ({str(exc)[:100]})") from exc
    if not isinstance(doc, dict):
        raise _bad("the glTF JSON is not an object")
    return doc


def _items(doc: dict, key: str) -> list[dict]:
    items = doc.get(key, [])
    if not isinstance(items, list) or not all(isinstance(i, dict) for i in items):
        raise _bad(f"the glTF '{key}' is not a list of objects")
    return items


def _nonneg_int(obj: dict, key: str, where: str, default: int | None = None) -> int:
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise _bad(f"the glTF {where} has no valid '{key}'")
    return value


def _data_uri_bytes(uri: str) -> int:
    head, _, payload = uri.partition(",")
    if head.endswith(";base64"):
        return len(payload) * 3 // 4
    return len(payload)


def _check_gltf_doc(doc: dict, max_vertices: int, *, glb_bin_bytes: int | None) -> None:
    buffers = []
    for i, buf in enumerate(_items(doc, "buffers")):
        declared = _nonneg_int(buf, "byteLength", f"buffer {i}")
        uri = buf.get("uri")
        if isinstance(uri, str) and uri.startswith("data:"):
            present = _data_uri_bytes(uri)
        elif uri is None and glb_bin_bytes is not None and i == 0:
            present = glb_bin_bytes
        else:
            present = 0  # an external file: refused elsewhere, and holds nothing here
        if declared > present:
            raise _bad(f"glTF buffer {i} declares {declared} bytes but the file carries {present}")
        buffers.append(declared)
    views = []
    for i, view in enumerate(_items(doc, "bufferViews")):
        b = _nonneg_int(view, "buffer", f"bufferView {i}")
        offset = _nonneg_int(view, "byteOffset", f"bufferView {i}", 0)
        length = _nonneg_int(view, "byteLength", f"bufferView {i}")
        if b >= len(buffers) or offset + length > buffers[b]:
            raise _bad(f"glTF bufferView {i} reaches past its buffer")
        views.append((length, view.get("byteStride")))
    limit = MAX_ELEMENTS_PER_VERTEX * max_vertices
    accessors = _items(doc, "accessors")
    for m, mesh in enumerate(_items(doc, "meshes")):
        prims = mesh.get("primitives", [])
        for prim in prims if isinstance(prims, list) else []:
            attributes = prim.get("attributes") if isinstance(prim, dict) else None
            pairs = [("POSITION", attributes.get("POSITION") if isinstance(attributes, dict) else None, "VEC3"),
                     ("indices", prim.get("indices") if isinstance(prim, dict) else None, "SCALAR")]
            for role, index, kind in pairs:
                if index is None:
                    continue
                if not isinstance(index, int) or isinstance(index, bool) or not 0 <= index < len(accessors):
                    raise _bad(f"glTF mesh {m} names a {role} accessor that does not exist")
                if accessors[index].get("type") != kind:
                    raise _bad(f"glTF mesh {m}'s {role} accessor is {str(accessors[index].get('type'))[:16]}, "
                               f"not {kind}")
    for i, acc in enumerate(accessors):
        count = _nonneg_int(acc, "count", f"accessor {i}")
        comp = _GLTF_COMPONENT.get(acc.get("componentType"))
        width = _GLTF_TYPE.get(acc.get("type"))
        if comp is None or width is None:
            raise _bad(f"glTF accessor {i} has an unknown componentType or type")
        element = comp * width
        if "bufferView" in acc:
            v = _nonneg_int(acc, "bufferView", f"accessor {i}")
            if v >= len(views):
                raise _bad(f"glTF accessor {i} names a bufferView that does not exist")
            length, stride = views[v]
            stride = stride if isinstance(stride, int) and not isinstance(stride, bool) and stride > 0 else element
            offset = _nonneg_int(acc, "byteOffset", f"accessor {i}", 0)
            need = offset + (count - 1) * max(stride, element) + element if count else 0
            if need > length:
                raise _bad(f"glTF accessor {i} declares {count} elements ({need} bytes) but its bufferView "
                           f"holds {length} bytes")
        elif count > limit:
            raise _bad(f"glTF accessor {i} declares {count} elements without data; the limit is {limit}")
        sparse = acc.get("sparse")
        if sparse is not None:
            if count > limit:
                raise _bad(f"glTF accessor {i} declares {count} sparse elements; the limit is {limit}")
            if not isinstance(sparse, dict) or _nonneg_int(sparse, "count", f"accessor {i}'s sparse") > count:
                raise _bad(f"glTF accessor {i}'s sparse part is malformed")
