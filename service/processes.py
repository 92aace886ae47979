"""How the service starts its child processes: forkserver where available (fast to replace a
dead process, solver already imported), else spawn. Never plain fork from a threaded server."""
from __future__ import annotations

import multiprocessing
import multiprocessing.context
import os
import signal
import sys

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


def child_init() -> None:
    """Pool initializer: leave Ctrl-C to the service (it ends its children itself), and on Linux
    die with the parent, so a service killed with SIGKILL leaves no solver running behind it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()


PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
    except OSError:
        return
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() == 1:  # the parent died before prctl took effect
        os._exit(1)
