"""The child processes that parse and validate uploads (and render previews), off the event loop and off the GIL.

Each slot is one process behind its own single-worker ProcessPoolExecutor, and runs one task at a time;
tasks wait in this process, not in an executor's queue. So a process that dies takes down nothing but
the one task it was running, and that task's file is known:

- a process found dead before a task is handed to it (killed while idle) is replaced; the task goes to
  the new one and nothing is counted;
- a task whose process dies under it is logged (geometry id, type, size, how the process ended) and run
  once more, alone, on a fresh process;
- only when it takes that fresh process down too is the file blamed: ParserCrashed (an upload's 422).
  A process ended by SIGKILL both times (the kernel's OOM killer, an operator), or in a way the
  forkserver could not learn, blames no file: ParserLost (503, retry later). With WORKER_MEMORY_MB
  set, a file too large to parse raises MemoryError in the parser instead (422 either way).

A task running longer than PARSE_TIMEOUT_S has its process killed: ParseTimeout. With
PARSE_EXPRESS_BYTES > 0 an extra slot takes only uploads up to that size, so a small upload never
waits behind a large one.
"""
from __future__ import annotations

import asyncio
import logging
import os
import signal
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import solver

from ..processes import child_init, mp_context, shutdown_pool
from . import ingest

log = logging.getLogger("deformreg.parser")

RETRY_AFTER_S = 5
"""Retry-After of a ParserLost answer."""


class ParserFailure(Exception):
    """A task that the parser processes could not finish; `detail` says why."""

    def __init__(self, detail: str):
        super().__init__(detail)
        self.detail = detail


class ParserCrashed(ParserFailure):
    """The task took down a fresh parser process on its own: the file is to blame."""


class ParserLost(ParserFailure):
    """The parser process was killed from outside (SIGKILL) on every try: no file is to blame; retry later."""

    retry_after_s = RETRY_AFTER_S


class ParseTimeout(ParserFailure):
    """The task ran past the time limit; its process was killed."""


class _Died(Exception):
    def __init__(self, how: str, killed: bool):
        super().__init__(how)
        self.how = how
        self.killed = killed


@dataclass
class _Slot:
    express: bool
    executor: ProcessPoolExecutor | None = None
    busy: bool = False


@dataclass
class _Waiter:
    size: int | None
    future: asyncio.Future = field(default_factory=lambda: asyncio.get_running_loop().create_future())


