"""How the service starts its child processes: forkserver where available (fast to replace a
dead process, solver already imported), else spawn. Never plain fork from a threaded server."""
from __future__ import annotations

import multiprocessing
import multiprocessing.context
import os
import signal

PRELOAD = ["solver", "service.worker", "service.ingest"]


def mp_context() -> multiprocessing.context.BaseContext:
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")


def kill(pid: int) -> None:
    """SIGKILL a child; a process that is already gone is fine."""
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def ignore_sigint() -> None:
    """Pool initializer: leave Ctrl-C to the service, which ends its children itself."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
