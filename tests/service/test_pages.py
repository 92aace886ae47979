"""The pages and pictures, over plain HTTP: /docs, /redoc and the viewer reference only this origin;
a geometry comes back as GLB in its stored order; preview.png is a real picture of the result."""
from __future__ import annotations

import re
import struct
import zlib
from html.parser import HTMLParser

import numpy as np
import pytest

from service.exports import preview

from .helpers import ENDLESS, FAST, PROBLEM_JSON, REPO, load_glb, sphere, submit, upload_pair, wait_for


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.refs += [v for k, v in attrs if k in ("src", "href") and v]


def _refs(html: str) -> list[str]:
    parser = _Refs()
    parser.feed(html)
    urls_in_scripts = re.findall(r"""url:\s*['"]([^'"]+)['"]""", html)
    return parser.refs + urls_in_scripts


def _same_origin(ref: str) -> bool:
    return ref.startswith("/") and not ref.startswith("//")


@pytest.mark.parametrize("page", ["/", "/docs", "/redoc", "/viewer/jobs/" + "0" * 32])
def test_pages_reference_only_this_origin(shared_server, page):
    with shared_server.client() as c:
        r = c.get(page)
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        refs = _refs(r.text)
        assert refs and all(_same_origin(ref) for ref in refs), refs
        assert "http://" not in r.text and "https://" not in r.text
        for ref in refs:  # every asset is served
            asset = c.get(ref)
            assert asset.status_code == 200, (ref, asset.status_code)
        if page == "/redoc":
            js = c.get(next(ref for ref in refs if ref.endswith("redoc.standalone.js"))).text
            assert "cdn.redoc.ly" not in js


def test_viewer_page_is_locked_to_this_origin(shared_server):
    with shared_server.client() as c:
        r = c.get("/viewer/jobs/" + "a" * 32)
        csp = r.headers["content-security-policy"]
        assert "default-src 'self'" in csp and "form-action 'none'" in csp
        assert r.headers["referrer-policy"] == "no-referrer"
        bad = c.get("/viewer/jobs/not-an-id")
        assert bad.status_code == 404 and bad.headers["content-type"] == PROBLEM_JSON
        assert "/viewer/jobs/{job_id}" not in c.get("/openapi.json").json()["paths"]


def test_home_page_is_public_static_html(shared_server):
    """/ is the same page for everyone (the jobs come from the API, with the key typed into it), locked to this
    origin like the viewer, and not an operation of the API."""
    with shared_server.client() as c:
        r = c.get("/")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
        assert "default-src 'self'" in r.headers["content-security-policy"]
        assert r.headers["referrer-policy"] == "no-referrer"
        assert "/" not in c.get("/openapi.json").json()["paths"]
        js = c.get("/static/home/home.js")
        assert js.status_code == 200 and "javascript" in js.headers["content-type"]
        assert "/v1/jobs" in js.text and "/v1/sequence-jobs" in js.text


def test_geometry_file_is_the_stored_geometry(shared_server):
    source = sphere(2)
    with shared_server.client() as c:
        src_id, _ = upload_pair(c, source)
        r = c.get(f"/v1/geometries/{src_id}/file.glb")
        assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
        mesh = load_glb(r.content)
        np.testing.assert_allclose(mesh.vertices, source.vertices, atol=1e-6)
        np.testing.assert_array_equal(mesh.faces, source.faces)
        again = c.get(f"/v1/geometries/{src_id}/file.glb", headers={"If-None-Match": r.headers["etag"]})
        assert again.status_code == 304
        missing = c.get(f"/v1/geometries/{'e' * 32}/file.glb")
        assert missing.status_code == 404 and missing.headers["content-type"] == PROBLEM_JSON


def _decode_own_png(data: bytes) -> np.ndarray:
    """Decode the service's PNGs (8-bit RGB, filter 0 on every row), checking the chunk CRCs."""
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, header = 8, b"", None
    while pos < len(data):
        (length,), kind = struct.unpack(">I", data[pos:pos + 4]), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        assert struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])[0] == zlib.crc32(kind + body)
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat += body
        pos += 12 + length
    width, height, depth, colour_type = header[:4]
    assert (depth, colour_type) == (8, 2)
    rows = np.frombuffer(zlib.decompress(idat), dtype=np.uint8).reshape(height, 1 + 3 * width)
    assert (rows[:, 0] == 0).all()
    return rows[:, 1:].reshape(height, width, 3)


