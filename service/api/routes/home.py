"""GET /: the home page, a static page (service/static/home/) that lists the caller's jobs and sequence
jobs with links to the viewer, the results and the API docs. Like the viewer it holds no data and needs
no key: it reads GET /v1/jobs and /v1/sequence-jobs with the key typed into it. Its assets are at
/static/home/.
"""
from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from .viewer import SECURITY_HEADERS

HOME_DIR = Path(__file__).resolve().parents[2] / "static" / "home"
HOME_ASSETS = "/static/home"

router = APIRouter(include_in_schema=False)


@router.get("/", response_class=HTMLResponse)
async def home_page() -> HTMLResponse:
    return HTMLResponse((HOME_DIR / "index.html").read_text(encoding="utf-8"), headers=SECURITY_HEADERS)


def install(app: FastAPI) -> None:
    app.mount(HOME_ASSETS, StaticFiles(directory=HOME_DIR), name="home-assets")
    app.include_router(router)
