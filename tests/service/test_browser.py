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
from .helpers import (
    ENDLESS,
    FAST,
    REPO,
    long_pair,
    ply_bytes,
    sphere,
    squashed,
    submit,
    upload,
    upload_pair,
    wait_for,
    wait_running_with_progress,
)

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
    lines_count = page.evaluate("document.getElementById('lines-count').textContent")
    assert lines_count.endswith(f"of {job['metrics']['num_vertices']}")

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


def test_viewer_shows_the_result_in_the_source_colors(shared_server, browser):
    """A pair with vertex colors: the result.glb carries the source's (COLOR_0), and the 'colors' box shows the
    result in them (here all green) instead of the residual heat map, and back."""
    source = sphere()
    source.visual.vertex_colors = np.tile([40, 200, 60, 255], (len(source.vertices), 1)).astype(np.uint8)
    target = squashed(source)
    target.visual.vertex_colors = source.visual.vertex_colors.copy()
    with shared_server.client() as c:
        src_id, tgt_id = upload_pair(c, source, target)
        job = wait_for(c, submit(c, src_id, tgt_id, FAST)["id"])
        assert job["status"] == "succeeded"
    page = browser.page(allowed_origin=shared_server.url)
    page.goto(f"{shared_server.url}/viewer/jobs/{job['id']}")
    page.wait_for("document.body.dataset.state === 'ready'", timeout=30)
    assert not page.evaluate("document.getElementById('show-colors').disabled")
    residuals = _set_layers(page, source=False, target=False, lines=False, colors=False)
    colored = _set_layers(page, colors=True)
    assert page.evaluate("document.body.dataset.colors") == "source"
    r, g, b = colored["mean"]
    assert colored["fraction"] > 0.05 and g > r + 40 and g > b + 40, colored    # green, shaded
    page.screenshot(_artifact("viewer-colors.png"))
    back = _set_layers(page, colors=False)
    assert max(abs(x - y) for x, y in zip(back["mean"], residuals["mean"])) < 2, (back, residuals)
    assert page.errors == [] and page.blocked == []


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


def _finished_sequence(c, body: dict, timeout: float = 90.0) -> dict:
    """POST /v1/sequence-jobs with `body`, poll until it ends; the job, which must have succeeded."""
    r = c.post("/v1/sequence-jobs", json=body)
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + timeout
    while (job := c.get(f"/v1/sequence-jobs/{r.json()['id']}").json())["status"] not in ("succeeded", "failed"):
        assert time.monotonic() < deadline
        time.sleep(0.1)
    assert job["status"] == "succeeded", job
    return job


