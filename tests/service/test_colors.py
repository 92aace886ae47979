"""Colors through the service: an upload with colors says has_colors and keeps them in its .npz; the job's
result.glb (and the stored geometry's GLB, and a sequence's animated GLB) carries them as COLOR_0, linear as
glTF requires; without colors nothing changes. The colored GLBs pass the Khronos glTF-Validator."""
from __future__ import annotations

import io
import json
import subprocess
import time

import numpy as np
import trimesh

import solver
from service.exports import export
from service.exports.gltf_animation import accessor_array, animated_glb_bytes, read_glb
from service.files.ingest import ingest, load_stored
from solver.colors import srgb_to_linear

from .helpers import FAST, REPO, node_project, ply_bytes, sphere, squashed, upload, wait_for

RNG = np.random.default_rng(3)


def _colored(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, np.ndarray]:
    colors = RNG.integers(0, 256, size=(len(mesh.vertices), 4), dtype=np.uint8)
    colors[:, 3] = 255
    mesh = mesh.copy()
    mesh.visual.vertex_colors = colors
    return mesh, colors[:, :3] / 255.0


def _color_0(glb: bytes) -> np.ndarray | None:
    document, binary = read_glb(glb)
    attributes = document["meshes"][0]["primitives"][0]["attributes"]
    return accessor_array(document, binary, attributes["COLOR_0"]) if "COLOR_0" in attributes else None


def test_upload_with_colors_reaches_result_glb(shared_server):
    source, colors = _colored(sphere())
    with shared_server.client() as c:
        r = upload(c, ply_bytes(source), "colored.ply")
        assert r.status_code == 201, r.text
        assert r.json()["has_colors"] is True
        src_id = r.json()["id"]
        assert c.get(f"/v1/geometries/{src_id}").json()["has_colors"] is True
        r = upload(c, ply_bytes(squashed(sphere())), "target.ply")
        assert r.status_code == 201 and r.json()["has_colors"] is False
        tgt_id = r.json()["id"]

        stored = c.get(f"/v1/geometries/{src_id}/file.glb")
        assert stored.status_code == 200
        np.testing.assert_allclose(_color_0(stored.content), srgb_to_linear(colors), atol=1e-6)

        job = c.post("/v1/jobs", json={"source": src_id, "target": tgt_id, "params": FAST}).json()
        done = wait_for(c, job["id"])
        assert done["status"] == "succeeded", done
        glb = c.get(done["links"]["result_glb"]).content
        np.testing.assert_allclose(_color_0(glb), srgb_to_linear(colors), atol=1e-6)
        # and read back by the loader, the source's colors again
        np.testing.assert_allclose(solver.load_surface(glb, file_type="glb").colors, colors, atol=1e-6)
        assert "colors" not in c.get(done["links"]["result_json"]).json()


def test_upload_without_colors_has_no_color_0(shared_server):
    with shared_server.client() as c:
        ids = []
        for mesh in (sphere(), squashed(sphere())):
            r = upload(c, ply_bytes(mesh))
            assert r.status_code == 201 and r.json()["has_colors"] is False
            ids.append(r.json()["id"])
        assert c.get(f"/v1/geometries/{ids[0]}").json()["has_colors"] is False
        job = c.post("/v1/jobs", json={"source": ids[0], "target": ids[1], "params": FAST}).json()
        done = wait_for(c, job["id"])
        assert done["status"] == "succeeded", done
        assert _color_0(c.get(done["links"]["result_glb"]).content) is None


