"""The fused template through the service: a sequence job on noisy point-cloud frames without a template stores
solver.SequenceResult.fused_template with its results and serves it as GET /v1/sequence-jobs/{id}/fused_template.glb
(points here; a mesh with the template's faces when it has them), the same as register_sequence gives on the same
inputs; a job without one answers 404 problem+json; `deformreg register-sequence --fused-template` writes it."""
from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

import solver
from service.exports.gltf_animation import accessor_array, read_glb
from service.jobs.worker import SequenceProgressReporter

from .helpers import PROBLEM_JSON, SEQ_FAST, noisy_frames, ply_bytes, sphere, upload


class RecordingChannel:
    """A JobChannel that keeps every progress record (no stop request)."""

    def __init__(self):
        self.records: list[dict] = []

    def started(self) -> None:
        pass

    def progress(self, progress: dict) -> None:
        self.records.append(progress)

    def stop_reason(self):
        return None


@pytest.fixture(scope="module")
def frames():
    return noisy_frames()


@pytest.fixture(scope="module")
def reference(frames):
    """register_sequence on the frames as the service runs it (its progress callback recording every record)."""
    channel = RecordingChannel()
    reporter = SequenceProgressReporter(channel, 0.0)
    result = solver.register_sequence(None, frames, SEQ_FAST, progress=reporter, threads=1)
    reporter.final()
    assert result.fused_template is not None, "the noisy frames should fuse the template"
    return result, channel.records


def _upload(c, geometry, name) -> str:
    r = upload(c, ply_bytes(geometry), name)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _run(c, body: dict, timeout: float = 90.0) -> dict:
    r = c.post("/v1/sequence-jobs", json=body)
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + timeout
    while (job := c.get(f"/v1/sequence-jobs/{r.json()['id']}").json())["status"] not in (
            "succeeded", "failed", "cancelled"):
        assert time.monotonic() < deadline, job
        time.sleep(0.05)
    assert job["status"] == "succeeded", job
    return job


def test_a_noisy_sequence_job_serves_its_fused_template(shared_server, frames, reference):
    result, _ = reference
    with shared_server.client() as c:
        fids = [_upload(c, f, f"frame{k}.ply") for k, f in enumerate(frames)]
        job = _run(c, {"template": None, "frames": fids, "params": SEQ_FAST})
        assert job["metrics"]["fused_template"] is True
        link = job["links"]["fused_template_glb"]
        assert link == f"/v1/sequence-jobs/{job['id']}/fused_template.glb"
        doc = c.get(job["links"]["result_json"]).json()
        assert doc["metrics"]["fused_template"] is True
        # the point-cloud template meshed through the fused points (SequenceParams.mesh_template 'auto')
        assert doc["metrics"]["template_mesh"]["faces"] == len(doc["template"]["mesh"]["faces"]) > 0
        assert job["links"]["template_mesh_glb"] == f"/v1/sequence-jobs/{job['id']}/template_mesh.glb"
        r = c.get(job["links"]["template_mesh_glb"])
        assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary", r.text
        gltf, blob = read_glb(r.content)
        prim = gltf["meshes"][0]["primitives"][0]
        np.testing.assert_allclose(accessor_array(gltf, blob, prim["attributes"]["POSITION"]),
                                   result.template_mesh_vertices, rtol=0, atol=2e-7)
        # animated like result.glb: a morph target per frame, the mesh as the solve deformed it there
        assert len(prim["targets"]) == len(frames)
        last = accessor_array(gltf, blob, prim["targets"][-1]["POSITION"])
        np.testing.assert_allclose(result.template_mesh_vertices + last, result.template_mesh_frames[-1], rtol=0,
                                   atol=2e-6)
        np.testing.assert_array_equal(doc["template"]["mesh"]["faces"], result.template_mesh_faces)
        # result.glb carries the mesh too: node 1, played by the one animation beside the template's points
        gltf, blob = read_glb(c.get(job["links"]["result_glb"]).content)
        assert [n["name"] for n in gltf["nodes"]] == ["sequence", "template_mesh"]
        assert gltf["scenes"][0]["nodes"] == [0, 1]
        assert [ch["target"]["node"] for ch in gltf["animations"][0]["channels"]] == [0, 1]
        points, mesh = (m["primitives"][0] for m in gltf["meshes"])
        assert points["mode"] == 0 and len(accessor_array(gltf, blob, points["attributes"]["POSITION"])) == \
            len(result.template_vertices)
        np.testing.assert_array_equal(accessor_array(gltf, blob, mesh["indices"]).reshape(-1, 3),
                                      result.template_mesh_faces)
        np.testing.assert_allclose(result.template_mesh_vertices
                                   + accessor_array(gltf, blob, mesh["targets"][-1]["POSITION"]),
                                   result.template_mesh_frames[-1], rtol=0, atol=2e-6)
        np.testing.assert_allclose(doc["template"]["mesh"]["vertices"], result.template_mesh_vertices, rtol=0,
                                   atol=1e-12)

        r = c.get(link)
        assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary", r.text
        assert r.headers["content-disposition"] == \
            f'attachment; filename="deformreg-{job["id"]}-fused_template.glb"'
        gltf, blob = read_glb(r.content)
        prim = gltf["meshes"][0]["primitives"][0]
        assert prim.get("mode") == 0 and "indices" not in prim          # point-cloud frames: points
        fused = accessor_array(gltf, blob, prim["attributes"]["POSITION"])
        # the service runs register_sequence on the uploads as given (same points, order and units): the same
        # fused template, to the GLB's float32
        np.testing.assert_allclose(fused, result.fused_template, rtol=0, atol=2e-7)
        # it is not frame 0's points: the noise averaged out over the frames
        assert np.abs(fused - np.asarray(frames[0].vertices)).max() > 1e-3
        assert c.get(link, headers={"If-None-Match": r.headers["etag"]}).status_code == 304


