"""Load on the service: python -m bench.service_load [--clients 40] [--workers 2]

Starts `deformreg serve` on a fresh data directory, then N clients at once each upload a source
and a target, submit a job, poll its status until it finishes and download result.glb. With
more jobs than workers, every worker is busy for the whole run. Reports the latency of the
status calls (p50/p95/p99/max), how many jobs succeeded, how busy the workers were, and wall
time. Exit status 1 unless every job succeeded and the status p99 is under --p99-ms.
"""
from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

from tests.service.helpers import FAST, Server, ply_bytes, sphere, squashed

JOB = {**FAST, "max_iterations": 8}


async def _client(i: int, url: str, source: bytes, target: bytes, latencies: list[float],
                  outcomes: dict[str, int], start: asyncio.Event) -> None:
    async with httpx.AsyncClient(base_url=url, timeout=120) as c:
        await start.wait()  # all clients begin together
        s = await c.post("/v1/geometries", files={"file": (f"s{i}.ply", source)})
        t = await c.post("/v1/geometries", files={"file": (f"t{i}.ply", target)})
        s.raise_for_status()
        t.raise_for_status()
        r = await c.post("/v1/jobs", json={"source": s.json()["id"], "target": t.json()["id"], "params": JOB})
        r.raise_for_status()
        job_id = r.json()["id"]
        while True:
            t0 = time.perf_counter()
            r = await c.get(f"/v1/jobs/{job_id}")
            latencies.append(time.perf_counter() - t0)
            status = r.json()["status"]
            if status in ("succeeded", "failed", "cancelled"):
                break
            await asyncio.sleep(0.2)
        if status == "succeeded":
            glb = await c.get(f"/v1/jobs/{job_id}/result.glb")
            status = "succeeded" if glb.status_code == 200 and glb.content[:4] == b"glTF" else "bad result"
        outcomes[status] = outcomes.get(status, 0) + 1


async def _watch(url: str, samples: list[int], stop: asyncio.Event) -> None:
    async with httpx.AsyncClient(base_url=url, timeout=30) as c:
        while not stop.is_set():
            samples.append((await c.get("/healthz")).json()["busy_workers"])
            await asyncio.sleep(0.25)


async def _run(url: str, clients: int) -> tuple[list[float], dict[str, int], list[int], float]:
    mesh = sphere(3)
    source, target = ply_bytes(mesh), ply_bytes(squashed(mesh))
    latencies: list[float] = []
    outcomes: dict[str, int] = {}
    samples: list[int] = []
    start, stop = asyncio.Event(), asyncio.Event()
    tasks = [asyncio.create_task(_client(i, url, source, target, latencies, outcomes, start)) for i in range(clients)]
    watcher = asyncio.create_task(_watch(url, samples, stop))
    await asyncio.sleep(0.5)
    t0 = time.perf_counter()
    start.set()
    results = await asyncio.gather(*tasks, return_exceptions=True)
    wall = time.perf_counter() - t0
    stop.set()
    await watcher
    for r in results:
        if isinstance(r, Exception):
            outcomes[f"error: {type(r).__name__}"] = outcomes.get(f"error: {type(r).__name__}", 0) + 1
    return latencies, outcomes, samples, wall


def _pct(sorted_values: list[float], q: float) -> float:
    return sorted_values[min(len(sorted_values) - 1, int(q * len(sorted_values)))]


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.service_load")
    ap.add_argument("--clients", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--p99-ms", type=float, default=250.0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="deformreg-load-") as tmp:
        (Path(tmp) / "data").mkdir()
        server = Server(data_dir=Path(tmp) / "data", log_path=Path(tmp) / "server.log",
                        env={"DEFORMREG_WORKERS": str(args.workers)}).start()
        try:
            latencies, outcomes, samples, wall = asyncio.run(_run(server.url, args.clients))
        finally:
            server.stop()
    lat = sorted(latencies)
    ms = {k: 1e3 * _pct(lat, q) for k, q in (("p50", 0.50), ("p95", 0.95), ("p99", 0.99))}
    busy = sum(1 for s in samples if s == args.workers) / max(1, len(samples))
    ok = outcomes.get("succeeded", 0)
    print(f"{args.clients} clients, {args.workers} workers: {ok}/{args.clients} jobs succeeded "
          f"({outcomes}); wall {wall:.1f} s")
    print(f"status calls: {len(lat)}; latency p50 {ms['p50']:.1f} ms, p95 {ms['p95']:.1f} ms, "
          f"p99 {ms['p99']:.1f} ms, max {1e3 * lat[-1]:.1f} ms, mean {1e3 * statistics.fmean(lat):.1f} ms")
    print(f"all {args.workers} workers busy in {busy:.0%} of {len(samples)} samples")
    return 0 if ok == args.clients and ms["p99"] < args.p99_ms else 1


if __name__ == "__main__":
    sys.exit(main())
