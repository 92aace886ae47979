"""How the service starts its child processes: forkserver where available (fast to replace a
dead process, solver already imported), else spawn. Never plain fork from a threaded server."""
from __future__ import annotations

import multiprocessing
import multiprocessing.context
import os
import resource
import select
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor

PRELOAD = ["solver", "service.jobs.worker", "service.files.ingest", "service.jobs.executors.local"]


def mp_context() -> multiprocessing.context.BaseContext:
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")


BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def start_forkserver(blas_threads: int = 0) -> None:
    """Start the fork server now, with its BLAS/OpenMP libraries limited to `blas_threads` threads
    (0: their default), so every solver and parser process forked from it inherits the limit. The
    variables are set for the server's start only; this process's environment is left as it was.
    No effect where forkserver is unavailable, or when the server is already running."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return
    from multiprocessing import forkserver

    multiprocessing.get_context("forkserver").set_forkserver_preload(PRELOAD)
    saved = {name: os.environ.get(name) for name in BLAS_THREAD_VARIABLES}
    try:
        if blas_threads > 0:
            os.environ.update({name: str(blas_threads) for name in BLAS_THREAD_VARIABLES})
        forkserver.ensure_running()
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def kill(pid: int) -> None:
    """SIGKILL a child; a process that is already gone is fine."""
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def shutdown_pool(executor: ProcessPoolExecutor, *, wait: bool) -> None:
    """End a pool now: a solve can take minutes, so its processes are killed, not awaited.

    With wait=True, return once the pool's manager thread has seen them go (blocks: call it
    from a thread, never from the event loop).
    """
    pids = list(getattr(executor, "_processes", None) or {})  # private, hence the fallback
    executor.shutdown(wait=False, cancel_futures=True)
    for pid in pids:
        kill(pid)
    if wait:
        executor.shutdown(wait=True)


CHILD_NICENESS = 10
"""Solver and parser processes yield the CPU to the service's event loop, so status calls stay fast
while every core is solving."""


def child_init(service_pid: int, memory_mb: int = 0) -> None:
    """Pool initializer: leave Ctrl-C to the service (it ends its children itself), and exit
    when the service process is gone, so a service killed with SIGKILL leaves no solver behind.

    memory_mb > 0 caps the process's address space (RLIMIT_AS): an allocation past it raises
    MemoryError in the job (or kills the process), never the service or its other jobs.

    (PR_SET_PDEATHSIG would not do: under forkserver the parent is the fork server, which
    itself lives as long as any of its children.)
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.nice(CHILD_NICENESS)
    if memory_mb > 0:
        cap = memory_mb << 20
        resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
    threading.Thread(target=_exit_with, args=(service_pid,), name="deformreg-watchdog", daemon=True).start()


WATCHDOG_POLL_S = 1.0


def _exit_with(service_pid: int) -> None:
    pidfd = None
    if hasattr(os, "pidfd_open"):
        try:
            pidfd = os.pidfd_open(service_pid)
        except OSError:
            pidfd = None
    if pidfd is not None:
        select.select([pidfd], [], [])  # readable once the process has exited
        os._exit(1)
    while True:
        try:
            os.kill(service_pid, 0)
        except ProcessLookupError:
            os._exit(1)
        except PermissionError:
            pass
        time.sleep(WATCHDOG_POLL_S)
