"""Every error as application/problem+json (`type`, `title`, `status`, `detail`).

Raise `ProblemError` in routes and dependencies; `install(app)` adds the handlers that turn
it, Starlette's HTTP errors (unknown routes -> 404, wrong method -> 405) and request
validation errors (-> 422, with a JSON-safe `errors` list) into problem responses.
"""
from __future__ import annotations

import difflib
import logging
import sqlite3
from functools import lru_cache
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from ..files.storage_errors import classify

PROBLEM_JSON = "application/problem+json"
log = logging.getLogger("deformreg.http")


class ProblemError(Exception):
    def __init__(self, status: int, detail: str, *, title: str | None = None,
                 headers: dict[str, str] | None = None, errors: list[dict[str, Any]] | None = None):
        super().__init__(detail)
        self.status = status
        self.title = title or HTTPStatus(status).phrase
        self.detail = detail
        self.headers = headers
        self.errors = errors


def not_found(what: str, ident: str) -> ProblemError:
    return ProblemError(404, f"no {what} with id '{ident[:64]}'", title=f"Unknown {what}")


def problem_response(status: int, detail: str, *, title: str | None = None, headers: dict[str, str] | None = None,
                     errors: list[dict[str, Any]] | None = None) -> JSONResponse:
    body: dict[str, Any] = {"type": "about:blank", "title": title or HTTPStatus(status).phrase,
                            "status": status, "detail": detail}
    if errors is not None:
        body["errors"] = errors
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM_JSON)


def _validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    out = []
    for err in exc.errors():
        msg = str(err.get("msg", ""))
        if err.get("type") == "json_invalid":
            reason = (err.get("ctx") or {}).get("error")
            where = err.get("loc", ())[-1] if err.get("loc") else "?"
            msg = f"not valid JSON ({reason} at character {where})" if reason else \
                f"not valid JSON (at character {where})"
            err = {**err, "loc": ("body",)}
        if err.get("type") == "extra_forbidden" and err.get("loc"):
            msg += _did_you_mean(str(err["loc"][-1]))
        out.append({"loc": [str(p) for p in err.get("loc", ())], "msg": msg, "type": str(err.get("type", ""))})
    return out


def _did_you_mean(name: str) -> str:
    """' (did you mean 'x'?)' for an unknown field `name` close to a parameter's or a request's field, else ''."""
    close = difflib.get_close_matches(name, _known_fields(), n=1, cutoff=0.75)
    return f" (did you mean '{close[0]}'?)" if close else ""


@lru_cache(maxsize=1)
def _known_fields() -> tuple[str, ...]:
    """The field names a request can carry: the registration and sequence parameters and the request bodies."""
    import solver

    from . import schemas

    models = [solver.RegistrationParams, solver.SequenceParams]
    models += [m for m in vars(schemas).values()
               if isinstance(m, type) and issubclass(m, schemas.BaseModel) and m is not schemas.BaseModel]
    return tuple(sorted({name for model in models for name in model.model_fields}))


def _summary(errors: list[dict[str, Any]]) -> str:
    parts = []
    for e in errors[:5]:
        loc = ".".join(p for p in e["loc"] if p != "body") or "body"
        parts.append(f"{loc}: {e['msg']}")
    more = f" (and {len(errors) - 5} more)" if len(errors) > 5 else ""
    return "; ".join(parts) + more


def install(app: FastAPI) -> None:
    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(exc.status, exc.detail, title=exc.title, headers=exc.headers, errors=exc.errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else HTTPStatus(exc.status_code).phrase
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no route {request.method} {request.url.path}"
        return problem_response(exc.status_code, detail, headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _validation_errors(exc)
        return problem_response(422, _summary(errors), title="Invalid request", errors=errors)

    async def _storage(request: Request, exc: Exception) -> JSONResponse:
        failure = classify(exc)
        if failure is None:
            return await _unexpected(request, exc)
        log.error("storage failure on %s %s: %s", request.method, request.url.path, exc)
        return problem_response(failure.status, failure.detail, title=failure.title, headers={"Retry-After": "60"})

    app.add_exception_handler(OSError, _storage)
    app.add_exception_handler(sqlite3.Error, _storage)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return problem_response(500, "internal server error; the service log has the details")
