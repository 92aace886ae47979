"""The executors compared: python -m bench.executors [--jobs 20] [--workers 2] [--repeats 1]

Runs the real service (`deformreg serve` in a subprocess) twice on a fresh data directory each: with
DEFORMREG_EXECUTOR=local and WORKERS solver processes, and with DEFORMREG_EXECUTOR=dask://... on a
distributed.LocalCluster of WORKERS worker processes (1 thread each) started here. In each:

1. warm-up: WORKERS jobs, not counted (the solver imports, the first connections);
2. throughput: JOBS small jobs (642-vertex sphere onto a squashed copy) submitted at once, polled until
   all finish; jobs/s = JOBS / wall time from the first submission to the last success;
3. overhead per job: for each of those jobs, (finished_at - started_at) minus the solver's own time
   (the sum of the laps in metrics.timings): reading the inputs, shipping them to the worker, the result files as
   bytes, shipping them back, the atomic writes and the store update;
4. round trip: ROUND_TRIPS jobs one after another, each timed from POST /v1/jobs to "succeeded" seen by a
   client polling every 10 ms (median), and the same minus its solver time.

Then the same solve alone, SOLVES times (median wall and CPU): in this process, and as a task on a one-worker
LocalCluster, without a progress callback and with the job's DaskChannel (its events and stop polls).

Prints a Markdown table. Timings on a shared machine are inflated by load: the load average is printed.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

import httpx

from tests.service.helpers import FAST, Server, ply_bytes, sphere, squashed

JOB = {**FAST, "max_iterations": 8}
ROUND_TRIPS = 10
SOLVES = 10
LAPS = ("prepare", "rigid", "graph", "deform", "finalize")
"""The consecutive stages of solver.register's metrics.timings (solver/registration.py, Timings.stage):
together, the whole solve; the other keys are parts of "deform"."""


def _upload_pair(c: httpx.Client) -> tuple[str, str]:
    mesh = sphere(3)
    ids = []
    for name, m in (("s.ply", mesh), ("t.ply", squashed(mesh))):
        r = c.post("/v1/geometries", files={"file": (name, ply_bytes(m))})
        r.raise_for_status()
        ids.append(r.json()["id"])
    return ids[0], ids[1]


def _submit(c: httpx.Client, src: str, tgt: str) -> str:
    r = c.post("/v1/jobs", json={"source": src, "target": tgt, "params": JOB})
    r.raise_for_status()
    return r.json()["id"]


def _wait_all(c: httpx.Client, ids: list[str], poll_s: float) -> dict[str, dict]:
    done: dict[str, dict] = {}
    while len(done) < len(ids):
        for job_id in ids:
            if job_id in done:
                continue
            job = c.get(f"/v1/jobs/{job_id}").json()
            if job["status"] in ("succeeded", "failed", "cancelled"):
                if job["status"] != "succeeded":
                    raise RuntimeError(f"job {job_id} {job['status']}: {job['error']}")
                done[job_id] = job
        time.sleep(poll_s)
    return done


def _solver_s(job: dict) -> float:
    return sum(job["metrics"]["timings"][lap] for lap in LAPS)


def _run_s(job: dict) -> float:
    return (datetime.fromisoformat(job["finished_at"]) - datetime.fromisoformat(job["started_at"])).total_seconds()


def measure(server: Server, jobs: int, workers: int) -> dict[str, float]:
    with server.client() as c:
        deadline = time.monotonic() + 60
        while c.get("/readyz").status_code != 200 or c.get("/healthz").json()["workers"] < workers:
            if time.monotonic() > deadline:
                raise RuntimeError("the service did not get ready")
            time.sleep(0.1)
        src, tgt = _upload_pair(c)
        _wait_all(c, [_submit(c, src, tgt) for _ in range(workers)], 0.05)  # warm-up

        t0 = time.perf_counter()
        ids = [_submit(c, src, tgt) for _ in range(jobs)]
        batch = _wait_all(c, ids, 0.02)
        wall = time.perf_counter() - t0
        overheads = [_run_s(j) - _solver_s(j) for j in batch.values()]
        solver = [_solver_s(j) for j in batch.values()]

        trips, trip_overheads = [], []
        for _ in range(ROUND_TRIPS):
            t1 = time.perf_counter()
            job = _wait_all(c, [_submit(c, src, tgt)], 0.01)
            trip = time.perf_counter() - t1
            trips.append(trip)
            trip_overheads.append(trip - _solver_s(next(iter(job.values()))))
    return {"wall_s": wall, "jobs_per_s": jobs / wall, "overhead_ms": 1e3 * statistics.median(overheads),
            "overhead_p90_ms": 1e3 * sorted(overheads)[int(0.9 * (len(overheads) - 1))],
            "solver_ms": 1e3 * statistics.median(solver), "round_trip_ms": 1e3 * statistics.median(trips),
            "round_trip_overhead_ms": 1e3 * statistics.median(trip_overheads)}


def run_local(root: Path, jobs: int, workers: int) -> dict[str, float]:
    (root / "local").mkdir()
    server = Server(data_dir=root / "local", log_path=root / "local.log",
                    env={"DEFORMREG_WORKERS": str(workers)}).start()
    try:
        return measure(server, jobs, workers)
    finally:
        server.stop()


def run_dask(root: Path, jobs: int, workers: int) -> dict[str, float]:
    from distributed import LocalCluster

    saved = dict(os.environ)  # the nannies (in this process) set OMP_NUM_THREADS=1 etc. here and keep them
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                           host="127.0.0.1")
    os.environ.clear()
    os.environ.update(saved)  # the service gets the environment the local run had
    try:
        (root / "dask").mkdir()
        server = Server(data_dir=root / "dask", log_path=root / "dask.log",
                        env={"DEFORMREG_EXECUTOR": cluster.scheduler_address.replace("tcp://", "dask://")}).start()
        try:
            return measure(server, jobs, workers)
        finally:
            server.stop()
    finally:
        cluster.close()
        os.environ.clear()
        os.environ.update(saved)


def solve_alone(mode: str = "none") -> tuple[float, float]:
    """(median wall s, median CPU s) of SOLVES solves of the benchmark job in the calling process; mode
    "channel" (inside a Dask task only) reports progress through the job's DaskChannel."""
    import numpy as np

    import solver
    from service.jobs.worker import ProgressReporter

    mesh = sphere(3)
    source = solver.Surface(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    target = solver.Surface(np.asarray(squashed(mesh).vertices), np.asarray(mesh.faces))
    params = solver.RegistrationParams(**JOB)
    solver.register(source, target, params=params)  # warm
    walls, cpus = [], []
    for _ in range(SOLVES):
        progress = None
        if mode == "channel":
            from distributed import get_worker

            from service.jobs.executors.dask_cluster import DaskChannel
            progress = ProgressReporter(DaskChannel("0" * 32, get_worker().get_current_task()), 0.2)
        t0, c0 = time.perf_counter(), time.process_time()
        solver.register(source, target, params=params, progress=progress)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def solves() -> dict[str, tuple[float, float]]:
    from distributed import Client, LocalCluster

    out = {"plain process": solve_alone()}
    saved = dict(os.environ)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=":0",
                      host="127.0.0.1") as cluster, Client(cluster) as client:
        for mode in ("none", "channel"):
            out[f"Dask task ({mode})"] = client.submit(solve_alone, mode, pure=False).result()
    os.environ.clear()
    os.environ.update(saved)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.executors")
    ap.add_argument("--jobs", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1, help="alternate local and dask runs this many times")
    ap.add_argument("--only", choices=("local", "dask"), help="run one executor (and skip the solve-alone part)")
    args = ap.parse_args()
    repo = str(Path(__file__).resolve().parents[1])
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (repo, os.environ.get("PYTHONPATH", "")) if p)
    rows = []
    with tempfile.TemporaryDirectory(prefix="deformreg-executors-") as tmp:
        for i in range(args.repeats):
            for name, run in (("local", run_local), ("dask", run_dask)):
                if args.only not in (None, name):
                    continue
                root = Path(tmp) / f"{name}-{i}"
                root.mkdir()
                load = os.getloadavg()[0]
                result = run(root, args.jobs, args.workers)
                rows.append((name, load, os.getloadavg()[0], result))
                print(f"{name}: {result}", file=sys.stderr, flush=True)
        load = os.getloadavg()[0]
        alone = solves() if args.only is None else {}
    print(f"{args.jobs} jobs ({JOB}), {args.workers} workers, {os.cpu_count()} cores\n")
    print("| executor | load avg (start-end) | wall s | jobs/s | solver ms/job (median) | overhead ms/job "
          "(median, p90) | round trip ms (median) | round trip minus solver ms |")
    print("|---|---|---|---|---|---|---|---|")
    for name, l0, l1, r in rows:
        print(f"| {name} | {l0:.1f}-{l1:.1f} | {r['wall_s']:.2f} | {r['jobs_per_s']:.2f} | {r['solver_ms']:.0f} | "
              f"{r['overhead_ms']:.0f}, {r['overhead_p90_ms']:.0f} | {r['round_trip_ms']:.0f} | "
              f"{r['round_trip_overhead_ms']:.0f} |")
    if not alone:
        return 0
    print(f"\nThe solve alone, median of {SOLVES} (load average {load:.1f}-{os.getloadavg()[0]:.1f}):\n")
    print("| where | wall ms | CPU ms |\n|---|---|---|")
    for where, (wall, cpu) in alone.items():
        print(f"| {where} | {1e3 * wall:.0f} | {1e3 * cpu:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
