"""Test helpers: a real `deformreg serve` in a subprocess, small meshes, upload/submit/wait shortcuts."""
from __future__ import annotations

import asyncio
import io
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
import trimesh

FAST = {"stiffness_stages": 2, "max_iterations": 5, "node_count": 50}
"""Real solver parameters that finish a 642-vertex job in well under a second."""
MEDIUM = {"stiffness_stages": 4, "max_iterations": 10, "tolerance": 1e-9, "motion_tolerance": 1e-12, "node_count": 100}
"""A few seconds of solving: long enough to be caught running."""
ENDLESS = {"stiffness_stages": 50, "max_iterations": 1000, "tolerance": 1e-12, "motion_tolerance": 1e-12,
           "node_count": 100}
"""Settings that never stop early: the default small sphere pair still converges to machine precision in a few
seconds (3-5 s on 2 cores; Gauss-Newton stalls there), long enough for the tests that cancel or kill it at
once. A job that must outlive a longer wait runs them on `long_pair`."""
PROBLEM_JSON = "application/problem+json"
REPO = Path(__file__).resolve().parents[2]


def child_env(**extra: str) -> dict[str, str]:
    """The environment for a subprocess: this checkout's packages first, whatever is installed."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    data_dir: Path
    env: dict[str, str]
    log_path: Path
    port: int = field(default_factory=free_port)
    proc: subprocess.Popen | None = None
    log_level: str = "warning"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0) -> Server:
        env = child_env(DEFORMREG_DATA_DIR=str(self.data_dir), **self.env)
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port), "--log-level", self.log_level],
            env=env, stdout=log, stderr=subprocess.STDOUT, cwd=self.data_dir.parent, start_new_session=True)
        log.close()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log_path.read_text()}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"server did not come up:\n{self.log_path.read_text()}")

    def kill_hard(self) -> None:
        """SIGKILL the service process itself (not its group): a crash."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                pass
        try:  # anything left in its session (solver processes, the forkserver)
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait(10)

    def client(self, **kw) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, **kw)

    def db(self) -> sqlite3.Connection:
        return sqlite3.connect(self.data_dir / "jobs.sqlite3", timeout=10)

    def worker_pid(self, job_id: str) -> int | None:
        with self.db() as c:
            row = c.execute("SELECT worker_pid FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else row[0]


def run_app(tmp_path: Path, scenario: Callable[[httpx.AsyncClient], Awaitable[None]], **settings) -> None:
    """Run `scenario(client)` against the app in this process (its lifespan running, httpx's ASGI
    transport), so a test can patch a seam inside the service. Settings: 1 worker, no keys, plus `settings`."""
    from service.api.app import create_app
    from service.settings import Settings

    async def main() -> None:
        app = create_app(Settings(_env_file=None, data_dir=tmp_path / "data", workers=1, api_keys=[], **settings))
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://app", timeout=30) as client:
                await scenario(client)
    asyncio.run(main())


def sphere(subdivisions: int = 3) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=subdivisions)


