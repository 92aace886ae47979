"""/v1/sequence-jobs over HTTP: a template tracked through uploaded frames, progress in frames, the
animated GLB and the per-frame JSON checked against the frames' ground truth; cancellation, limits
and bad requests (problem+json, never a 500)."""
from __future__ import annotations

import json
import time

import numpy as np
import trimesh

from service.exports.gltf_animation import accessor_array, read_glb
from solver.sequence import parallel

from .helpers import ENDLESS, PROBLEM_JSON, SEQ_FAST, ply_bytes, sphere, upload

TERMINAL = ("succeeded", "failed", "cancelled")


def _pose(mesh: trimesh.Trimesh, k: int) -> trimesh.Trimesh:
    """Frame k of a known motion: a growing stretch along x and a bend; vertex i of every frame is
    vertex i of the template moved, so the frames are their own ground truth."""
    v = np.asarray(mesh.vertices).copy()
    v[:, 0] *= 1.0 + 0.04 * k
    v[:, 2] += 0.12 * k * v[:, 0] ** 2
    return trimesh.Trimesh(v, mesh.faces, process=False)


def _upload(c, mesh, name="m.ply") -> str:
    r = upload(c, ply_bytes(mesh), name)
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _poll(c, job_id: str, timeout: float = 90.0, until=TERMINAL) -> tuple[dict, list[dict]]:
    """(last state, every distinct progress seen) once the job's status is in `until`."""
    seen: list[dict] = []
    deadline = time.monotonic() + timeout
    while True:
        job = c.get(f"/v1/sequence-jobs/{job_id}").json()
        if job["progress"] and (not seen or seen[-1] != job["progress"]):
            seen.append(job["progress"])
        if job["status"] in until:
            return job, seen
        assert time.monotonic() < deadline, f"sequence job still {job['status']} after {timeout} s"
        time.sleep(0.02)


def test_sequence_job_end_to_end(shared_server):
    template = sphere(2)
    poses = [_pose(template, k) for k in range(5)]
    diagonal = float(np.linalg.norm(np.ptp(template.vertices, axis=0)))
    with shared_server.client() as c:
        tid = _upload(c, template, "template.ply")
        fids = [_upload(c, p, f"frame{k}.ply") for k, p in enumerate(poses)]
        r = c.post("/v1/sequence-jobs", json={"template": tid, "frames": fids, "params": SEQ_FAST,
                                              "frame_rate": 24})
        assert r.status_code == 202, r.text
        job = r.json()
        assert r.headers["location"] == f"/v1/sequence-jobs/{job['id']}" == job["links"]["self"]
        assert job["template"] == tid and job["frames"] == fids and job["frame_rate"] == 24
        assert job["params"]["registration"]["node_count"] == 60

        done, seen = _poll(c, job["id"])
        assert done["status"] == "succeeded", done
        assert done["progress"]["frames_done"] == 5 and done["progress"]["fraction"] == 1.0
        assert all(p["num_frames"] == 5 and 0 <= p["frames_done"] <= 5 for p in seen)
        assert [p["frames_done"] for p in seen] == sorted(p["frames_done"] for p in seen)  # never goes back
        assert done["metrics"]["num_frames"] == 5 and len(done["metrics"]["frames"]) == 5
        assert done["metrics"]["threads"] == parallel.FRAME_THREADS      # SEQUENCE_THREADS 0: the solver's default

        # the registration job routes do not answer for a sequence job, and vice versa
        assert c.get(f"/v1/jobs/{job['id']}").status_code == 404
        assert job["id"] in [j["id"] for j in c.get("/v1/sequence-jobs").json()["items"]]
        assert job["id"] not in [j["id"] for j in c.get("/v1/jobs").json()["items"]]

        doc = c.get(done["links"]["result_json"])
        assert doc.status_code == 200 and doc.headers["content-type"] == "application/json"
        doc = doc.json()
        np.testing.assert_allclose(doc["template"]["vertices"], template.vertices)
        assert len(doc["frames"]) == 5
        traj = np.asarray(doc["node_trajectories"])
        assert traj.shape == (5, len(doc["node_rest"]), 3)
        for k, (frame, pose) in enumerate(zip(doc["frames"], poses)):
            vertices = np.asarray(frame["vertices"])
            error = np.linalg.norm(vertices - pose.vertices, axis=1).mean() / diagonal
            assert error < 0.01, f"frame {k}: mean error {100 * error:.2f} % of the diagonal"
            weights = np.asarray(frame["correspondences"]["weights"])
            assert weights.shape == (len(template.vertices),) and ((weights >= 0) & (weights <= 1)).all()
            assert frame["metrics"]["num_vertices"] == len(template.vertices)

        glb = c.get(done["links"]["result_glb"])
        assert glb.status_code == 200 and glb.headers["content-type"] == "model/gltf-binary"
        gltf, binary = read_glb(glb.content)
        prim = gltf["meshes"][0]["primitives"][0]
        base = accessor_array(gltf, binary, prim["attributes"]["POSITION"])
        np.testing.assert_allclose(base, template.vertices, atol=1e-6)
        np.testing.assert_array_equal(accessor_array(gltf, binary, prim["indices"]), template.faces.reshape(-1))
        for k, target in enumerate(prim["targets"]):  # morph target k = frame k's result
            morphed = base + accessor_array(gltf, binary, target["POSITION"])
            np.testing.assert_allclose(morphed, doc["frames"][k]["vertices"], atol=1e-5)
        times = accessor_array(gltf, binary, gltf["animations"][0]["samplers"][0]["input"])
        np.testing.assert_allclose(times, np.arange(5) / 24, atol=1e-6)
        assert c.get(done["links"]["result_glb"], headers={"If-None-Match": glb.headers["etag"]}).status_code == 304


