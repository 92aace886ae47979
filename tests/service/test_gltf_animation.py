"""The animated GLB of sequence jobs (service.exports.gltf_animation): the frames come back exactly from the
morph targets, the animation keys one frame per 1/frame_rate s, and the Khronos glTF-Validator
(npm `gltf-validator`, pinned in tests/gltf_validator/) reports no errors and no warnings.

The validator needs node and npm; it is skipped without them, except under CI=true, where it fails.
"""
from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
import trimesh

from service.exports.gltf_animation import AnimatedLayer, accessor_array, animated_glb_bytes, read_glb

from .helpers import REPO, load_glb, node_project, sphere


def _frames(mesh: trimesh.Trimesh, count: int) -> np.ndarray:
    """(count, N, 3): the mesh growing and bending, one pose per frame."""
    v = np.asarray(mesh.vertices)
    out = []
    for k in range(count):
        w = v * (1.0 + 0.1 * k)
        w[:, 2] += 0.2 * k * w[:, 0] ** 2
        out.append(w)
    return np.stack(out)


def _decoded(data: bytes):
    doc, binary = read_glb(data)
    prim = doc["meshes"][0]["primitives"][0]
    base = accessor_array(doc, binary, prim["attributes"]["POSITION"])
    frames = np.stack([base + accessor_array(doc, binary, t["POSITION"]) for t in prim["targets"]])
    sampler = doc["animations"][0]["samplers"][0]
    times = accessor_array(doc, binary, sampler["input"])
    weights = accessor_array(doc, binary, sampler["output"]).reshape(len(times), -1)
    return doc, prim, base, frames, times, weights


def test_frames_come_back_from_the_morph_targets():
    mesh = sphere(2)
    frames = _frames(mesh, 6)
    data = animated_glb_bytes(mesh.vertices, mesh.faces, frames, frame_rate=12.5)
    doc, prim, base, decoded, times, weights = _decoded(data)
    np.testing.assert_allclose(base, mesh.vertices, atol=1e-6)
    np.testing.assert_allclose(decoded, frames, atol=1e-5)
    assert prim["mode"] == 4
    np.testing.assert_array_equal(accessor_array(doc, read_glb(data)[1], prim["indices"]),
                                  mesh.faces.reshape(-1))
    np.testing.assert_allclose(times, np.arange(6) / 12.5, atol=1e-6)
    np.testing.assert_array_equal(weights, np.eye(6))  # keyframe t shows frame t only
    assert doc["meshes"][0]["weights"] == [1.0] + [0.0] * 5
    assert doc["meshes"][0]["extras"]["targetNames"][5] == "frame_005"
    # a standard loader (trimesh) reads the base mesh with the template's vertices in their order
    loaded = load_glb(data)
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(loaded.faces, mesh.faces)


def test_point_cloud_and_single_frame():
    points = np.random.default_rng(0).normal(size=(50, 3))
    data = animated_glb_bytes(points, None, points[None] + 0.5)
    _, prim, base, decoded, times, weights = _decoded(data)
    assert prim["mode"] == 0 and "indices" not in prim
    np.testing.assert_allclose(decoded[0], points + 0.5, atol=1e-6)
    assert times.tolist() == [0.0] and weights.tolist() == [[1.0]]


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="frames"):
        animated_glb_bytes(np.zeros((4, 3)), None, np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match="frame_rate"):
        animated_glb_bytes(np.zeros((4, 3)), None, np.zeros((2, 4, 3)), frame_rate=0)
    with pytest.raises(ValueError):
        read_glb(b"not a glb at all, not at all")


def _points_and_mesh(mesh: trimesh.Trimesh) -> bytes:
    """Points as the template (4 frames) and a coarser mesh as a second layer (a sequence's result.glb with a
    template mesh)."""
    coarse = sphere(1)
    layer = AnimatedLayer("template_mesh", coarse.vertices, coarse.faces, _frames(coarse, 4))
    return animated_glb_bytes(mesh.vertices, None, _frames(mesh, 4), layers=(layer,))


def test_a_second_layer_has_its_own_node_and_morph_targets_on_the_same_animation():
    mesh, coarse = sphere(2), sphere(1)
    data = _points_and_mesh(mesh)
    doc, binary = read_glb(data)
    assert [n["mesh"] for n in doc["nodes"]] == [0, 1] and doc["scenes"][0]["nodes"] == [0, 1]
    (channel_points, channel_mesh), = [a["channels"] for a in doc["animations"]]
    assert channel_points["sampler"] == channel_mesh["sampler"] == 0 and channel_mesh["target"]["node"] == 1
    prim = doc["meshes"][1]["primitives"][0]
    base = accessor_array(doc, binary, prim["attributes"]["POSITION"])
    np.testing.assert_allclose(base, coarse.vertices, rtol=0, atol=1e-6)
    frames = np.stack([base + accessor_array(doc, binary, t["POSITION"]) for t in prim["targets"]])
    np.testing.assert_allclose(frames, _frames(coarse, 4), rtol=0, atol=1e-5)
    np.testing.assert_array_equal(accessor_array(doc, binary, prim["indices"]), coarse.faces.reshape(-1))
    with pytest.raises(ValueError, match="every layer needs 4 frames"):
        animated_glb_bytes(mesh.vertices, None, _frames(mesh, 4),
                           layers=(AnimatedLayer("short", coarse.vertices, coarse.faces, _frames(coarse, 3)),))


def test_khronos_validator_finds_no_issue(tmp_path):
    work = tmp_path / "validator"
    node = node_project(REPO / "tests" / "gltf_validator", work, "the GLB cannot be validated")
    mesh = sphere(2)
    files = {"mesh": animated_glb_bytes(mesh.vertices, mesh.faces, _frames(mesh, 5), 24),
             "points": animated_glb_bytes(mesh.vertices, None, _frames(mesh, 3)),
             "one_frame": animated_glb_bytes(mesh.vertices, mesh.faces, _frames(mesh, 1)),
             "points_and_mesh": _points_and_mesh(mesh)}
    paths = []
    for name, data in files.items():
        path = tmp_path / f"{name}.glb"
        path.write_bytes(data)
        paths.append(str(path))
    run = subprocess.run([node, "validate.mjs", *paths], cwd=work, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    reports = [json.loads(line) for line in run.stdout.splitlines()]
    assert len(reports) == 4
    for report in reports:
        assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]
        assert report["animationCount"] == 1
