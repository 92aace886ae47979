"""Headless Chromium against a real server, every other address blocked: /docs and /redoc render
their operations; the viewer shows a finished job with an API key typed into the page, its layers
toggle, and nothing logs an error. Screenshots go to tests/artifacts/ (ignored by git).

Needs Debian's chromium (.ci/run installs it). Skipped without it, except under CI=true, where a
missing browser fails instead of hiding the tests.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import trimesh

from .browser import Browser, find_chromium
from .helpers import ENDLESS, FAST, REPO, long_pair, ply_bytes, sphere, submit, upload, upload_pair, wait_for

ARTIFACTS = REPO / "tests" / "artifacts"
VIEWER_BACKGROUND = (244, 245, 247)
"""BACKGROUND in viewer/src/main.js."""
API_KEY = "viewer-test-key-5f2c"

if find_chromium() is None and os.environ.get("CI") != "true":
    pytest.skip("no chromium on PATH (apt-get install chromium)", allow_module_level=True)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    if find_chromium() is None:  # under CI=true: each test fails, the rest of the run goes on
        pytest.fail("CI=true but no chromium on PATH: .ci/run should have installed it", pytrace=False)
    with Browser.launch(tmp_path_factory.mktemp("chromium-profile")) as b:
        yield b


def _artifact(name: str) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS / name


def _operation_count(url: str) -> int:
    spec = httpx.get(f"{url}/openapi.json").json()
    methods = {"get", "post", "put", "patch", "delete"}
    return sum(1 for ops in spec["paths"].values() for m in ops if m in methods)


def test_docs_and_redoc_render_offline(shared_server, browser):
    expected = _operation_count(shared_server.url)
    page = browser.page(allowed_origin=shared_server.url)
    page.goto(f"{shared_server.url}/docs")
    page.wait_for(f"document.querySelectorAll('.opblock').length === {expected}", timeout=30)
    paths = page.evaluate("[...document.querySelectorAll('.opblock-summary-path')]"
                          ".map(e => e.textContent.replace(/\\u200b/g, ''))")
    assert "/v1/jobs/{job_id}/preview.png" in paths, paths
    page.screenshot(_artifact("docs.png"))
    page.goto(f"{shared_server.url}/redoc")
    page.wait_for(f"document.querySelectorAll('[data-section-id^=\"operation/\"]').length === {expected}",
                  timeout=30)
    page.screenshot(_artifact("redoc.png"))
    assert page.blocked == [], f"requests to other hosts: {page.blocked}"
    assert page.errors == []
    assert any(u.endswith("/static/docs/swagger-ui-bundle.js") for u in page.requested)


def _canvas(page, name: str | None = None) -> dict:
    page.evaluate("document.getElementById('status').style.visibility = 'hidden'")  # it floats over the canvas
    png = page.screenshot(_artifact(name) if name else None, clip_selector="#canvas")
    page.evaluate("document.getElementById('status').style.visibility = ''")
    return page.pixel_stats(png, VIEWER_BACKGROUND)


def _set_layers(page, **wanted: bool) -> dict:
    """Click the layer boxes whose state differs from `wanted`, wait for the next frame, read the canvas."""
    before = int(page.evaluate("document.getElementById('canvas').dataset.frame || '0'"))
    clicked = False
    for name, on in wanted.items():
        if page.evaluate(f"document.getElementById('show-{name}').checked") != on:
            page.click(f"#show-{name}")
            clicked = True
    if clicked:
        page.wait_for(f"Number(document.getElementById('canvas').dataset.frame) > {before}")
    return _canvas(page)


def test_viewer_shows_a_finished_job(make_server, browser):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_API_KEYS=f'["{API_KEY}"]')
    with server.client(headers={"X-API-Key": API_KEY}) as c:
        src_id, tgt_id = upload_pair(c)
        job = wait_for(c, submit(c, src_id, tgt_id, FAST)["id"])
        assert job["status"] == "succeeded"
    page = browser.page(allowed_origin=server.url)
    page.goto(f"{server.url}/viewer/jobs/{job['id']}")
    page.wait_for("!document.getElementById('key-form').hidden")  # the server wants a key: the page asks
    # the page's first try, without a key, is the one error Chromium logs (a 401 is a failed load to it)
    assert len(page.errors) == 1 and "401" in page.errors[0] and f"/v1/jobs/{job['id']}" in page.errors[0], page.errors
    page.errors.clear()
    page.evaluate(f"document.getElementById('key-input').value = {API_KEY!r}; "
                  "document.getElementById('key-form').requestSubmit()")
    page.wait_for("document.body.dataset.state === 'ready'", timeout=30)

    assert page.errors == [], page.errors
    assert page.blocked == []
    assert API_KEY not in page.evaluate("location.href")
    assert not any(API_KEY in u for u in page.requested)
    assert page.evaluate("sessionStorage.length") == 0  # not kept past the page unless asked
    assert page.evaluate("document.getElementById('metrics').rows.length") > 5
    assert page.evaluate("document.querySelectorAll('#plot polyline').length") == 1
    ticks = page.evaluate("[...document.querySelectorAll('#legend-ticks span')].map(s => s.textContent)")
    assert ticks[0] == "0 %" and ticks[-1].endswith(" %")
    assert page.evaluate("document.getElementById('lines-count').textContent").endswith(f"of {job['metrics']['num_vertices']}")

    shown = _canvas(page, "viewer.png")
    print(f"viewer screenshot: {ARTIFACTS / 'viewer.png'} ({shown['fraction']:.1%} of the canvas drawn)")
    assert shown["fraction"] > 0.05, shown  # geometry, not a blank frame
    empty = _set_layers(page, source=False, target=False, result=False, lines=False)
    assert empty["fraction"] < 0.001, empty
    source = _set_layers(page, source=True)
    r, _, b = source["mean"]
    assert source["fraction"] > 0.05 and b > r + 40, source  # the source alone, in blue
    result = _set_layers(page, source=False, result=True)
    assert result["fraction"] > 0.05 and max(abs(x - y) for x, y in zip(result["mean"], source["mean"])) > 25, result
    target = _set_layers(page, result=False, target=True)
    assert 0.005 < target["fraction"] < result["fraction"], target  # a wireframe
    _set_layers(page, result=True, lines=True)
    page.screenshot(_artifact("viewer-page.png"))
    assert page.errors == [], page.errors

    page.goto(f"{server.url}/viewer/jobs/{job['id']}")  # reloaded: the key was in memory only, so it asks again
    page.wait_for("!document.getElementById('key-form').hidden")
    page.evaluate(f"document.getElementById('key-input').value = {API_KEY!r}; "
                  "document.getElementById('key-remember').checked = true; "
                  "document.getElementById('key-form').requestSubmit()")
    page.wait_for("document.body.dataset.state === 'ready'", timeout=30)
    assert page.evaluate("sessionStorage.getItem('deformreg.apiKey')") == API_KEY  # kept for this tab, as asked
    assert API_KEY not in page.evaluate("location.href")
    page.click("#key-forget")
    assert page.evaluate("sessionStorage.length") == 0
    assert all("401" in e for e in page.errors), page.errors  # only the reload's first, keyless try


def test_viewer_waits_for_a_queued_job_then_shows_it(shared_server, browser):
    with shared_server.client() as c:
        src_id, tgt_id = upload_pair(c)
        busy_src, busy_tgt = long_pair(c, 4)  # still running while the browser starts and the page loads
        blockers = [submit(c, busy_src, busy_tgt, ENDLESS)["id"] for _ in range(2)]  # both workers busy
        job_id = submit(c, src_id, tgt_id, FAST)["id"]
        page = browser.page(allowed_origin=shared_server.url)
        page.goto(f"{shared_server.url}/viewer/jobs/{job_id}")
        page.wait_for("document.getElementById('status').textContent.includes('waiting for its result')")
        assert page.evaluate("document.body.dataset.state") == "loading"
        for blocker in blockers:
            c.delete(f"/v1/jobs/{blocker}")
        assert wait_for(c, job_id)["status"] == "succeeded"
    page.wait_for("document.body.dataset.state === 'ready'", timeout=30)
    assert _canvas(page)["fraction"] > 0.05
    assert page.errors == [] and page.blocked == []


def test_viewer_plays_a_sequence_job(shared_server, browser):
    """/viewer/sequence-jobs/{id}: the slider shows each frame (the deformed template moves and the frame's
    geometry comes in), play steps through the frames, pause stops, and nothing logs an error."""
    template = sphere(2)
    frame_ids = []
    with shared_server.client() as c:
        for k in range(4):
            v = np.asarray(template.vertices).copy()
            v[:, 0] += 0.3 * k  # each frame further along x: the result visibly moves
            v[:, 2] *= 1.0 + 0.1 * k
            r = upload(c, ply_bytes(trimesh.Trimesh(v, template.faces, process=False)), f"frame{k}.ply")
            frame_ids.append(r.json()["id"])
        r = c.post("/v1/sequence-jobs", json={"frames": frame_ids, "frame_rate": 8,
                                              "params": {"registration": FAST}})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        deadline = time.monotonic() + 90
        while (job := c.get(f"/v1/sequence-jobs/{job_id}").json())["status"] not in ("succeeded", "failed"):
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert job["status"] == "succeeded", job
    page = browser.page(allowed_origin=shared_server.url)
    page.goto(f"{shared_server.url}{job['links']['viewer']}")
    page.wait_for("document.body.dataset.state === 'ready'", timeout=30)
    page.wait_for("document.body.dataset.targetFrame === '0'")
    assert not page.evaluate("document.getElementById('frames-panel').hidden")
    assert page.evaluate("document.getElementById('frame-slider').max") == "3"
    assert page.evaluate("document.getElementById('label-source').textContent") == "template"
    first = _set_layers(page, source=False, target=False, lines=False)
    assert first["fraction"] > 0.02, first  # geometry, not a blank frame
    page.screenshot(_artifact("viewer-sequence-0.png"))

    page.evaluate("const s = document.getElementById('frame-slider'); s.value = '3'; "
                  "s.dispatchEvent(new Event('input'))")
    page.wait_for("document.body.dataset.targetFrame === '3'")
    assert page.evaluate("document.getElementById('frame-label').textContent") == "4 of 4"
    last = _canvas(page, "viewer-sequence-3.png")
    assert last["fraction"] > 0.02, last
    assert abs(last["centroid"][0] - first["centroid"][0]) > 5, (first, last)  # the result moved along x
    with_target = _set_layers(page, target=True)
    assert with_target["fraction"] >= last["fraction"], with_target

    page.click("#play")
    assert page.evaluate("document.body.dataset.playing") == "true"
    page.wait_for("document.body.dataset.frameIndex === '1'", timeout=10)  # 3 -> 0 -> 1 at 8 frames/s
    page.click("#play")
    assert page.evaluate("document.body.dataset.playing") == "false"
    held = page.evaluate("document.body.dataset.frameIndex")
    time.sleep(0.5)
    assert page.evaluate("document.body.dataset.frameIndex") == held  # paused
    assert page.errors == [], page.errors
    assert page.blocked == []