def test_preview_png_shows_the_result_coloured_by_residual(shared_server):
    with shared_server.client() as c:
        src_id, tgt_id = upload_pair(c)
        job = wait_for(c, submit(c, src_id, tgt_id, FAST)["id"])
        r = c.get(f"/v1/jobs/{job['id']}/preview.png", params={"width": 320, "height": 240})
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        image = _decode_own_png(r.content)
        assert image.shape == (240, 320, 3)
        shape = (image != preview.BACKGROUND).any(axis=2)
        shape[:, -80:] = False  # the colour bar and its labels
        assert 0.15 < shape.mean() < 0.9, shape.mean()
        assert len(np.unique(image[shape].reshape(-1, 3), axis=0)) > 50  # shaded and coloured, not one flat colour
        again = c.get(f"/v1/jobs/{job['id']}/preview.png", params={"width": 320, "height": 240},
                      headers={"If-None-Match": r.headers["etag"]})
        assert again.status_code == 304
        assert c.get(f"/v1/jobs/{job['id']}/preview.png", params={"width": 10}).status_code == 422

        running = submit(c, src_id, tgt_id, ENDLESS)["id"]
        early = c.get(f"/v1/jobs/{running}/preview.png")
        assert early.status_code == 409 and early.headers["content-type"] == PROBLEM_JSON
        c.delete(f"/v1/jobs/{running}")
        wait_for(c, running, timeout=30)


def test_rasterizer_keeps_the_nearest_surface():
    """Two parallel squares, the near one red-ish (residual 0) and the far one yellow (at the scale's top):
    only the near one shows where they overlap."""
    near = np.array([[-1, -1, 0.5], [1, -1, 0.5], [1, 1, 0.5], [-1, 1, 0.5]], dtype=float)
    far = near * [2, 2, 0] + [0, 0, -1]
    eye = preview.VIEW_DIRECTION / np.linalg.norm(preview.VIEW_DIRECTION)
    rot = _rotation_onto([0, 0, 1], eye)  # face the view, so depth order is the z order
    vertices = np.vstack([near, far]) @ rot.T
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    percent = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=float)
    image = preview.render(vertices, faces, percent, 1.0, 200, 200)
    centre = image[95:105, 60:70].reshape(-1, 3).astype(int)
    expected_near = preview.colour_map(np.array([0.0]))[0] * 255
    assert np.abs(centre.mean(axis=0) - expected_near).max() < 60  # dark purple (shaded), not yellow
    assert image[:, :150].reshape(-1, 3).max(axis=0)[0] > 150  # the far square's yellow shows around it


def _rotation_onto(a, b) -> np.ndarray:
    a, b = np.asarray(a, float) / np.linalg.norm(a), np.asarray(b, float) / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k / (1 + c)


def test_png_writer_round_trips():
    image = np.random.default_rng(0).integers(0, 256, size=(7, 11, 3), dtype=np.uint8)
    np.testing.assert_array_equal(_decode_own_png(preview.png_bytes(image)), image)


@pytest.mark.parametrize("url", ["/static/viewer/viewer.js", "/static/docs/swagger-ui-bundle.js",
                                 "/static/docs/redoc.standalone.js", "/static/docs/swagger-ui.css"])
def test_large_assets_are_sent_compressed(shared_server, url):
    with shared_server.client() as c:
        plain = c.get(url, headers={"Accept-Encoding": "identity"})
        assert plain.status_code == 200 and "content-encoding" not in plain.headers
        packed = c.get(url, headers={"Accept-Encoding": "gzip, deflate"})
        assert packed.headers["content-encoding"] == "gzip" and packed.headers["vary"] == "Accept-Encoding"
        assert int(packed.headers["content-length"]) < 0.5 * len(plain.content)
        assert packed.content == plain.content  # httpx decoded it
        assert c.get(url, headers={"If-None-Match": plain.headers["etag"]}).status_code == 304


def test_viewer_and_preview_share_one_colour_scale():
    """viewer/src/colormap.js and service/exports/preview.py keep the same stops, grey for rejected matches."""
    js = (REPO / "viewer" / "src" / "colormap.js").read_text()
    stops = re.search(r"export const STOPS = \[(.*?)\];", js, re.S).group(1)
    rows = [[float(x) for x in row.split(",")] for row in re.findall(r"\[([^\[\]]+)\]", stops)]
    np.testing.assert_array_equal(np.array(rows), preview.STOPS)
    rejected = re.search(r"export const REJECTED = \[([^\]]+)\]", js).group(1)
    np.testing.assert_array_equal([float(x) for x in rejected.split(",")], preview.REJECTED)