def test_a_mesh_template_fuses_to_a_mesh_and_a_job_without_one_is_404(shared_server):
    """fuse_template 'on' with a given mesh template: the fused template keeps its faces. Without fusing (a given
    template, 'auto'): metrics say so, the link is null and the download a 404 problem."""
    template = sphere(2)
    rng = np.random.default_rng(5)
    poses = [trimesh.Trimesh(np.asarray(template.vertices) * [1.0 + 0.04 * k, 1.0, 1.0]
                             + rng.normal(scale=0.005, size=template.vertices.shape), template.faces, process=False)
             for k in range(3)]
    with shared_server.client() as c:
        tid = _upload(c, template, "template.ply")
        fids = [_upload(c, p, f"pose{k}.ply") for k, p in enumerate(poses)]
        on = _run(c, {"template": tid, "frames": fids, "params": {**SEQ_FAST, "fuse_template": "on"}})
        gltf, blob = read_glb(c.get(on["links"]["fused_template_glb"]).content)
        prim = gltf["meshes"][0]["primitives"][0]
        np.testing.assert_array_equal(accessor_array(gltf, blob, prim["indices"]), template.faces.reshape(-1))
        assert len(accessor_array(gltf, blob, prim["attributes"]["POSITION"])) == len(template.vertices)

        off = _run(c, {"template": tid, "frames": fids, "params": SEQ_FAST})
        assert off["metrics"]["fused_template"] is False and off["links"]["fused_template_glb"] is None
        r = c.get(f"/v1/sequence-jobs/{off['id']}/fused_template.glb")
        assert r.status_code == 404 and r.headers["content-type"] == PROBLEM_JSON, r.text
        assert "no fused template" in r.json()["detail"]
        assert c.get(f"/v1/sequence-jobs/{'0' * 32}/fused_template.glb").status_code == 404   # no such job
        # a mesh template is not meshed again
        assert off["metrics"]["template_mesh"] is None and off["links"]["template_mesh_glb"] is None
        r = c.get(f"/v1/sequence-jobs/{off['id']}/template_mesh.glb")
        assert r.status_code == 404 and r.headers["content-type"] == PROBLEM_JSON, r.text
        assert "no template mesh" in r.json()["detail"]


def test_the_progress_names_every_stage(reference):
    """The job's progress records (the worker's reporter, every record kept) name the stage as pair jobs do."""
    _, records = reference
    names = list(dict.fromkeys(r["stage_name"] for r in records))
    first = [n for n in names if n.startswith("first frame")]
    assert first and any("stiffness stage" in n for n in first), names
    assert [n for n in names if n.startswith("tracking")] == ["tracking frame 2/4", "tracking frame 3/4",
                                                              "tracking frame 4/4"]
    passes = SEQ_FAST.get("refine_iterations", solver.SequenceParams().refine_iterations)
    assert f"refinement pass 1/{passes}" in names
    assert names[-2:] == ["fusing the template", "finalize"]
    assert all(r["stage"] == "fuse" for r in records if r["stage_name"] == "fusing the template")


def test_the_api_progress_names_the_stage(shared_server, frames):
    """What GET /v1/sequence-jobs/{id} shows while it runs and once done: every record named, the last finalize."""
    with shared_server.client() as c:
        fids = [_upload(c, f, f"frame{k}.ply") for k, f in enumerate(frames)]
        r = c.post("/v1/sequence-jobs", json={"frames": fids, "params": SEQ_FAST})
        assert r.status_code == 202, r.text
        seen = []
        deadline = time.monotonic() + 90
        while (job := c.get(f"/v1/sequence-jobs/{r.json()['id']}").json())["status"] not in (
                "succeeded", "failed", "cancelled"):
            if job["progress"]:
                seen.append(job["progress"])
            assert time.monotonic() < deadline, job
            time.sleep(0.02)
    assert job["status"] == "succeeded", job
    assert job["progress"]["stage"] == "finalize" and job["progress"]["stage_name"] == "finalize"
    prefix = {"first": "first frame", "track": "tracking frame", "refine": "refinement pass",
              "fuse": "fusing the template", "finalize": "finalize"}
    assert all(p["stage_name"].startswith(prefix[p["stage"]]) for p in seen + [job["progress"]]), seen


