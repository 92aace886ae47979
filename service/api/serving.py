"""`deformreg serve`: the app under uvicorn, with a stop that keeps its promises.

At SIGTERM (or Ctrl-C) the runner claims no job from that moment (app.state.stop_taking_jobs); uvicorn
stops accepting connections and gives the open ones, a stalled upload's included, SHUTDOWN_GRACE_S
(at least 1 s) to finish before it cancels them (timeout_graceful_shutdown); then the app's shutdown
gives running jobs what is left of SHUTDOWN_GRACE_S, counted from the signal, and queues the rest again
(not counted as an attempt). So the process is gone about SHUTDOWN_GRACE_S plus a few seconds after the
signal: set a supervisor's stop timeout (Docker's stop_grace_period) above that.
"""
from __future__ import annotations

from types import FrameType
from typing import Any

import uvicorn
from fastapi import FastAPI

from ..settings import Settings

MIN_CONNECTION_GRACE_S = 1.0
"""Open connections get at least this long after SIGTERM, however small SHUTDOWN_GRACE_S is."""


class _Server(uvicorn.Server):
    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        stop = getattr(getattr(self.config.app, "state", None), "stop_taking_jobs", None)
        if stop is not None:
            stop()
        super().handle_exit(sig, frame)


def run_server(app: FastAPI, settings: Settings, **uvicorn_options: Any) -> None:
    """Serve `app` until a signal ends it (blocking)."""
    config = uvicorn.Config(app, timeout_graceful_shutdown=max(MIN_CONNECTION_GRACE_S, settings.shutdown_grace_s),
                            **uvicorn_options)
    _Server(config).run()