def test_no_template_takes_the_first_frame(shared_server):
    template = sphere(2)
    with shared_server.client() as c:
        fids = [_upload(c, _pose(template, k)) for k in range(3)]
        r = c.post("/v1/sequence-jobs", json={"frames": fids, "params": SEQ_FAST})
        assert r.status_code == 202, r.text
        assert r.json()["template"] is None
        done, _ = _poll(c, r.json()["id"])
        assert done["status"] == "succeeded", done
        doc = c.get(done["links"]["result_json"]).json()
        np.testing.assert_allclose(doc["template"]["vertices"], _pose(template, 0).vertices)
        assert len(doc["frames"]) == 3


def test_cancel_a_running_sequence_job_and_geometry_in_use(shared_server):
    template = sphere(2)
    with shared_server.client() as c:
        fids = [_upload(c, _pose(template, k)) for k in range(3)]
        job = c.post("/v1/sequence-jobs", json={"frames": fids, "params": {"registration": ENDLESS}}).json()
        _poll(c, job["id"], timeout=60, until=("running",))
        r = c.delete(f"/v1/geometries/{fids[2]}")  # a frame, not the template: still in use
        assert r.status_code == 409 and r.headers["content-type"] == PROBLEM_JSON
        t0 = time.monotonic()
        r = c.delete(f"/v1/sequence-jobs/{job['id']}")
        assert r.status_code == 202 and r.json()["cancel_requested"] is True
        done, _ = _poll(c, job["id"], timeout=30)
        assert done["status"] == "cancelled", done
        assert time.monotonic() - t0 < 10
        assert c.get(done["links"]["result_glb"]).status_code == 409
        assert c.delete(f"/v1/sequence-jobs/{job['id']}", params={"cancel_only": "true"}).status_code == 409
        assert c.delete(f"/v1/geometries/{fids[2]}").status_code == 204
        assert c.delete(f"/v1/sequence-jobs/{job['id']}").status_code == 204  # a finished job: deleted


