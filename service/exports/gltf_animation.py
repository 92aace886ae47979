"""An animated binary glTF: one mesh (or point cloud) with a morph target per frame (and optionally more such
meshes, AnimatedLayer, played by the same animation).

    base       (N, 3)    the template's vertices (the mesh's POSITION)
    frames     (T, N, 3) the template deformed into every frame
    morph target t: POSITION displacement frames[t] - base
    animation "sequence": node weights keyed at t / frame_rate seconds, one-hot e_t, LINEAR, so a
    player shows frames[t] at time t / frame_rate and blends linearly in between

The mesh's default weights are e_0 (a viewer without animation support shows the first frame), and
`mesh.extras.targetNames` names the targets "frame_000", ... (read by three.js and Blender).
With `colors` (the template's, (N, 3) sRGB in [0, 1]) the primitive has COLOR_0: float VEC3, linear
as glTF requires (`add_vertex_colors` gives any one-buffer GLB the same attribute).
Vertex count and order are the template's, exactly. trimesh cannot write morph targets, so the
document is assembled here from the glTF 2.0 specification.
"""
from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np

from solver.colors import srgb_to_linear

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT, UNSIGNED_INT = 5126, 5125
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
MODE_POINTS, MODE_TRIANGLES = 0, 4
MIN_FRAME_RATE, MAX_FRAME_RATE = 1e-3, 1000.0
"""The animation's frames per second: below, float32 key times overflow (1e-40 gave inf); above, they collapse."""


@dataclass(frozen=True, eq=False)
class AnimatedLayer:
    """One more animated mesh (or point cloud) of a GLB: its own node, mesh and morph targets, played by the same
    animation: base (N, 3), faces (F, 3) or None, frames (T, N, 3), colors (N, 3) sRGB or None."""

    name: str
    base: np.ndarray
    faces: np.ndarray | None
    frames: np.ndarray
    colors: np.ndarray | None = None


def animated_glb_bytes(base: np.ndarray, faces: np.ndarray | None, frames: np.ndarray,
                       frame_rate: float = 10.0, name: str = "sequence", colors: np.ndarray | None = None,
                       layers: tuple[AnimatedLayer, ...] = ()) -> bytes:
    """base (N, 3), faces (F, 3) or None (a point cloud), frames (T, N, 3), colors (N, 3) or None -> GLB bytes.

    The first node and mesh are this template's; each of `layers` (with T frames as well) adds a node and mesh of
    its own after it, and the animation's one sampler drives the weights of every node."""
    if not MIN_FRAME_RATE <= frame_rate <= MAX_FRAME_RATE:
        raise ValueError(f"frame_rate must be in [{MIN_FRAME_RATE:g}, {MAX_FRAME_RATE:g}], got {frame_rate!r}")
    layers = (AnimatedLayer(name, base, faces, frames, colors), *layers)
    num_frames = None                                                  # the first layer's
    blob = _Blob()
    accessors: list[dict] = []

    def accessor(view: int, component: int, kind: str, n: int, offset: int = 0, lo=None, hi=None) -> int:
        acc = {"bufferView": view, "byteOffset": offset, "componentType": component, "count": n, "type": kind}
        if lo is not None:
            acc["min"], acc["max"] = [float(v) for v in np.atleast_1d(lo)], [float(v) for v in np.atleast_1d(hi)]
        accessors.append(acc)
        return len(accessors) - 1

    meshes = []
    for layer in layers:
        layer_base = np.ascontiguousarray(layer.base, dtype=np.float32)
        layer_frames = np.asarray(layer.frames, dtype=np.float32)
        if (layer_base.ndim != 2 or layer_base.shape[1] != 3 or layer_frames.ndim != 3
                or layer_frames.shape[1:] != layer_base.shape):
            raise ValueError(f"base must be (N, 3) and frames (T, N, 3); got {layer_base.shape} and "
                             f"{layer_frames.shape}")
        if num_frames is None:
            num_frames = len(layer_frames)
        elif len(layer_frames) != num_frames:
            raise ValueError(f"every layer needs {num_frames} frames; {layer.name!r} has {len(layer_frames)}")
        meshes.append(_primitive(blob, accessor, layer_base, layer.faces, layer_frames, layer.colors))
    times = (np.arange(num_frames, dtype=np.float32) / np.float32(frame_rate))
    time_accessor = accessor(blob.add(times), FLOAT, "SCALAR", num_frames, lo=times.min(), hi=times.max())
    weights = np.eye(num_frames, dtype=np.float32).reshape(-1)  # keyframe k: one-hot e_k, T weights each
    weight_accessor = accessor(blob.add(weights), FLOAT, "SCALAR", len(weights))
    names = [f"frame_{t:03d}" for t in range(num_frames)]
    document = {
        "asset": {"version": "2.0", "generator": "deformreg"},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(layers)))}],
        "nodes": [{"mesh": k, "name": layer.name} for k, layer in enumerate(layers)],
        "meshes": [{"name": layer.name, "primitives": [primitive], "weights": [1.0] + [0.0] * (num_frames - 1),
                    "extras": {"targetNames": names}} for layer, primitive in zip(layers, meshes)],
        "animations": [{"name": name,
                        "channels": [{"sampler": 0, "target": {"node": k, "path": "weights"}}
                                     for k in range(len(layers))],
                        "samplers": [{"input": time_accessor, "output": weight_accessor,
                                      "interpolation": "LINEAR"}]}],
        "accessors": accessors,
        "bufferViews": blob.views,
        "buffers": [{"byteLength": blob.size}],
    }
    return _glb(document, blob.bytes())


