"""Result writers: the deformed source as binary glTF, and the result JSON; for a sequence job the
animated GLB (service.exports.gltf_animation), the per-frame JSON and the fused template's GLB.

The GLB keeps the source's vertex count and order exactly: one primitive, no merging,
no reordering (trimesh with process=False); triangles when the source had faces, a glTF
POINTS primitive (mode 0) for point clouds. Positions are float32, as glTF requires. A source with
colors gives the primitive COLOR_0 (float VEC3, linear as glTF requires; see solver.colors);
result.json leaves colors out: they are the source's, unchanged, and in result.glb.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from ..files.atomic import atomic_write_bytes
from .gltf_animation import AnimatedLayer, add_vertex_colors, animated_glb_bytes


def glb_bytes(vertices: np.ndarray, faces: np.ndarray | None, colors: np.ndarray | None = None,
              name: str = "deformed_source") -> bytes:
    """vertices (N, 3), faces (F, 3) or None, colors (N, 3) sRGB in [0, 1] or None -> a GLB with exactly N
    vertices in the given order (and COLOR_0 with colors), its mesh and node named `name`."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if faces is not None and len(faces):
        geometry = trimesh.Trimesh(vertices=vertices, faces=np.asarray(faces, dtype=np.int64),
                                   process=False, validate=False)
    else:
        geometry = trimesh.PointCloud(vertices)
    scene = trimesh.Scene()
    scene.add_geometry(geometry, geom_name=name, node_name=name)
    glb = trimesh.exchange.gltf.export_glb(scene, include_normals=False)
    return glb if colors is None else add_vertex_colors(glb, colors)


def write_glb(path: Path, vertices: np.ndarray, faces: np.ndarray | None, colors: np.ndarray | None = None) -> str:
    """Atomically write the GLB; returns its SHA-256 hex digest."""
    return atomic_write_bytes(Path(path), glb_bytes(vertices, faces, colors))


def result_document(vertices: np.ndarray, target_points: np.ndarray, weights: np.ndarray,
                    metrics: dict[str, Any]) -> dict[str, Any]:
    return {
        "vertices": np.asarray(vertices, dtype=np.float64).tolist(),
        "correspondences": {
            "target_points": np.asarray(target_points, dtype=np.float64).tolist(),
            "weights": np.asarray(weights, dtype=np.float64).tolist(),
        },
        "metrics": json_safe(metrics),
    }


def result_json_bytes(vertices: np.ndarray, target_points: np.ndarray, weights: np.ndarray,
                      metrics: dict[str, Any]) -> bytes:
    """`{"vertices", "correspondences": {"target_points", "weights"}, "metrics"}` as compact UTF-8 JSON."""
    doc = result_document(vertices, target_points, weights, metrics)
    return json.dumps(doc, allow_nan=False, separators=(",", ":")).encode("utf-8")


def write_result_json(path: Path, vertices: np.ndarray, target_points: np.ndarray, weights: np.ndarray,
                      metrics: dict[str, Any]) -> str:
    """Atomically write the result JSON (see result_json_bytes); returns its SHA-256 hex digest."""
    return atomic_write_bytes(Path(path), result_json_bytes(vertices, target_points, weights, metrics))


def json_safe(value: Any) -> Any:
    """Replace NaN/Inf (not valid JSON) by None, numpy scalars by Python numbers, recursively."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.bool_, bool)):
        return bool(value)
    if isinstance(value, (np.integer, int)):
        return int(value)
    if isinstance(value, (np.floating, float)):
        return float(value) if np.isfinite(value) else None
    return value


def sequence_json_bytes(result, metrics: dict[str, Any]) -> bytes:
    """A solver.SequenceResult as the sequence job's result.json, compact: {"template": {"vertices", "origin" (an
    urshape's: [frame, vertex] per point), "mesh" ({"vertices", "faces"}: a point-cloud template meshed, in its
    pose)}, "frames": [{"vertices", "correspondences": {"target_points",
    "weights"}, "metrics"}], "node_trajectories", "node_rest", "metrics"}. Built a frame at a time, so only one
    frame's Python lists exist at once (the same bytes as json.dumps of the whole document; measured on a
    2562-vertex template x 3 frames, 147 bytes per template vertex x frame: peak memory 939 -> 520 bytes per
    value, and less with more frames)."""
    def dumps(value) -> bytes:
        return json.dumps(value, allow_nan=False, separators=(",", ":")).encode("utf-8")

    template: dict[str, Any] = {"vertices": np.asarray(result.template_vertices, dtype=np.float64).tolist()}
    if result.template_origin is not None:  # an urshape: where each template point came from
        template["origin"] = np.asarray(result.template_origin, dtype=np.int64).tolist()
    mesh_faces = result.template_mesh_faces
    if mesh_faces is not None:              # a point-cloud template meshed (SequenceParams.mesh_template)
        template["mesh"] = {"vertices": np.asarray(result.template_mesh_vertices, dtype=np.float64).tolist(),
                            "faces": np.asarray(mesh_faces, dtype=np.int64).tolist()}
    parts = [b'{"template":', dumps(template), b',"frames":[']
    for i, (f, m) in enumerate(zip(result.frames, metrics["frames"])):
        parts.append((b"," if i else b"") + dumps({
            "vertices": np.asarray(f.vertices, dtype=np.float64).tolist(),
            "correspondences": {"target_points": np.asarray(f.target_points, dtype=np.float64).tolist(),
                                "weights": np.asarray(f.weights, dtype=np.float64).tolist()},
            "metrics": json_safe(m)}))
    parts += [b'],"node_trajectories":', dumps(np.asarray(result.node_trajectories, dtype=np.float64).tolist()),
              b',"node_rest":', dumps(np.asarray(result.node_rest, dtype=np.float64).tolist()),
              b',"metrics":', dumps(json_safe({k: v for k, v in metrics.items() if k != "frames"})), b"}"]
    return b"".join(parts)


def template_colors(result, template, frames) -> np.ndarray | None:
    """The colors of a sequence result's template: the given template's, the first frame's when it was the
    template, or for an urshape each point's color in the frame it came from (when every frame has colors)."""
    if template is not None:
        colors = template.colors
    elif result.template_origin is not None:
        if any(f.colors is None for f in frames):
            return None
        origin = np.asarray(result.template_origin, dtype=np.int64).reshape(-1, 2)
        colors = np.empty((len(origin), 3))
        for t in np.unique(origin[:, 0]):
            rows = origin[:, 0] == t
            colors[rows] = frames[t].colors[origin[rows, 1]]
    else:
        colors = frames[0].colors
    return colors if colors is not None and len(colors) == len(result.template_vertices) else None


