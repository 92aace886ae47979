"""A small HTTP client for the service (httpx): upload, submit, wait with progress, download.

Errors from the server arrive as problem+json and are raised as ServiceError with its detail.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

TERMINAL = ("succeeded", "failed", "cancelled")


class ServiceError(Exception):
    """The server answered with an error (its problem+json detail), or could not be reached."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


class Client:
    def __init__(self, server: str, *, api_key: str | None = None, timeout: float = 60.0):
        headers = {"X-API-Key": api_key} if api_key else {}
        self._http = httpx.Client(base_url=server.rstrip("/"), headers=headers, timeout=timeout)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _call(self, method: str, url: str, **kwargs: Any) -> httpx.Response:
        try:
            response = self._http.request(method, url, **kwargs)
        except httpx.HTTPError as exc:
            raise ServiceError(f"{method} {url}: {exc}") from exc
        if response.status_code >= 400:
            raise ServiceError(_problem_text(response), response.status_code)
        return response

    def upload(self, path: Path) -> dict[str, Any]:
        with open(path, "rb") as fh:
            return self._call("POST", "/v1/geometries", files={"file": (Path(path).name, fh)}).json()

    def submit(self, source_id: str, target_id: str, params: dict[str, Any] | None = None,
               landmarks: dict[str, Any] | None = None, idempotency_key: str | None = None) -> dict[str, Any]:
        body: dict[str, Any] = {"source": source_id, "target": target_id, "params": params or {}}
        if landmarks is not None:
            body["landmarks"] = landmarks
        headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
        return self._call("POST", "/v1/jobs", json=body, headers=headers).json()

    def job(self, job_id: str) -> tuple[dict[str, Any], float]:
        """The job and the server's Retry-After (seconds; 1 when absent)."""
        response = self._call("GET", f"/v1/jobs/{job_id}")
        try:
            retry = float(response.headers.get("retry-after", "1"))
        except ValueError:
            retry = 1.0
        return response.json(), retry

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._call("DELETE", f"/v1/jobs/{job_id}").json()

    def wait(self, job_id: str, on_progress: Callable[[dict[str, Any]], None] | None = None,
             poll_s: float = 0.5) -> dict[str, Any]:
        while True:
            job, retry = self.job(job_id)
            if on_progress is not None:
                on_progress(job)
            if job["status"] in TERMINAL:
                return job
            time.sleep(min(poll_s, retry))

    def download(self, job_id: str, kind: str, out: Path) -> None:
        """Stream result.<kind> to `out` (written to a temp name, then renamed)."""
        out = Path(out)
        tmp = out.with_name(f".{out.name}.part")
        try:
            with self._http.stream("GET", f"/v1/jobs/{job_id}/result.{kind}") as response:
                if response.status_code >= 400:
                    response.read()
                    raise ServiceError(_problem_text(response), response.status_code)
                with open(tmp, "wb") as fh:
                    for chunk in response.iter_bytes():
                        fh.write(chunk)
            tmp.replace(out)
        except httpx.HTTPError as exc:
            raise ServiceError(f"downloading result.{kind}: {exc}") from exc
        finally:
            tmp.unlink(missing_ok=True)


def _problem_text(response: httpx.Response) -> str:
    try:
        body = response.json()
        return f"{response.status_code} {body.get('title', '')}: {body.get('detail', '')}".strip()
    except ValueError:
        return f"{response.status_code} {response.reason_phrase}"