def _primitive(blob, accessor, base: np.ndarray, faces, frames: np.ndarray, colors) -> dict:
    """The primitive of one layer: POSITION base (N, 3) float32, COLOR_0, indices, a morph target per frame of
    frames (T, N, 3) float32 (its displacement from base)."""
    count = len(base)
    position = accessor(blob.add(base, ARRAY_BUFFER), FLOAT, "VEC3", count, lo=base.min(0), hi=base.max(0))
    primitive: dict = {"attributes": {"POSITION": position}, "mode": MODE_POINTS}
    if colors is not None:
        linear = _linear_colors(colors, count)
        primitive["attributes"]["COLOR_0"] = accessor(blob.add(linear, ARRAY_BUFFER), FLOAT, "VEC3", count)
    if faces is not None and len(faces):
        indices = np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1)
        primitive["indices"] = accessor(blob.add(indices, ELEMENT_ARRAY_BUFFER), UNSIGNED_INT, "SCALAR", len(indices))
        primitive["mode"] = MODE_TRIANGLES
    displacement = np.ascontiguousarray(frames - base[None])
    view = blob.add(displacement, ARRAY_BUFFER, stride=12)
    stride = count * 12
    primitive["targets"] = [
        {"POSITION": accessor(view, FLOAT, "VEC3", count, offset=t * stride,
                              lo=displacement[t].min(0), hi=displacement[t].max(0))}
        for t in range(len(frames))]
    return primitive


class _Blob:
    """The binary chunk, built as 4-byte aligned buffer views."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []

    def add(self, array: np.ndarray, target: int | None = None, stride: int | None = None) -> int:
        data = np.ascontiguousarray(array).tobytes()
        view = {"buffer": 0, "byteOffset": self.size, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        if stride is not None:  # required when several vertex accessors share the view
            view["byteStride"] = stride
        self.views.append(view)
        pad = -len(data) % 4
        self._parts.append(data + b"\0" * pad)
        self.size += len(data) + pad
        return len(self.views) - 1

    def bytes(self) -> bytes:
        return b"".join(self._parts)


def _linear_colors(colors: np.ndarray, count: int) -> np.ndarray:
    """sRGB colors (count, 3) in [0, 1] as glTF's linear float32 COLOR_0 data."""
    colors = np.asarray(colors, dtype=np.float64)
    if colors.shape != (count, 3):
        raise ValueError(f"colors must be ({count}, 3), got {colors.shape}")
    return np.ascontiguousarray(srgb_to_linear(np.clip(colors, 0.0, 1.0)), dtype=np.float32)


def add_vertex_colors(glb: bytes, colors: np.ndarray) -> bytes:
    """A GLB of one buffer with COLOR_0 (float VEC3, linear) added to every primitive of its first mesh;
    `colors` (N, 3) sRGB in [0, 1], N the primitives' vertex count (the GLBs export.glb_bytes writes)."""
    document, binary = read_glb(glb)
    primitives = document["meshes"][0]["primitives"]
    count = document["accessors"][primitives[0]["attributes"]["POSITION"]]["count"]
    data = _linear_colors(colors, count).tobytes()
    binary = binary + b"\0" * (-len(binary) % 4)
    views = document.setdefault("bufferViews", [])
    views.append({"buffer": 0, "byteOffset": len(binary), "byteLength": len(data), "target": ARRAY_BUFFER})
    accessors = document.setdefault("accessors", [])
    accessors.append({"bufferView": len(views) - 1, "byteOffset": 0, "componentType": FLOAT, "count": count,
                      "type": "VEC3"})
    for primitive in primitives:
        primitive["attributes"]["COLOR_0"] = len(accessors) - 1
    binary += data
    document["buffers"][0]["byteLength"] = len(binary)
    return _glb(document, binary)


def _glb(document: dict, binary: bytes) -> bytes:
    text = json.dumps(document, separators=(",", ":"), allow_nan=False).encode("utf-8")
    text += b" " * (-len(text) % 4)
    binary += b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join([struct.pack("<III", GLB_MAGIC, 2, total), struct.pack("<II", len(text), CHUNK_JSON), text,
                     struct.pack("<II", len(binary), CHUNK_BIN), binary])


def read_glb(data: bytes) -> tuple[dict, bytes]:
    """(document, binary chunk) of GLB bytes; raises ValueError on anything but a well-formed GLB 2.0."""
    if len(data) < 20:
        raise ValueError("too short for a GLB")
    magic, version, total = struct.unpack_from("<III", data, 0)
    if magic != GLB_MAGIC or version != 2 or total != len(data):
        raise ValueError("not a GLB 2.0 file (magic, version or length)")
    length, kind = struct.unpack_from("<II", data, 12)
    if kind != CHUNK_JSON:
        raise ValueError("the first chunk is not JSON")
    document = json.loads(data[20:20 + length])
    binary = b""
    offset = 20 + length
    if offset + 8 <= len(data):
        blen, bkind = struct.unpack_from("<II", data, offset)
        if bkind == CHUNK_BIN:
            binary = data[offset + 8: offset + 8 + blen]
    return document, binary


def accessor_array(document: dict, binary: bytes, index: int) -> np.ndarray:
    """An accessor's data as an array ((count, k) for VECk, (count,) for SCALAR); tightly packed views only."""
    acc = document["accessors"][index]
    view = document["bufferViews"][acc["bufferView"]]
    dtype = {FLOAT: np.float32, UNSIGNED_INT: np.uint32}[acc["componentType"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc["type"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    values = np.frombuffer(binary, dtype=dtype, count=acc["count"] * width, offset=start)
    return values.reshape(acc["count"], width) if width > 1 else values
