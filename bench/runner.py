"""Run one (case, method) in a fresh spawned process, with a time cap.

Time: perf_counter around the method call only (imports and case loading excluded; the solver's compiled
kernels are built by warm_up before the first timed run).
Memory: the worker's ru_maxrss (peak resident set of that fresh process, which includes the
interpreter and the imported libraries, about the same for every method: every worker imports all
of them before the clock starts), and the RSS just before the call, so the growth can be read too.
A method that raises, dies or runs past the cap comes back as a failure with its reason.
"""
from __future__ import annotations

import multiprocessing as mp
import traceback
from dataclasses import dataclass, field

from .case import Case
from .methods import Options


@dataclass
class RunRecord:
    case: str
    method: str
    status: str                    # "ok" or "FAILED"
    reason: str | None = None
    wall_s: float | None = None
    peak_rss_mb: float | None = None
    rss_before_mb: float | None = None
    cpu_s: float | None = None     # user + system CPU seconds of the worker during the call
    load_1min: float | None = None  # the machine's 1-minute load average when the call started
    iterations: int | None = None
    metrics: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)


def _rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as fh:
            import os
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1024**2
    except OSError:
        return None


def _import_everything() -> None:
    """Load every method's libraries before timing, so import cost and RSS baseline are alike."""
    import scipy.sparse.linalg  # noqa: F401
    import trimesh.registration  # noqa: F401
    for optional in ("pycpd", "solver", "rtree"):
        try:
            __import__(optional)
        except Exception:  # an absent or broken optional library shows up when its method runs
            pass


def _worker(conn, method_name: str, case: Case, options: Options) -> None:
    import os
    import resource
    import time

    from .methods import METHODS
    try:
        _import_everything()
        before = _rss_mb()
        load = os.getloadavg()[0]
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        out = METHODS[method_name].run(case, options)
        wall = time.perf_counter() - t0
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
        peak = r1.ru_maxrss / 1024.0  # KiB on Linux
        conn.send({"ok": True, "vertices": out.vertices, "iterations": out.iterations, "details": out.details,
                   "wall_s": wall, "cpu_s": cpu, "load_1min": load, "peak_rss_mb": peak, "rss_before_mb": before})
    except BaseException as exc:  # report every failure of the method, whatever its type
        tb = traceback.format_exc(limit=6)
        conn.send({"ok": False, "reason": f"{type(exc).__name__}: {str(exc).strip()[:300]}", "traceback": tb})
    finally:
        conn.close()


def _warm_worker() -> None:
    """Register a small sphere onto a mesh and onto a point cloud, so every compiled kernel (solver.kernels,
    cached on disk next to the solver copy the workers import) is built before any run is timed."""
    import numpy as np
    import trimesh

    import solver
    sphere = trimesh.creation.icosphere(subdivisions=3)
    moved = sphere.vertices * [1.05, 0.97, 1.0] + [0.02, 0.0, 0.01]
    solver.register(sphere, trimesh.Trimesh(moved, sphere.faces, process=False))
    points = moved + np.random.default_rng(0).normal(scale=0.002, size=moved.shape)
    solver.register(sphere, trimesh.PointCloud(points))


def warm_up(timeout_s: float = 600.0) -> tuple[float, str]:
    """Compile the solver's kernels once in a spawned process before the timed runs (otherwise the first run of
    a fresh solver copy pays the compilation: about 12 s of the first case's 16 s, measured). Returns the seconds
    the warm-up took (spawn, imports and two small solves included) and "ok", "failed (exit code N)" or "timed
    out"; a failed warm-up leaves the compilation to the first run, as before."""
    import time
    ctx = mp.get_context("spawn")
    proc = ctx.Process(target=_warm_worker, daemon=True)
    t0 = time.perf_counter()
    proc.start()
    proc.join(timeout_s)
    status = "ok" if proc.exitcode == 0 else f"failed (exit code {proc.exitcode})"
    if proc.is_alive():
        proc.kill()
        proc.join(5)
        status = "timed out"
    return time.perf_counter() - t0, status


def run_isolated(case: Case, method_name: str, options: Options, timeout_s: float):
    """Returns (record, vertices or None)."""
    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_worker, args=(send, method_name, case, options), daemon=True)
    proc.start()
    send.close()
    rec = RunRecord(case=case.name, method=method_name, status="FAILED")
    try:
        if not recv.poll(timeout_s):
            rec.reason = f"time cap: no result after {timeout_s:.0f} s (killed)"
            return rec, None
        try:
            msg = recv.recv()
        except EOFError:
            proc.join(5)
            rec.reason = f"worker died (exit code {proc.exitcode})"
            return rec, None
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        recv.close()
    if not msg["ok"]:
        rec.reason = msg["reason"]
        rec.details = {"traceback": msg["traceback"]}
        return rec, None
    rec.status = "ok"
    rec.wall_s, rec.peak_rss_mb, rec.rss_before_mb = msg["wall_s"], msg["peak_rss_mb"], msg["rss_before_mb"]
    rec.cpu_s, rec.load_1min = msg["cpu_s"], msg["load_1min"]
    rec.iterations, rec.details = msg["iterations"], msg["details"]
    return rec, msg["vertices"]