def test_bad_sequence_requests_are_problems(shared_server):
    template = sphere(1)
    with shared_server.client() as c:
        fid = _upload(c, template)
        cases = [
            ({"frames": []}, 422),
            ({"frames": [fid], "params": {"no_such_field": 1}}, 422),
            ({"frames": [fid], "params": {"registration": {"node_count": -3}}}, 422),
            ({"frames": [fid], "frame_rate": 0}, 422),
            ({"frames": [fid], "frame_rate": 1e-40}, 422),   # float32 key times would overflow after the solve
            ({"frames": [fid], "frame_rate": 1001}, 422),
            ({"frames": [fid, "0" * 32]}, 404),
            ({"template": "f" * 32, "frames": [fid]}, 404),
            ({"frames": [fid] * 10_000}, 422),  # over the frame limit (and over the request-body limit: 413)
        ]
        for body, status in cases:
            r = c.post("/v1/sequence-jobs", json=body)
            assert r.status_code in (status, 413), (body, r.status_code, r.text)
            assert r.headers["content-type"] == PROBLEM_JSON, r.text
        assert c.get("/v1/sequence-jobs/" + "a" * 32).status_code == 404
        assert c.get("/v1/sequence-jobs/not-an-id").status_code == 404


def test_frame_and_size_limits_are_settings(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_MAX_FRAMES=3, DEFORMREG_MAX_SEQUENCE_VALUES=500,
                         DEFORMREG_SEQUENCE_THREADS=1)
    template = sphere(2)  # 162 vertices
    with server.client() as c:
        fid = _upload(c, template)
        r = c.post("/v1/sequence-jobs", json={"frames": [fid] * 4})
        assert r.status_code == 422 and "limit of 3" in r.json()["detail"], r.text
        r = c.post("/v1/sequence-jobs", json={"frames": [fid] * 3, "params": SEQ_FAST})  # 486 values: allowed
        assert r.status_code == 202, r.text
        done, _ = _poll(c, r.json()["id"])
        assert done["status"] == "succeeded" and done["metrics"]["threads"] == 1, done   # the setting reached it
        r = c.post("/v1/sequence-jobs", json={"frames": [fid] * 2, "params": {"urshape": True}})
        assert r.status_code == 202, r.text  # an urshape of one distinct frame: 162 x 2
        big = _upload(c, sphere(3))  # 642 vertices x 1 frame
        r = c.post("/v1/sequence-jobs", json={"template": big, "frames": [fid]})
        assert r.status_code == 422 and "limit of 500" in r.json()["detail"], r.text
        r = c.post("/v1/sequence-jobs", json={"template": fid, "frames": [fid], "params": {"urshape": True}})
        assert r.status_code == 422 and "urshape" in r.json()["detail"], r.text
    # what a job holds: the template and the frames; an urshape is estimated at most 2 x its largest frame
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_MAX_SEQUENCE_INPUT_VERTICES=700,
                         DEFORMREG_MAX_SEQUENCE_VALUES=1000)
    with server.client() as c:
        small = [_upload(c, _pose(sphere(1), k)) for k in range(4)]  # 42 vertices each
        r = c.post("/v1/sequence-jobs", json={"frames": small * 2, "params": {"urshape": True}})
        assert r.status_code == 202, r.text       # 8 frames x an urshape of at most 84 points (not 168): 672
        big = [_upload(c, _pose(sphere(2), k)) for k in range(5)]  # 162 vertices each
        r = c.post("/v1/sequence-jobs", json={"frames": big[:1] + small[:1] * 6})
        assert r.status_code == 422 and "limit of 1000" in r.json()["detail"], r.text  # 162 x 7 values; 414 held
        r = c.post("/v1/sequence-jobs", json={"frames": big[:1] + small[:1] * 5})
        assert r.status_code == 202, r.text                                               # 972 values, 372 held
        r = c.post("/v1/sequence-jobs", json={"frames": big})
        assert r.status_code == 422 and "limit of 700" in r.json()["detail"], r.text  # 810 vertices held
        r = c.post("/v1/sequence-jobs", json={"frames": big[:1] * 4, "template": big[1]})
        assert r.status_code == 422 and "limit of 700" in r.json()["detail"], r.text  # 162 + 4 x 162 (one frame)