def fused_template_glb_bytes(result, colors: np.ndarray | None = None) -> bytes | None:
    """A sequence result's fused template (solver.SequenceResult.fused_template: the template's vertices refitted to
    all frames, in its own pose and order) as a GLB: a mesh with the template's faces, else points; COLOR_0 from
    `colors` (the template's). None when the result has none."""
    if result.fused_template is None:
        return None
    return glb_bytes(result.fused_template, result.template_faces, colors, name="fused_template")


def template_mesh_colors(result, colors: np.ndarray | None) -> np.ndarray | None:
    """(V, 3) the template mesh's vertex colors: each vertex's nearest template point's (`colors` (N, 3), the
    template's; the fused template's points when fused); None without colors or a mesh."""
    if colors is None or result.template_mesh_faces is None:
        return None
    points = result.template_vertices if result.fused_template is None else result.fused_template
    _, nearest = cKDTree(points).query(result.template_mesh_vertices)
    return np.asarray(colors)[nearest]


def template_mesh_layer(result, colors: np.ndarray | None = None) -> AnimatedLayer | None:
    """A sequence result's template mesh (solver.SequenceResult.template_mesh_*: a point-cloud template meshed) as an
    animated layer "template_mesh": the mesh in the template's pose, a frame per template_mesh_frames, COLOR_0 from
    `colors` (N, 3), the template points' (template_mesh_colors). None when it has none."""
    if result.template_mesh_faces is None:
        return None
    return AnimatedLayer("template_mesh", result.template_mesh_vertices, result.template_mesh_faces,
                         result.template_mesh_frames, template_mesh_colors(result, colors))


def layer_glb_bytes(layer: AnimatedLayer, frame_rate: float) -> bytes:
    """One animated layer as a GLB of its own (template_mesh.glb): a morph target per frame."""
    return animated_glb_bytes(layer.base, layer.faces, layer.frames, frame_rate, name=layer.name,
                              colors=layer.colors)


def sequence_glb_bytes(result, frame_rate: float, colors: np.ndarray | None, mesh: AnimatedLayer | None) -> bytes:
    """A sequence result as its animated GLB (result.glb): node 0, "sequence", is the template (its points, or its
    mesh) with a morph target per frame, vertex i being template vertex i; COLOR_0 from `colors` (N, 3), the
    template's sRGB. `mesh`, the template mesh's layer (template_mesh_layer) when a point-cloud template was meshed,
    is node 1, animated by the same animation."""
    frames = np.stack([f.vertices for f in result.frames])
    return animated_glb_bytes(result.template_vertices, result.template_faces, frames, frame_rate, colors=colors,
                              layers=() if mesh is None else (mesh,))


def sequence_result_files(result, metrics: dict[str, Any], frame_rate: float,
                          colors: np.ndarray | None = None) -> dict[str, bytes]:
    """A sequence job's result files as bytes: the animated GLB (sequence_glb_bytes), result.json, and the fused
    template's and the template mesh's GLBs when it has them."""
    mesh = template_mesh_layer(result, colors)
    files = {"glb": sequence_glb_bytes(result, frame_rate, colors, mesh), "json": sequence_json_bytes(result, metrics)}
    fused = fused_template_glb_bytes(result, colors)
    if fused is not None:
        files["fused_template"] = fused
    if mesh is not None:
        files["template_mesh"] = layer_glb_bytes(mesh, frame_rate)
    return files