def test_colored_sequence_animation(shared_server):
    template, colors = _colored(sphere(2))
    frames = [trimesh.Trimesh(template.vertices * [1 + 0.05 * k, 1, 1], template.faces, process=False)
              for k in range(3)]
    with shared_server.client() as c:
        tid = upload(c, ply_bytes(template), "template.ply").json()["id"]
        fids = [upload(c, ply_bytes(f), f"f{k}.ply").json()["id"] for k, f in enumerate(frames)]
        params = {"registration": {"node_count": 60, "stiffness_stages": 2, "max_iterations": 5}}
        r = c.post("/v1/sequence-jobs", json={"template": tid, "frames": fids, "params": params})
        assert r.status_code == 202, r.text
        job = r.json()
        deadline = time.monotonic() + 90
        while (state := c.get(job["links"]["self"]).json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert state["status"] == "succeeded", state
        glb = c.get(state["links"]["result_glb"]).content
        np.testing.assert_allclose(_color_0(glb), srgb_to_linear(colors), atol=1e-6)
        assert state["metrics"]["color"] == {"used": False}     # the frames carry no colors: the term stays off
        # colored frames too: the photometric term runs in the tracking and the refinement
        for f in frames:
            f.visual.vertex_colors = template.visual.vertex_colors.copy()
        fids = [upload(c, ply_bytes(f), f"c{k}.ply").json()["id"] for k, f in enumerate(frames)]
        r = c.post("/v1/sequence-jobs", json={"template": tid, "frames": fids, "params": params})
        assert r.status_code == 202, r.text
        deadline = time.monotonic() + 90
        while (state := c.get(r.json()["links"]["self"]).json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert state["status"] == "succeeded", state
        report = state["metrics"]["color"]
        assert report["used"] and report["refine"] and len(report["pairs"]) == len(frames), report


def test_stored_npz_keeps_colors_and_old_files_load_as_before(tmp_path):
    source, colors = _colored(sphere(1))
    upload_path, out = tmp_path / "u.ply", tmp_path / "g.npz"
    upload_path.write_bytes(ply_bytes(source))
    info = ingest(str(upload_path), "ply", str(out), 10_000)
    assert info.has_colors
    with np.load(out) as npz:
        assert set(npz.files) == {"vertices", "faces", "colors"}
    stored = load_stored(out)
    np.testing.assert_allclose(stored.colors, colors, atol=1e-7)
    assert stored.colors.dtype == np.float64

    plain = tmp_path / "p.ply"
    plain.write_bytes(ply_bytes(sphere(1)))
    info = ingest(str(plain), "ply", str(out), 10_000)
    assert not info.has_colors
    with np.load(out) as npz:
        assert set(npz.files) == {"vertices", "faces"}  # the same arrays as before colors existed
    assert load_stored(out).colors is None


def test_template_colors_of_an_urshape_come_from_the_frames():
    frames = [solver.Surface(RNG.random((5, 3)), colors=RNG.random((5, 3))) for _ in range(2)]

    class Result:
        template_vertices = np.zeros((3, 3))
        template_origin = np.array([[1, 4], [0, 0], [1, 2]])

    np.testing.assert_array_equal(export.template_colors(Result, None, frames),
                                  [frames[1].colors[4], frames[0].colors[0], frames[1].colors[2]])
    assert export.template_colors(Result, None, [frames[0], solver.Surface(frames[1].vertices)]) is None


def test_the_template_mesh_takes_its_nearest_template_points_colors():
    """template_mesh.glb: each mesh vertex gets the color of its nearest template point (the fused template's
    points when fused), as COLOR_0 beside a morph target per frame."""
    points = RNG.random((40, 3))
    colors = RNG.random((40, 3))
    mesh = trimesh.creation.icosphere(subdivisions=1)
    pick = RNG.integers(0, 40, len(mesh.vertices))
    vertices = points[pick] + 1e-6                  # each mesh vertex right next to one template point

    class Result:
        template_vertices = RNG.random((40, 3)) + 5.0   # far away: the fused points are the ones meshed
        fused_template = points
        template_mesh_vertices = vertices
        template_mesh_faces = np.asarray(mesh.faces)
        template_mesh_frames = np.stack([vertices + [0.1 * t, 0.0, 0.0] for t in range(3)])

    np.testing.assert_array_equal(export.template_mesh_colors(Result, colors), colors[pick])
    glb = export.layer_glb_bytes(export.template_mesh_layer(Result, colors), 10.0)
    np.testing.assert_allclose(_color_0(glb), srgb_to_linear(colors[pick]), atol=1e-6)
    document, _ = read_glb(glb)
    assert len(document["meshes"][0]["primitives"][0]["targets"]) == 3
    assert export.template_mesh_colors(Result, None) is None


def test_khronos_validator_accepts_colored_glbs(tmp_path):
    work = tmp_path / "validator"
    node = node_project(REPO / "tests" / "gltf_validator", work, "the GLB cannot be validated")
    mesh, colors = _colored(sphere(2))
    frames = np.stack([mesh.vertices, mesh.vertices * 1.1])
    files = {"mesh": export.glb_bytes(mesh.vertices, mesh.faces, colors),
             "points": export.glb_bytes(mesh.vertices, None, colors),
             "animated": animated_glb_bytes(mesh.vertices, mesh.faces, frames, colors=colors),
             "animated_points": animated_glb_bytes(mesh.vertices, None, frames, colors=colors)}
    paths = []
    for name, data in files.items():
        assert _color_0(data) is not None
        path = tmp_path / f"{name}.glb"
        path.write_bytes(data)
        paths.append(str(path))
    run = subprocess.run([node, "validate.mjs", *paths], cwd=work, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    reports = [json.loads(line) for line in run.stdout.splitlines()]
    assert len(reports) == len(files)
    for report in reports:
        assert report["numErrors"] == 0 and report["numWarnings"] == 0, report["messages"]


def test_trimesh_reads_the_color_attribute():
    mesh, colors = _colored(sphere(1))
    loaded = trimesh.load(io.BytesIO(export.glb_bytes(mesh.vertices, mesh.faces, colors)), file_type="glb",
                          process=False, maintain_order=True)
    part = next(iter(loaded.geometry.values()))
    assert len(part.vertices) == len(mesh.vertices)
    np.testing.assert_allclose(part.visual.vertex_colors[:, :3] / 255.0, srgb_to_linear(colors), atol=0.5 / 255 + 1e-9)


def _cli(args, cwd):
    import sys

    from .helpers import child_env
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=180, env=child_env())


def test_cli_register_passes_colors_through(tmp_path):
    source, colors = _colored(sphere())
    (tmp_path / "source.ply").write_bytes(ply_bytes(source))
    (tmp_path / "target.ply").write_bytes(ply_bytes(squashed(sphere())))
    (tmp_path / "params.json").write_text(json.dumps(FAST))
    for out in ("out.glb", "out.ply", "out.obj", "out.gltf"):
        r = _cli(["register", "source.ply", "target.ply", "-o", out, "--params", "params.json"], tmp_path)
        assert r.returncode == 0, r.stderr
        loaded = solver.load_surface(tmp_path / out)
        assert len(loaded.vertices) == len(source.vertices)
        atol = 1e-6 if out == "out.glb" else 0.05 if out == "out.gltf" else 0.5 / 255  # glTF: 8-bit linear
        np.testing.assert_allclose(loaded.colors, colors, atol=atol)
    glb = (tmp_path / "out.glb").read_bytes()
    np.testing.assert_allclose(_color_0(glb), srgb_to_linear(colors), atol=1e-6)
    (tmp_path / "plain.ply").write_bytes(ply_bytes(sphere()))
    r = _cli(["register", "plain.ply", "target.ply", "-o", "plain.glb", "--params", "params.json"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert _color_0((tmp_path / "plain.glb").read_bytes()) is None


def test_cli_submit_converts_a_colored_result(shared_server, tmp_path):
    source, colors = _colored(sphere())
    (tmp_path / "source.ply").write_bytes(ply_bytes(source))
    (tmp_path / "target.ply").write_bytes(ply_bytes(squashed(sphere())))
    (tmp_path / "params.json").write_text(json.dumps(FAST))
    r = _cli(["submit", "source.ply", "target.ply", "--server", shared_server.url, "--params", "params.json",
              "--wait", "-o", "r.ply", "--json", "r.json"], tmp_path)
    assert r.returncode == 0, r.stderr
    np.testing.assert_allclose(solver.load_surface(tmp_path / "r.ply").colors, colors, atol=0.5 / 255)
