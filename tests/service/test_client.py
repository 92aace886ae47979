"""service.client: typed results and typed errors from problem+json, against a mock transport and a real server."""
from __future__ import annotations

import io
import json

import httpx
import pytest
import trimesh

from service import client as sc
from service.jobs.records import JobStatus

from .helpers import ENDLESS, FAST, load_glb, ply_bytes, sphere, squashed


def _mock(status: int, body, headers=None, content_type="application/problem+json") -> sc.Client:
    def handler(request: httpx.Request) -> httpx.Response:
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        return httpx.Response(status, content=data, headers={"content-type": content_type, **(headers or {})})
    return sc.Client("http://service.test", transport=httpx.MockTransport(handler))


@pytest.mark.parametrize("status, cls", sorted(sc.PROBLEM_CLASSES.items()))
def test_each_problem_status_raises_its_class(status, cls):
    problem = {"type": "about:blank", "title": "Some title", "status": status, "detail": "what went wrong",
               "errors": [{"loc": ["body", "params"], "msg": "bad", "type": "x"}]}
    with _mock(status, problem, {"Retry-After": "7"}) as c, pytest.raises(cls) as caught:
        c.job("0" * 32)
    err = caught.value
    assert isinstance(err, sc.ProblemError) and isinstance(err, sc.ServiceError)
    assert (err.status, err.title, err.detail, err.retry_after) == (status, "Some title", "what went wrong", 7.0)
    assert err.errors == problem["errors"]
    assert str(err) == f"{status} Some title: what went wrong"


def test_an_error_without_problem_json_is_still_a_problem_error():
    with _mock(502, b"<html>bad gateway</html>", content_type="text/html") as c, pytest.raises(sc.ProblemError) as e:
        c.job("0" * 32)
    assert type(e.value) is sc.ProblemError and e.value.status == 502 and e.value.retry_after is None


def test_no_server_is_a_transport_error(tmp_path):
    with sc.Client("http://127.0.0.1:9", timeout=2) as c:
        with pytest.raises(sc.TransportError):
            c.job("0" * 32)
        with pytest.raises(sc.TransportError):
            c.download("0" * 32, "glb", tmp_path / "x.glb")
    assert not list(tmp_path.iterdir())


def test_upload_submit_wait_download_preview_cancel(shared_server, tmp_path):
    source = sphere()
    (tmp_path / "source.ply").write_bytes(ply_bytes(source))
    with sc.Client(shared_server.url) as c:
        src = c.upload(tmp_path / "source.ply")
        assert isinstance(src, sc.Geometry) and src.kind == "mesh" and src.num_vertices == len(source.vertices)
        tgt = c.upload(io.BytesIO(ply_bytes(squashed(source))), "target.ply")  # a file object and a name
        job = c.submit(src, tgt.id, params=FAST)
        assert isinstance(job, sc.Job) and job.status in (JobStatus.QUEUED, JobStatus.RUNNING, JobStatus.SUCCEEDED)
        seen: list[sc.Job] = []
        done = c.wait(job.id, on_progress=seen.append, poll_s=0.05, timeout=60)
        assert done.status is JobStatus.SUCCEEDED and done.done and seen[-1] == done
        assert done.progress is not None and done.progress.fraction == 1.0
        assert done.metrics["num_vertices"] == len(source.vertices) and done.finished_at is not None

        glb = c.download(done.id, "glb", tmp_path / "r.glb")
        assert len(load_glb(glb.read_bytes()).vertices) == len(source.vertices)
        doc = json.loads(c.download(done.id, "json", tmp_path / "r.json").read_text())
        assert len(doc["vertices"]) == len(source.vertices)
        png = c.preview(done.id, tmp_path / "r.png", width=200, height=150)
        assert png.read_bytes().startswith(b"\x89PNG")
        geom = trimesh.load(c.download_geometry(src.id, tmp_path / "s.glb"), process=False, maintain_order=True)
        assert len(next(iter(geom.geometry.values())).vertices) == len(source.vertices)

        with pytest.raises(sc.Conflict):  # nothing to cancel
            c.cancel(done.id)
        with pytest.raises(sc.NotFound):
            c.job("f" * 32)
        with pytest.raises(sc.InvalidRequest) as invalid:
            c.submit(src, tgt, params={"speed": 3})
        assert any("speed" in " ".join(e["loc"]) for e in invalid.value.errors)

        endless = c.submit(src, tgt, params=ENDLESS)
        with pytest.raises(TimeoutError):
            c.wait(endless.id, poll_s=0.05, timeout=0.3)
        with pytest.raises(sc.Conflict):  # no result yet
            c.download(endless.id, "glb", tmp_path / "early.glb")
        assert not (tmp_path / "early.glb").exists()
        c.cancel(endless.id)
        with pytest.raises(sc.JobFailed) as failed:
            c.wait(endless.id, poll_s=0.05, timeout=30, raise_on_failure=True)
        assert failed.value.job.status is JobStatus.CANCELLED