def test_jobs_stored_with_parameters_the_solver_no_longer_takes_still_show(make_server):
    """A sequence job stored by an older solver (a nested registration field since renamed, a value no longer
    accepted) is shown with those fields at their defaults: its GET and the list page answer 200, not 500."""
    import sqlite3

    server = make_server(DEFORMREG_WORKERS=1)
    with server.client() as c:
        fid = _upload(c, sphere(1))
        job = c.post("/v1/sequence-jobs", json={"frames": [fid, fid], "params": SEQ_FAST}).json()
        _poll(c, job["id"])
        stored = {"registration": {"renamed_field": 1, "node_count": 60, "stiffness_end": -5.0},
                  "tracking_stages": 3, "gone": True, "urshape": True}      # before urshape_method existed
        db = sqlite3.connect(server.data_dir / "jobs.sqlite3")
        db.execute("UPDATE jobs SET params = ? WHERE id = ?", (json.dumps(stored), job["id"]))
        db.commit()
        db.close()
        r = c.get(f"/v1/sequence-jobs/{job['id']}")
        assert r.status_code == 200, r.text
        params = r.json()["params"]
        assert params["tracking_stages"] == 3 and params["registration"]["node_count"] == 60
        assert params["registration"]["stiffness_end"] == 0.1 and "gone" not in params
        assert params["urshape_method"] == "hierarchical"           # what that job ran (the default is now grown)
        r = c.get("/v1/sequence-jobs")
        assert r.status_code == 200 and [j["id"] for j in r.json()["items"]] == [job["id"]], r.text


def test_landmarks_pin_template_vertices_per_frame(shared_server):
    """Landmarks over HTTP: per frame, the pinned template vertices end on their points; a null row
    leaves a frame free; malformed landmarks are 422 problems."""
    from service.client import Client

    template = sphere(2)
    poses = [_pose(template, k) for k in range(3)]
    pinned = [0, 40, 80, 120]
    points = [None] + [np.asarray(p.vertices)[pinned].tolist() for p in poses[1:]]
    with shared_server.client() as c:
        tid = _upload(c, template)
        fids = [_upload(c, p) for p in poses]
        bad = [
            ({"template_indices": pinned, "points": points[:2]}, "2 rows of points for 3 frames"),
            ({"template_indices": [0, 10_000], "points": [None, None, None]}, "out of range"),
            ({"template_indices": pinned, "points": [None, [[0, 0, 0]], None]}, "has 1 points"),
            ({"template_indices": pinned[:1], "points": [None, [[1e300, 0, 0]], None]}, "beyond"),
        ]
        for landmarks, why in bad:
            r = c.post("/v1/sequence-jobs", json={"template": tid, "frames": fids, "landmarks": landmarks})
            assert r.status_code == 422 and why in r.text, r.text
            assert r.headers["content-type"] == PROBLEM_JSON
        r = c.post("/v1/sequence-jobs", json={"frames": fids, "params": {"urshape": True},
                                              "landmarks": {"template_indices": pinned, "points": points}})
        assert r.status_code == 422 and "urshape" in r.json()["detail"], r.text
    with Client(shared_server.url) as client:
        job = client.submit_sequence(fids, tid, SEQ_FAST, landmarks={"template_indices": pinned, "points": points})
        assert job.num_landmarks == 4
        done = client.wait_sequence(job.id, poll_s=0.05, timeout=90)
        assert done.status.value == "succeeded", done.error
        out = client.download_sequence(job.id, "json", shared_server.data_dir.parent / "landmarks.json")
    doc = json.loads(out.read_text())
    diagonal = float(np.linalg.norm(np.ptp(template.vertices, axis=0)))
    for k in (1, 2):
        got = np.asarray(doc["frames"][k]["vertices"])[pinned]
        miss = np.linalg.norm(got - np.asarray(points[k]), axis=1).max() / diagonal
        assert miss < 0.01, f"frame {k}: a landmark is {100 * miss:.2f} % of the diagonal off"