def test_viewer_shows_the_template_mesh_of_a_point_cloud_sequence(shared_server, browser):
    """Point-cloud frames and no template: the job meshes frame 0's points (mesh_template 'auto') and the viewer
    draws that mesh as a layer of its own, off until asked for, in the frame the slider shows."""
    rng = np.random.default_rng(3)
    points = rng.normal(size=(1500, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    with shared_server.client() as c:
        frame_ids = [upload(c, ply_bytes(trimesh.PointCloud(points + [0.3 * k, 0.0, 0.0])),
                            f"cloud{k}.ply").json()["id"] for k in range(3)]
        job = _finished_sequence(c, {"frames": frame_ids, "params": {"registration": FAST}})
        assert job["links"]["template_mesh_glb"], job["links"]
    page = browser.page(allowed_origin=shared_server.url)
    page.goto(f"{shared_server.url}{job['links']['viewer']}")
    page.wait_for("document.body.dataset.state === 'ready'", timeout=30)
    assert page.evaluate("document.body.dataset.templateMesh") == "available"
    assert not page.evaluate("document.getElementById('label-mesh').hidden")
    assert not page.evaluate("document.getElementById('show-mesh').checked")    # off until asked for
    assert _set_layers(page, source=False, target=False, lines=False, result=False)["fraction"] < 0.005
    mesh = _set_layers(page, mesh=True)
    page.screenshot(_artifact("viewer-sequence-mesh.png"))
    assert mesh["fraction"] > 0.02, mesh  # the mesh, drawn on its own
    page.evaluate("const s = document.getElementById('frame-slider'); s.value = '2'; "
                  "s.dispatchEvent(new Event('input'))")
    page.wait_for("document.body.dataset.targetFrame === '2'")
    last = _canvas(page, "viewer-sequence-mesh-2.png")
    assert abs(last["centroid"][0] - mesh["centroid"][0]) > 5, (mesh, last)  # the mesh moved with the frame
    assert page.errors == []


def test_viewer_plays_a_sequence_job(shared_server, browser):
    """/viewer/sequence-jobs/{id}: the slider shows each frame (the deformed template moves and the frame's
    geometry comes in), the fused template is a layer of its own, play steps through the frames, pause stops, and
    nothing logs an error."""
    template = sphere(2)
    frame_ids = []
    with shared_server.client() as c:
        for k in range(4):
            v = np.asarray(template.vertices).copy()
            v[:, 0] += 0.3 * k  # each frame further along x: the result visibly moves
            v[:, 2] *= 1.0 + 0.1 * k
            r = upload(c, ply_bytes(trimesh.Trimesh(v, template.faces, process=False)), f"frame{k}.ply")
            frame_ids.append(r.json()["id"])
        job = _finished_sequence(c, {"frames": frame_ids, "frame_rate": 8,
                                     "params": {"registration": FAST, "fuse_template": "on"}})
        assert job["links"]["fused_template_glb"], job["links"]
    page = browser.page(allowed_origin=shared_server.url)
    page.goto(f"{shared_server.url}{job['links']['viewer']}")
    page.wait_for("document.body.dataset.state === 'ready'", timeout=30)
    page.wait_for("document.body.dataset.targetFrame === '0'")
    assert not page.evaluate("document.getElementById('frames-panel').hidden")
    assert page.evaluate("document.getElementById('frame-slider').max") == "3"
    assert page.evaluate("document.getElementById('label-source').textContent") == "template"
    assert page.evaluate("document.getElementById('show-colors').disabled")   # the frames carry no colors
    first = _set_layers(page, source=False, target=False, lines=False)
    assert first["fraction"] > 0.02, first  # geometry, not a blank frame
    page.screenshot(_artifact("viewer-sequence-0.png"))
    assert page.evaluate("document.body.dataset.fusedTemplate") == "available"
    assert not page.evaluate("document.getElementById('label-fused').hidden")
    assert not page.evaluate("document.getElementById('show-fused').checked")  # off until asked for
    assert _set_layers(page, result=False)["fraction"] < 0.005  # every layer off: a blank canvas
    fused = _set_layers(page, fused=True)
    assert fused["fraction"] > 0.02, fused  # the fused template, drawn on its own
    _set_layers(page, result=True, fused=False)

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


WIDTHS = (1024, 1280, 1920)
MIN_VALUE_PX = 110
"""The narrowest a value column of the viewer's panel may be (about 15 characters)."""
PANEL_LAYOUT = """(() => {
  const MIN_VALUE_PX = %d;
  // Every label and value cell of the panel's tables: its width, and each word (a run without spaces; a
  // parameter name's parts between underscores are words, the page offers a break after each underscore)
  // that the browser split over two lines although it would fit the cell on one.
  const report = { cells: 0, narrow: [], broken: [], overflow: null, text: document.getElementById('panel').innerText };
  const panel = document.getElementById('panel');
  if (panel.scrollWidth > panel.clientWidth + 1) report.overflow = [panel.scrollWidth, panel.clientWidth];
  for (const table of panel.querySelectorAll('table.kv')) {
    if (!table.offsetParent) continue;  // hidden
    for (const cell of table.querySelectorAll('th:not(.group), td')) {
      report.cells += 1;
      const style = getComputedStyle(cell);
      const inner = cell.clientWidth - parseFloat(style.paddingLeft) - parseFloat(style.paddingRight);
      if (cell.tagName === 'TD' && cell.getBoundingClientRect().width < MIN_VALUE_PX) {
        report.narrow.push([cell.parentElement.cells[0].textContent, cell.getBoundingClientRect().width]);
      }
      const walker = document.createTreeWalker(cell, NodeFilter.SHOW_TEXT);
      for (let node = walker.nextNode(); node; node = walker.nextNode()) {
        for (const m of node.data.matchAll(/\\S+/g)) {
          const range = document.createRange();
          range.setStart(node, m.index);
          range.setEnd(node, m.index + m[0].length);
          const rects = [...range.getClientRects()].filter((r) => r.width > 0);
          const width = rects.reduce((sum, r) => sum + r.width, 0);
          if (rects.length > 1 && width <= inner + 0.5) report.broken.push([m[0], cell.textContent, rects.length]);
        }
      }
    }
  }
  return report;
})()""".replace("%d", str(MIN_VALUE_PX), 1)


def _check_panel(page, label: str) -> dict:
    report = page.evaluate(PANEL_LAYOUT)
    assert report["cells"] > 10, (label, report)
    assert report["narrow"] == [], (label, report["narrow"])
    assert report["broken"] == [], (label, report["broken"])
    assert report["overflow"] is None, (label, report["overflow"])
    for junk in ("undefined", "NaN", "[object Object]", "null"):
        assert junk not in report["text"], (label, junk, report["text"])
    return report


def test_viewer_panel_reads_at_every_width_for_finished_cancelled_and_failed_jobs(make_server, browser):
    """At 1024, 1280 and 1920 px: every value cell of the panel is at least MIN_VALUE_PX wide and no word
    wraps inside itself, for a succeeded, a cancelled and a failed job; a job that has no result says why
    and what it did; the chart counts the same steps as the metrics."""
    # the limit leaves the cancelled job time to be cancelled while another test shares the cores
    server = make_server(DEFORMREG_WORKERS=2, DEFORMREG_JOB_TIMEOUT_S=8)
    with server.client() as c:
        src_id, tgt_id = upload_pair(c)
        done = wait_for(c, submit(c, src_id, tgt_id, FAST)["id"])
        assert done["status"] == "succeeded", done
        long_src, long_tgt = long_pair(c, 5)  # runs well past the 8 s limit on any machine (the 4-subdivision pair
        # takes about 10 s, and finished inside 8 s once on a fast hour)
        doomed = submit(c, long_src, long_tgt, ENDLESS)["id"]
        stopped = submit(c, long_src, long_tgt, ENDLESS)["id"]
        wait_running_with_progress(c, stopped)
        assert c.delete(f"/v1/jobs/{stopped}").status_code in (200, 202)
        cancelled = wait_for(c, stopped)
        failed = wait_for(c, doomed, timeout=60)
        frame_ids = [upload(c, ply_bytes(sphere(2)), f"frame{k}.ply").json()["id"] for k in range(3)]
        r = c.post("/v1/sequence-jobs", json={"frames": frame_ids, "params": {"registration": FAST}})
        assert r.status_code == 202, r.text
        deadline = time.monotonic() + 60
        while (sequence := c.get(f"/v1/sequence-jobs/{r.json()['id']}").json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline
            time.sleep(0.2)
    assert sequence["status"] == "succeeded", sequence
    assert cancelled["status"] == "cancelled", cancelled
    assert failed["status"] == "failed" and failed["error"]["code"] == "timeout", failed

    page = browser.page(allowed_origin=server.url)
    for width in WIDTHS:
        page.set_viewport(width, 900)
        for job, name in ((done, "succeeded"), (cancelled, "cancelled"), (failed, "failed"), (sequence, "sequence")):
            page.goto(f"{server.url}{job['links']['viewer']}")
            page.wait_for("['ready', 'no-result'].includes(document.body.dataset.state)", timeout=30)
            report = _check_panel(page, f"{name} at {width} px")
            page.screenshot(_artifact(f"viewer-{name}-{width}.png"))
            if name == "sequence":
                steps = len(job["metrics"]["energy_history"])
                count = page.evaluate("document.querySelector('#plot .count').textContent")
                assert count.startswith(f"{steps} refinement step"), count
                assert page.evaluate("document.getElementById('frame-metrics').rows.length") >= 4
                assert page.evaluate("document.getElementById('label-fused').hidden")  # this job fused none
                assert page.evaluate("document.body.dataset.fusedTemplate") == "none"
                assert page.evaluate("document.getElementById('label-mesh').hidden")   # nor meshed (mesh frames)
                assert page.evaluate("document.body.dataset.templateMesh") == "none"
            elif name == "succeeded":
                m = job["metrics"]
                assert len(m["energy_history"]) == m["iterations"]  # one energy per step, none before the first
                count = page.evaluate("document.querySelector('#plot .count').textContent")
                assert count.startswith(f"{m['iterations']} steps"), count
                steps = page.evaluate("[...document.querySelectorAll('#metrics tr')].find(r => "
                                      "r.cells[0].textContent === 'Gauss-Newton steps').cells[1].textContent")
                assert steps == str(m["iterations"])
                assert "% of the diagonal" in report["text"] and "in source units" in report["text"]
                assert " s\n" in report["text"] + "\n"  # times carry their unit
            else:
                assert page.evaluate("document.body.dataset.state") == "no-result"
                assert page.evaluate("document.getElementById('metrics-section').hidden")
                status = page.evaluate("document.getElementById('status').textContent")
                assert name in status and "no result" in status, status
                job_text = page.evaluate("document.getElementById('job').innerText")
                assert "reason" in job_text and ("stopped at" in job_text) == (job["progress"] is not None), job_text
                if name == "failed":
                    assert failed["error"]["detail"] in job_text and failed["error"]["detail"] in status
    assert page.errors == [], page.errors
    assert page.blocked == []


def test_home_page_lists_the_callers_jobs_with_working_links(make_server, browser):
    """/ asks for the key, then lists the key's registration and sequence jobs with status and progress;
    it follows a running job until it ends (polling); the viewer links open the job without asking for the
    key again (kept for the tab, as asked), the result links download with the key, the docs link works."""
    server = make_server(DEFORMREG_WORKERS=2, DEFORMREG_API_KEYS=f'["{API_KEY}", "someone-else-key-77"]')
    headers = {"X-API-Key": API_KEY}
    with server.client(headers=headers) as c:
        src_id, tgt_id = upload_pair(c)
        done = wait_for(c, submit(c, src_id, tgt_id, FAST)["id"])
        assert done["status"] == "succeeded"
        frame_ids = [upload(c, ply_bytes(sphere(2)), f"frame{k}.ply").json()["id"] for k in range(3)]
        r = c.post("/v1/sequence-jobs", json={"frames": frame_ids, "params": {"registration": FAST}})
        assert r.status_code == 202, r.text
        seq_id = r.json()["id"]
        long_src, long_tgt = long_pair(c, 4)
        running = submit(c, long_src, long_tgt, ENDLESS)["id"]
        wait_running_with_progress(c, running)
    with server.client(headers={"X-API-Key": "someone-else-key-77"}) as other:  # not listed: another key's
        o_src, o_tgt = upload_pair(other)
        theirs = submit(other, o_src, o_tgt, FAST)["id"]

    page = browser.page(allowed_origin=server.url)
    page.set_viewport(1024, 800)
    page.goto(f"{server.url}/")
    page.wait_for("document.body.dataset.state === 'needs-key'")
    assert all("401" in e for e in page.errors), page.errors  # the keyless first try of each list
    page.errors.clear()
    page.evaluate(f"document.getElementById('key-input').value = {API_KEY!r}; "
                  "document.getElementById('key-remember').checked = true; "
                  "document.getElementById('key-form').requestSubmit()")
    page.wait_for("document.body.dataset.state === 'ready'")
    assert API_KEY not in page.evaluate("location.href")
    rows = page.evaluate("[...document.querySelectorAll('#jobs tbody tr')]"
                         ".map(r => [r.dataset.jobId, r.dataset.status])")
    assert [job_id for job_id, _ in rows] == [running, done["id"]], rows  # newest first, not the other key's
    assert theirs not in page.evaluate("document.body.innerText")
    assert dict(rows)[running] == "running"
    assert page.evaluate("document.body.dataset.polling") == "true"
    progress = page.evaluate(f"document.querySelector('tr[data-job-id=\"{running}\"]').cells[2].innerText")
    assert "%" in progress, progress
    page.wait_for(f"document.querySelector('#sequence-jobs tr[data-job-id=\"{seq_id}\"]')"
                  "?.dataset.status === 'succeeded'", timeout=60)  # the page polls
    assert page.evaluate("document.documentElement.scrollWidth <= innerWidth")
    page.screenshot(_artifact("home.png"))

    with server.client(headers=headers) as c:
        assert c.delete(f"/v1/jobs/{running}").status_code in (200, 202)
    page.wait_for(f"document.querySelector('tr[data-job-id=\"{running}\"]').dataset.status === 'cancelled'",
                  timeout=60)
    page.wait_for("document.body.dataset.polling === 'false'")
    assert "undefined" not in page.evaluate("document.body.innerText")

    links = page.evaluate("[...document.querySelectorAll('a')].map(a => [a.textContent, a.getAttribute('href')])")
    hrefs = {href for _, href in links}
    assert {"/docs", f"/viewer/jobs/{done['id']}", f"/viewer/sequence-jobs/{seq_id}",
            f"/v1/jobs/{done['id']}/result.glb", f"/v1/jobs/{done['id']}/result.json",
            f"/v1/sequence-jobs/{seq_id}/result.glb", f"/v1/sequence-jobs/{seq_id}/result.json"} <= hrefs, links
    assert f"/v1/jobs/{running}/result.glb" not in hrefs  # no result, no link
    statuses = page.evaluate(f"""Promise.all([...document.querySelectorAll('a')].map(a => a.getAttribute('href'))
        .filter(h => h.startsWith('/')).map(h => fetch(h, {{headers: {{'X-API-Key': {API_KEY!r}}}}})
        .then(r => [h, r.status]))).then(Object.fromEntries)""")
    assert all(status == 200 for status in statuses.values()), statuses

    # a result link with the key: fetched with the key and handed over as a download (no 401)
    page.errors.clear()
    page.click(f"a[href='/v1/jobs/{done['id']}/result.json']")
    time.sleep(0.5)
    assert page.errors == [] and page.evaluate("document.getElementById('status').dataset.kind") != "error"

    page.goto(f"{server.url}/?limit=1")  # one job a request: the older ones on request
    page.wait_for("document.body.dataset.state === 'ready'")
    assert page.evaluate("document.querySelectorAll('#jobs tbody tr').length") == 1
    page.click("#section-jobs .more")
    page.wait_for("document.querySelectorAll('#jobs tbody tr').length === 2")
    assert page.evaluate("document.querySelector('#section-jobs .more').hidden")  # no older ones

    page.click(f"a[href='/viewer/jobs/{done['id']}']")  # the key was kept for this tab: no prompt
    page.wait_for("location.pathname.startsWith('/viewer/') && document.body.dataset.state === 'ready'", timeout=30)
    assert page.evaluate("document.getElementById('key-form').hidden")
    page.goto(f"{server.url}/viewer/sequence-jobs/{seq_id}")
    page.wait_for("document.body.dataset.state === 'ready'", timeout=30)
    page.click("nav a[href='/']")  # back to the list
    page.wait_for("location.pathname === '/' && document.body.dataset.state === 'ready'")
    assert page.errors == [], page.errors
    assert page.blocked == []
