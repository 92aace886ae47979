"""The randomized crash drill, shared by the bounded test and `python -m bench.service_crash`.

Each round starts the service on the same data directory, lets clients upload and submit jobs,
and SIGKILLs the service process at a random moment (during an upload, a submission, a solve or
a result write). A final round waits for everything. Then every request the service answered
with 201 or 202 must still be there: each accepted geometry readable, each accepted job
succeeded, and each result file's bytes match the ETag that was committed with the job.
"""
from __future__ import annotations

import hashlib
import random
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from .helpers import FAST, Server, ply_bytes, sphere, squashed

PARAMS = [FAST, {**FAST, "max_iterations": 8}, {**FAST, "stiffness_stages": 3}]


@dataclass
class Accepted:
    geometries: set[str] = field(default_factory=set)
    jobs: set[str] = field(default_factory=set)
    requests: int = 0
    transport_errors: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


@dataclass
class DrillReport:
    rounds: int
    kills: int
    requests: int
    accepted_jobs: int
    accepted_geometries: int
    lost_jobs: list[str]
    lost_geometries: list[str]
    not_succeeded: dict[str, str]
    torn_results: list[str]
    seconds: float

    def summary(self) -> str:
        return (f"{self.rounds} rounds, {self.kills} SIGKILLs of the service, {self.requests} requests; accepted "
                f"{self.accepted_jobs} jobs and {self.accepted_geometries} geometries; lost jobs "
                f"{len(self.lost_jobs)}, lost geometries {len(self.lost_geometries)}, jobs not succeeded "
                f"{len(self.not_succeeded)}, torn results {len(self.torn_results)}; {self.seconds:.0f} s")


def _client_loop(url: str, accepted: Accepted, stop: threading.Event, rng: random.Random,
                 mesh_bytes: tuple[bytes, bytes], pause_s: float) -> None:
    with httpx.Client(base_url=url, timeout=10) as c:
        while not stop.is_set():
            try:
                with accepted.lock:
                    geoms = sorted(accepted.geometries)
                    accepted.requests += 1
                if len(geoms) < 2 or rng.random() < 0.25:
                    r = c.post("/v1/geometries", files={"file": ("m.ply", mesh_bytes[rng.random() < 0.5])})
                    if r.status_code == 201:
                        with accepted.lock:
                            accepted.geometries.add(r.json()["id"])
                    continue
                src, tgt = rng.sample(geoms, 2)
                r = c.post("/v1/jobs", json={"source": src, "target": tgt, "params": rng.choice(PARAMS)})
                if r.status_code == 202:
                    with accepted.lock:
                        accepted.jobs.add(r.json()["id"])
                time.sleep(rng.uniform(0, pause_s))
            except httpx.TransportError:
                with accepted.lock:
                    accepted.transport_errors += 1
                time.sleep(0.05)


def run_drill(data_dir: Path, log_dir: Path, *, rounds: int, seed: int = 0, clients: int = 2,
              workers: int = 2, max_kill_delay_s: float = 3.0, pause_s: float = 0.05,
              final_timeout_s: float = 300.0) -> DrillReport:
    rng = random.Random(seed)
    t0 = time.monotonic()
    accepted = Accepted()
    source = sphere(2)
    mesh_bytes = (ply_bytes(source), ply_bytes(squashed(source)))
    env = {"DEFORMREG_WORKERS": str(workers), "DEFORMREG_KILL_GRACE_S": "1"}
    kills = 0
    for i in range(rounds + 1):
        server = Server(data_dir=data_dir, env=env, log_path=log_dir / f"server-{i}.log").start()
        if i == rounds:
            break
        stop = threading.Event()
        threads = [threading.Thread(target=_client_loop, args=(server.url, accepted, stop,
                                                               random.Random(rng.random()), mesh_bytes, pause_s))
                   for _ in range(clients)]
        for t in threads:
            t.start()
        time.sleep(rng.uniform(0.05, max_kill_delay_s))
        server.kill_hard()  # SIGKILL of the service process: its solver processes follow by their watchdog
        kills += 1
        stop.set()
        for t in threads:
            t.join()
        server.stop()  # reaps anything left in the session (as a supervisor would)

    lost_jobs, lost_geoms, not_ok, torn = [], [], {}, []
    try:
        with server.client() as c:
            for gid in sorted(accepted.geometries):
                if c.get(f"/v1/geometries/{gid}").status_code != 200:
                    lost_geoms.append(gid)
            deadline = time.monotonic() + final_timeout_s
            for jid in sorted(accepted.jobs):
                while True:
                    r = c.get(f"/v1/jobs/{jid}")
                    if r.status_code != 200:
                        lost_jobs.append(jid)
                        break
                    job = r.json()
                    if job["status"] in ("succeeded", "failed", "cancelled") or time.monotonic() > deadline:
                        break
                    time.sleep(0.1)
                if r.status_code != 200:
                    continue
                if job["status"] != "succeeded":
                    not_ok[jid] = f"{job['status']}: {job['error']}"
                    continue
                for kind in ("glb", "json"):
                    res = c.get(job["links"][f"result_{kind}"])
                    etag = res.headers.get("etag", "").strip('"')
                    if res.status_code != 200 or hashlib.sha256(res.content).hexdigest() != etag:
                        torn.append(f"{jid}/{kind}")
    finally:
        server.stop()
    return DrillReport(rounds=rounds, kills=kills, requests=accepted.requests, accepted_jobs=len(accepted.jobs),
                       accepted_geometries=len(accepted.geometries), lost_jobs=lost_jobs,
                       lost_geometries=lost_geoms, not_succeeded=not_ok, torn_results=torn,
                       seconds=time.monotonic() - t0)