class ParserPool:
    def __init__(self, workers: int, memory_mb: int = 0, *, timeout_s: float = 0.0, express_bytes: int = 0):
        self._memory_mb = memory_mb
        self._timeout_s = timeout_s
        self._express_bytes = express_bytes
        self._slots = [_Slot(express=False) for _ in range(workers)]
        if express_bytes > 0:
            self._slots.append(_Slot(express=True))
        self._waiting: deque[_Waiter] = deque()
        self._lock = threading.Lock()
        self._started = False
        self._loop: asyncio.AbstractEventLoop | None = None

    def start(self) -> None:
        """Processes start when the first task needs them."""
        self._started = True

    @property
    def ready(self) -> bool:
        return self._started

    def stop(self) -> None:
        """Blocking: call from a thread."""
        self._started = False
        with self._lock:
            executors = [s.executor for s in self._slots if s.executor is not None]
            for s in self._slots:
                s.executor = None
        for executor in executors:
            shutdown_pool(executor, wait=True)

    # ------------------------------------------------------------------ tasks
    async def parse(self, upload: Path, file_type: str, out_path: Path, max_vertices: int) -> ingest.GeometryInfo:
        """Parse in a child process; raises solver.InvalidGeometryError for unusable files (a file that
        crashes a fresh parser, or takes too long, included) and ParserLost when the parser was killed."""
        size = upload.stat().st_size
        what = f"upload {out_path.stem} ({file_type.upper()}, {size} bytes)"
        try:
            return await self._run(what, size, {"geometry_id": out_path.stem}, ingest.ingest, str(upload), file_type,
                                   str(out_path), max_vertices)
        except ParserCrashed:
            raise solver.InvalidGeometryError(
                f"upload: the {file_type.upper()} parser crashed on this file, twice, alone "
                "(corrupt or too large to parse)") from None
        except ParseTimeout:
            raise solver.InvalidGeometryError(
                f"upload: the {file_type.upper()} file takes longer than the limit of {self._timeout_s:g} s "
                "to parse") from None
        except MemoryError:
            raise solver.InvalidGeometryError(
                f"upload: the {file_type.upper()} file needs more memory to parse than is available") from None

    async def run(self, fn: Callable[..., Any], *args: Any, what: str = "a task") -> Any:
        """Run another CPU-bound task (a preview render) in a parser process; raises ParserCrashed,
        ParserLost or ParseTimeout as `parse` does (MemoryError from the task passes through)."""
        return await self._run(what, None, {}, fn, *args)

    async def _run(self, what: str, size: int | None, context: dict, fn: Callable[..., Any], *args: Any) -> Any:
        slot = await self._acquire(size)
        try:
            try:
                return await self._attempt(slot, fn, args)
            except _Died as died:
                first = died
                log.warning("a parser process died while on %s (%s); it runs again, alone, on a fresh process",
                            what, first.how, extra={**context, "event": "parser_died"})
            try:
                return await self._attempt(slot, fn, args)
            except _Died as second:
                if first.killed and second.killed:
                    log.error("the parser process on %s was killed again (%s); answered 'retry later'",
                              what, second.how, extra={**context, "event": "parser_killed"})
                    raise ParserLost("the parser process was killed while on this file, twice (SIGKILL: the "
                                     "machine ran out of memory, or an operator); retry later") from None
                log.error("%s crashed a fresh parser process on its own (%s); refused", what, second.how,
                          extra={**context, "event": "parser_crashed"})
                raise ParserCrashed(f"the parser process crashed on this file, twice, alone ({second.how})") from None
        except ParseTimeout:
            log.error("%s ran past the parse time limit of %g s; its process was killed", what, self._timeout_s,
                      extra={**context, "event": "parse_timeout"})
            raise
        finally:
            self._release(slot)

    async def _attempt(self, slot: _Slot, fn: Callable[..., Any], args: tuple) -> Any:
        executor = self._live_executor(slot)
        try:
            future: Future = executor.submit(fn, *args)
        except BrokenProcessPool:  # it broke between the check and the submit: nothing ran yet
            self._replace(slot, executor)
            executor = self._live_executor(slot)
            future = executor.submit(fn, *args)
        processes = list((getattr(executor, "_processes", None) or {}).values())
        try:
            if self._timeout_s > 0:
                return await asyncio.wait_for(asyncio.wrap_future(future), self._timeout_s)
            return await asyncio.wrap_future(future)
        except BrokenProcessPool:
            self._replace(slot, executor)
            raise _Died(*await asyncio.to_thread(_how_it_ended, processes)) from None
        except asyncio.TimeoutError:
            self._replace(slot, executor)
            raise ParseTimeout(f"ran past the limit of {self._timeout_s:g} s") from None
        except asyncio.CancelledError:  # nobody waits for it any more (the client left, the service stops)
            if not future.done():
                self._replace(slot, executor)
            raise

    def _live_executor(self, slot: _Slot) -> ProcessPoolExecutor:
        """The slot's executor, replaced first when its process is found dead (killed while idle)."""
        with self._lock:
            executor = slot.executor
            if executor is not None and (getattr(executor, "_broken", False) or not all(
                    p.is_alive() for p in (getattr(executor, "_processes", None) or {}).values())):
                log.warning("an idle parser process was found dead; replaced")
                shutdown_pool(executor, wait=False)
                executor = None
            if executor is None:
                executor = ProcessPoolExecutor(max_workers=1, mp_context=mp_context(), initializer=child_init,
                                               initargs=(os.getpid(), self._memory_mb))
                slot.executor = executor
            return executor

    def _replace(self, slot: _Slot, broken: ProcessPoolExecutor) -> None:
        with self._lock:
            if slot.executor is broken:
                slot.executor = None
        shutdown_pool(broken, wait=False)

    # ------------------------------------------------------------- scheduling
    async def _acquire(self, size: int | None) -> _Slot:
        waiter = _Waiter(size)
        self._waiting.append(waiter)
        self._dispatch()
        try:
            return await waiter.future
        except asyncio.CancelledError:
            if waiter.future.done() and not waiter.future.cancelled():
                self._release(waiter.future.result())
            else:
                try:
                    self._waiting.remove(waiter)
                except ValueError:
                    pass
            raise

    def _release(self, slot: _Slot) -> None:
        slot.busy = False
        self._dispatch()

    def _dispatch(self) -> None:
        """Hand free slots to waiting tasks, oldest first; the express slot takes small uploads only."""
        for slot in self._slots:
            if slot.busy:
                continue
            for waiter in self._waiting:
                if waiter.future.done():
                    continue
                if slot.express and (waiter.size is None or waiter.size > self._express_bytes):
                    continue
                self._waiting.remove(waiter)
                slot.busy = True
                waiter.future.set_result(slot)
                break
        while self._waiting and self._waiting[0].future.done():
            self._waiting.popleft()


UNKNOWN_EXIT = 255
"""What multiprocessing's forkserver reports when it could not learn how a process ended."""
EXIT_STATUS_WAIT_S = 10.0
"""How long to wait for a dead parser process's exit status (only on that path: a live one is not waited for). The
forkserver reports it through a pipe, and on a loaded machine that took over the 2 s once allowed: an os.abort()
was logged as 'ended, how is unknown' instead of 'killed by SIGABRT'."""


def _how_it_ended(processes: list) -> tuple[str, bool]:
    """How the dead process ended ('killed by SIGSEGV', 'exit code 1'), and whether that was from outside
    (SIGKILL: the OOM killer, an operator) or is unknown: no evidence against the file."""
    for p in processes:
        p.join(EXIT_STATUS_WAIT_S)
        code = p.exitcode
        if code is None or code == 0:
            continue
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            return f"killed by {name}", -code == signal.SIGKILL
        if code == UNKNOWN_EXIT:
            return "ended, how is unknown", True
        return f"exit code {code}", False
    return "ended, how is unknown", True
