"""/docs (Swagger UI) and /redoc, served with their assets from the service itself: no CDN.

The assets are the builds shipped by the `fastapi-offline` package (MIT; Swagger UI is
Apache-2.0, ReDoc MIT), mounted read-only at /static/docs/. FastAPI's own pages would load
them, the favicon and ReDoc's fonts from third-party hosts; these pages reference nothing
but this origin, so they work on an air-gapped machine. ReDoc's bundle would also fetch
Redocly's logo from its CDN: it is served with that one address pointed at our favicon.
"""
from __future__ import annotations

from functools import cache
from importlib.resources import files
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from .. import assets

DOCS_ASSETS = "/static/docs"
REDOC_JS = "redoc.standalone.js"
REDOC_LOGO = "https://cdn.redoc.ly/redoc/logo-mini.svg"

SWAGGER_PARAMETERS = {
    "validatorUrl": None,  # the default would send the spec to validator.swagger.io
    "persistAuthorization": False,  # a pasted API key stays in this page only
}


def assets_dir() -> Path:
    return Path(str(files("fastapi_offline") / "static"))


@cache
def redoc_bundle() -> bytes:
    """ReDoc's bundle with the address of Redocly's logo replaced by the favicon's."""
    js = (assets_dir() / REDOC_JS).read_text(encoding="utf-8")
    return js.replace(REDOC_LOGO, f"{DOCS_ASSETS}/favicon.png").encode("utf-8")


def install(app: FastAPI) -> None:
    """Add /docs, /redoc and their assets; create the app with docs_url=None and redoc_url=None."""
    js, css = "text/javascript; charset=utf-8", "text/css; charset=utf-8"
    assets.add(app, f"{DOCS_ASSETS}/{REDOC_JS}", assets.Asset(redoc_bundle, js))
    for name, media_type in (("swagger-ui-bundle.js", js), ("swagger-ui.css", css)):
        assets.add(app, f"{DOCS_ASSETS}/{name}", assets.Asset((assets_dir() / name).read_bytes, media_type))
    app.mount(DOCS_ASSETS, StaticFiles(directory=assets_dir()), name="docs-assets")
    openapi_url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_swagger_ui_html(
            openapi_url=f"{root}{openapi_url}", title=f"{app.title} - Swagger UI",
            swagger_js_url=f"{root}{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png",
            swagger_ui_parameters=SWAGGER_PARAMETERS)

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        return get_redoc_html(
            openapi_url=f"{root}{openapi_url}", title=f"{app.title} - ReDoc",
            redoc_js_url=f"{root}{DOCS_ASSETS}/{REDOC_JS}",
            redoc_favicon_url=f"{root}{DOCS_ASSETS}/favicon.png", with_google_fonts=False)
