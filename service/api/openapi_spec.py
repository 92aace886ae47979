"""The OpenAPI document as committed in openapi/openapi.json (generated from the app, never by hand)."""
from __future__ import annotations

import json

from ..settings import Settings
from .app import create_app

DEFAULT_PATH = "openapi/openapi.json"


def openapi_text() -> str:
    app = create_app(Settings(_env_file=None, api_keys=[], workers=1))
    return json.dumps(app.openapi(), indent=2, ensure_ascii=False) + "\n"