def _write_inputs(folder, frames) -> list[str]:
    """The frames as folder/frameK.ply and SEQ_FAST as folder/p.json; the frames' paths."""
    paths = []
    for k, f in enumerate(frames):
        paths.append(str(folder / f"frame{k}.ply"))
        (folder / f"frame{k}.ply").write_bytes(ply_bytes(f))
    (folder / "p.json").write_text(json.dumps(SEQ_FAST))
    return paths


def test_register_sequence_writes_the_fused_template(tmp_path, frames, reference):
    """--fused-template OUT.ply / .json; the progress lines name the stages; without a fused template it says so."""
    result, _ = reference
    paths = _write_inputs(tmp_path, frames)
    base = [sys.executable, "-m", "service.cli", "register-sequence", *paths, "--params", "p.json",
            "-o", "seq.json", "--threads", "1"]
    done = subprocess.run([*base, "--fused-template", "fused.ply"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=240)
    assert done.returncode == 0, done.stderr
    assert "fused.ply" in done.stdout
    for name in ("first frame, ", "tracking frame 2/4", "refinement pass 1/", "fusing the template", "finalize"):
        assert name in done.stderr, done.stderr
    fused = trimesh.load(tmp_path / "fused.ply", process=False)
    np.testing.assert_allclose(np.asarray(fused.vertices), result.fused_template, rtol=0, atol=2e-7)  # float32

    done = subprocess.run([*base, "--fused-template", "fused.json", "--template-mesh", "mesh.json"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    doc = json.loads((tmp_path / "fused.json").read_text())
    assert doc["faces"] is None
    np.testing.assert_array_equal(doc["vertices"], result.fused_template)
    mesh = json.loads((tmp_path / "mesh.json").read_text())         # the point-cloud template meshed
    np.testing.assert_array_equal(mesh["faces"], result.template_mesh_faces)
    np.testing.assert_array_equal(mesh["vertices"], result.template_mesh_vertices)

    (tmp_path / "p.json").write_text(json.dumps({**SEQ_FAST, "fuse_template": "off", "mesh_template": "off"}))
    done = subprocess.run([*base, "--fused-template", "none.json", "--template-mesh", "nomesh.ply"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr
    assert "no fused template" in done.stderr and not (tmp_path / "none.json").exists()
    assert "no template mesh" in done.stderr and not (tmp_path / "nomesh.ply").exists()

    bad = subprocess.run([*base, "--fused-template", "fused.stl"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2 and "--fused-template" in bad.stderr, bad.stderr


def test_submit_sequence_wait_downloads_the_fused_template(shared_server, tmp_path, frames, reference):
    """deformreg submit --sequence --wait --fused-template OUT.glb: the job's fused template, as served."""
    result, _ = reference
    paths = _write_inputs(tmp_path, frames)
    done = subprocess.run([sys.executable, "-m", "service.cli", "submit", "--sequence", *paths, "--params", "p.json",
                           "--server", shared_server.url, "--wait", "-o", "anim.glb", "--fused-template", "fused.glb",
                           "--template-mesh", "mesh.glb", "--delete"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=240)
    assert done.returncode == 0, done.stderr
    assert "fused.glb (the fused template) and mesh.glb (the template mesh)" in done.stdout, done.stdout
    gltf, blob = read_glb((tmp_path / "mesh.glb").read_bytes())
    prim = gltf["meshes"][0]["primitives"][0]
    np.testing.assert_array_equal(accessor_array(gltf, blob, prim["indices"]).reshape(-1, 3),
                                  result.template_mesh_faces)
    gltf, blob = read_glb((tmp_path / "fused.glb").read_bytes())
    fused = accessor_array(gltf, blob, gltf["meshes"][0]["primitives"][0]["attributes"]["POSITION"])
    np.testing.assert_allclose(fused, result.fused_template, rtol=0, atol=2e-7)
    bad = subprocess.run([sys.executable, "-m", "service.cli", "submit", "--sequence", *paths, "--server",
                          "http://127.0.0.1:9", "--fused-template", "fused.glb"], cwd=tmp_path, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "needs --wait" in bad.stderr, bad.stderr


def test_retention_deletes_the_fused_template_with_the_other_results(make_server, frames):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_RESULT_TTL_S=3)
    with server.client() as c:
        fids = [_upload(c, f, f"frame{k}.ply") for k, f in enumerate(frames)]
        job = _run(c, {"frames": fids, "params": SEQ_FAST})
        path = server.data_dir / "jobs" / job["id"] / "fused_template.glb"
        assert path.exists()
        deadline = time.monotonic() + 20
        while c.get(job["links"]["fused_template_glb"]).status_code != 410:
            assert time.monotonic() < deadline, "the fused template was never deleted"
            time.sleep(0.2)
        assert not path.exists() and not (path.parent / "result.glb").exists()
