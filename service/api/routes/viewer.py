"""GET /viewer/jobs/{id} and /viewer/sequence-jobs/{id}: the result viewer, a static page (viewer/ in the
repository, built into service/static/viewer/). The page holds no data and needs no key: it reads the job through the
public API with the key typed into it. Its assets are at /static/viewer/.
"""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from ...files.layout import is_id
from .. import assets
from ..problems import not_found

VIEWER_DIR = Path(__file__).resolve().parents[2] / "static" / "viewer"
VIEWER_ASSETS = "/static/viewer"
SECURITY_HEADERS = {
    # the page may talk to this origin only: no CDN, and a pasted key cannot be sent elsewhere
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data: blob:; object-src 'none'; "
                               "base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}

router = APIRouter(include_in_schema=False)


@router.get("/viewer/jobs/{job_id}", response_class=HTMLResponse)
async def viewer_page(job_id: str) -> HTMLResponse:
    if not is_id(job_id):
        raise not_found("job", job_id)
    return _page()


@router.get("/viewer/sequence-jobs/{job_id}", response_class=HTMLResponse)
async def sequence_viewer_page(job_id: str) -> HTMLResponse:
    """The same page; from its path it reads the sequence job and shows the frame slider."""
    if not is_id(job_id):
        raise not_found("sequence job", job_id)
    return _page()


def _page() -> HTMLResponse:
    return HTMLResponse((VIEWER_DIR / "index.html").read_text(encoding="utf-8"), headers=SECURITY_HEADERS)


def install(app: FastAPI) -> None:
    bundle = assets.Asset((VIEWER_DIR / "viewer.js").read_bytes, "text/javascript; charset=utf-8")
    assets.add(app, f"{VIEWER_ASSETS}/viewer.js", bundle)
    app.mount(VIEWER_ASSETS, StaticFiles(directory=VIEWER_DIR), name="viewer-assets")
    app.include_router(router)