def squashed(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A smooth, known deformation of `mesh`: an anisotropic scale plus a bulge."""
    v = np.asarray(mesh.vertices) * [1.2, 1.0, 0.9]
    v[:, 2] += 0.1 * np.exp(-((v[:, 0] - 0.5) ** 2 + v[:, 1] ** 2) / 0.2)
    return trimesh.Trimesh(v, mesh.faces, process=False)


def noisy_frames(count: int = 4, noise: float = 0.005, seed: int = 3) -> list[trimesh.PointCloud]:
    """`count` frames of a stretching, bending 642-point sphere as point clouds with Gaussian noise (`noise` x the
    diagonal per coordinate): noisy enough that a sequence without a template fuses its template (frame_noise above
    the clean level), small enough to run in about a second with SEQ_FAST. The coordinates are float32 values, so a
PLY upload (trimesh writes float32) holds exactly these points."""
    mesh = sphere(3)
    rng = np.random.default_rng(seed)
    diagonal = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    frames = []
    for k in range(count):
        v = np.asarray(mesh.vertices).copy()
        v[:, 0] *= 1.0 + 0.04 * k
        v[:, 2] += 0.12 * k * v[:, 0] ** 2
        noisy = v + rng.normal(scale=noise * diagonal, size=v.shape)
        frames.append(trimesh.PointCloud(noisy.astype(np.float32).astype(np.float64)))   # as a PLY stores them
    return frames


SEQ_FAST = {"registration": {"node_count": 60, "stiffness_stages": 3, "max_iterations": 8}}
"""Sequence parameters that track a few small frames in about a second."""


def ply_bytes(mesh: trimesh.Trimesh | trimesh.PointCloud) -> bytes:
    return mesh.export(file_type="ply")


def upload(client: httpx.Client, data: bytes, filename: str = "mesh.ply") -> httpx.Response:
    return client.post("/v1/geometries", files={"file": (filename, data)})


def long_pair(client: httpx.Client, subdivisions: int = 5) -> tuple[str, str]:
    """A bigger sphere and its squashed copy for ENDLESS jobs that must stay running: subdivisions 5 (10 242
    vertices, 490 KB PLY) solve for well over 40 s, 4 (2562 vertices, 98 KB, under the shared server's 200 KB
    upload limit) for about 10 s."""
    big = sphere(subdivisions)
    return upload_pair(client, big, squashed(big))


def upload_pair(client: httpx.Client, source=None, target=None) -> tuple[str, str]:
    source = source if source is not None else sphere()
    target = target if target is not None else squashed(source)
    s = upload(client, ply_bytes(source), "source.ply")
    t = upload(client, ply_bytes(target), "target.ply")
    assert s.status_code == 201, s.text
    assert t.status_code == 201, t.text
    return s.json()["id"], t.json()["id"]


def submit(client: httpx.Client, source: str, target: str, params: dict, **extra) -> dict:
    r = client.post("/v1/jobs", json={"source": source, "target": target, "params": params, **extra})
    assert r.status_code == 202, r.text
    return r.json()


def wait_for(client: httpx.Client, job_id: str, statuses=("succeeded", "failed", "cancelled"),
             timeout: float = 60.0, predicate=None) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in statuses and (predicate is None or predicate(job)):
            return job
        if time.monotonic() > deadline:
            raise AssertionError(f"job {job_id} still {job['status']} after {timeout} s: {job}")
        time.sleep(0.05)


def wait_running_with_progress(client: httpx.Client, job_id: str, timeout: float = 60.0) -> dict:
    return wait_for(client, job_id, ("running",), timeout, predicate=lambda j: j["progress"] is not None)


def load_glb(data: bytes):
    scene = trimesh.load(io.BytesIO(data), file_type="glb", process=False, maintain_order=True)
    geoms = list(scene.geometry.values()) if isinstance(scene, trimesh.Scene) else [scene]
    assert len(geoms) == 1
    return geoms[0]


def files_under(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def node_project(folder: Path, work: Path, what: str) -> str:
    """Copy the npm project `folder` (without node_modules) to `work` and `npm ci` it there; returns the
    node executable. Skips without node and npm, except under CI=true, where it fails (`what` says why)."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but node/npm are missing: {what}")
        pytest.skip(f"node and npm are needed: {what}")
    shutil.copytree(folder, work, ignore=shutil.ignore_patterns("node_modules"))
    env = {**os.environ, "npm_config_update_notifier": "false", "npm_config_fund": "false",
           "npm_config_audit": "false"}
    install = subprocess.run([npm, "ci", "--ignore-scripts", "--no-audit", "--no-fund"], cwd=work, env=env,
                             capture_output=True, text=True, timeout=300)
    assert install.returncode == 0, install.stderr[-3000:]
    return node
