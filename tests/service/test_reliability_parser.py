"""A parser process that dies blames no file but the one that kills a fresh parser on its own.

The real server (a subprocess) has its parser process SIGKILLed while it parses a large upload with
others queued behind it: every upload gets 201, and the death is logged with the geometry id. In the
app run in-process, the parse function is replaced by one that kills or crashes its own process on
chosen files (it runs in the parser child; the test module is importable there), so each rule is
checked exactly: one death is retried, two SIGKILLs are 503 with Retry-After, two crashes are 422,
a preview is treated the same, a parse past PARSE_TIMEOUT_S is 422 and the next upload is served.
"""
from __future__ import annotations

import asyncio
import functools
import logging
import os
import signal
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import httpx
import pytest
import trimesh

from service.api.routes import files as files_routes
from service.files import ingest as real_ingest
from service.files import parser_pool

from .helpers import PROBLEM_JSON, ply_bytes, run_app, sphere, upload

SMALL = ply_bytes(sphere(2))
REAL_STORED_GLB = files_routes.stored_glb


def _children(pid: int) -> list[int]:
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = open(f"/proc/{entry}/stat").read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry))
    return out


def _forkserver_children(server) -> set[int]:
    servers = [p for p in _children(server.proc.pid)
               if "forkserver" in open(f"/proc/{p}/cmdline", "rb").read().decode(errors="replace")]
    assert len(servers) == 1
    return set(_children(servers[0]))


@functools.cache
def big_obj() -> bytes:
    """About 10 MB of OBJ (163 842 vertices): a second or two to parse."""
    mesh = trimesh.creation.icosphere(subdivisions=7)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces.tolist()]
    return ("\n".join(lines) + "\n").encode()


def test_a_parser_killed_mid_parse_fails_no_upload(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_PARSE_WORKERS=1, DEFORMREG_PARSE_EXPRESS_BYTES=0)
    solver_processes = _forkserver_children(server)
    big = big_obj()
    results: dict[str, httpx.Response] = {}

    def send(name: str, data: bytes, filename: str) -> None:
        with server.client() as c:
            results[name] = upload(c, data, filename)

    threads = [threading.Thread(target=send, args=("big", big, "big.obj"))]
    threads[0].start()
    deadline = time.monotonic() + 20
    while not (parsers := _forkserver_children(server) - solver_processes):
        assert time.monotonic() < deadline, "the big upload never reached a parser"
        time.sleep(0.01)
    for i in range(3):  # queued behind the big one, in the one parser slot
        threads.append(threading.Thread(target=send, args=(f"small{i}", SMALL, "small.ply")))
        threads[-1].start()
    time.sleep(0.2)
    for pid in parsers:
        os.kill(pid, signal.SIGKILL)
    for t in threads:
        t.join(60)
    assert {name: r.status_code for name, r in results.items()} == {"big": 201, "small0": 201, "small1": 201,
                                                                     "small2": 201}, \
        {name: r.text[:200] for name, r in results.items()}
    big_id = results["big"].json()["id"]
    log = server.log_path.read_text()
    assert f"died while on upload {big_id} (OBJ, {len(big)} bytes)" in log, log
    assert "killed by SIGKILL" in log

    # an idle parser killed from outside: the next upload is served by a new one, nothing logged as its fault
    for pid in _forkserver_children(server) - solver_processes:
        os.kill(pid, signal.SIGKILL)
    time.sleep(0.2)
    with server.client() as c:
        r = upload(c, SMALL, "after.ply")
        assert r.status_code == 201, r.text
    assert f"died while on upload {r.json()['id']}" not in server.log_path.read_text()


# -------------------------------------------------- in-process, with a parse function that misbehaves
MARK_KILL_ONCE = b"comment kill-once"
MARK_KILL_ALWAYS = b"comment kill-always"
MARK_CRASH = b"comment crash"
MARK_SLOW = b"comment slow"


def misbehaving_ingest(upload_path: str, file_type: str, out_path: str, max_vertices: int):
    """Runs in the parser child: dies or stalls as the file's marker says, else parses it for real."""
    data = Path(upload_path).read_bytes()
    if MARK_KILL_ALWAYS in data:
        os.kill(os.getpid(), signal.SIGKILL)
    if MARK_KILL_ONCE in data:
        flag = Path(upload_path + ".killed")
        if not flag.exists():
            flag.touch()
            os.kill(os.getpid(), signal.SIGKILL)
    if MARK_CRASH in data:
        os.abort()
    if MARK_SLOW in data:
        time.sleep(60)
    return real_ingest.ingest(upload_path, file_type, out_path, max_vertices)


def marked(mark: bytes) -> bytes:
    """A valid PLY with a marker comment in its header."""
    return SMALL.replace(b"ply\n", b"ply\n" + mark + b"\n", 1)


def _problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"].startswith(PROBLEM_JSON)
    return r.json()


async def _post(client: httpx.AsyncClient, data: bytes, name: str = "m.ply") -> httpx.Response:
    return await client.post("/v1/geometries", files={"file": (name, data)})


def test_one_death_is_retried_two_kills_are_503_two_crashes_are_422(tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(parser_pool, "ingest", SimpleNamespace(ingest=misbehaving_ingest))
    caplog.set_level(logging.WARNING, logger="deformreg.parser")

    async def scenario(client: httpx.AsyncClient) -> None:
        once, always, crash, ok = await asyncio.gather(
            _post(client, marked(MARK_KILL_ONCE)), _post(client, marked(MARK_KILL_ALWAYS)),
            _post(client, marked(MARK_CRASH)), _post(client, SMALL))
        assert once.status_code == 201, once.text
        assert ok.status_code == 201, ok.text  # parsed beside the ones that died
        body = _problem(always, 503)
        assert always.headers["retry-after"] == str(parser_pool.RETRY_AFTER_S)
        assert "killed" in body["detail"] and "retry later" in body["detail"]
        body = _problem(crash, 422)
        assert "crashed on this file" in body["detail"]
        last = await _post(client, SMALL)
        assert last.status_code == 201
        stored = {p.stem for p in (tmp_path / "data" / "geometries").iterdir()}
        assert stored == {r.json()["id"] for r in (once, ok, last)}  # nothing left of the refused ones

    run_app(tmp_path, scenario, parse_workers=2, parse_express_bytes=0)
    text = caplog.text
    assert "runs again, alone, on a fresh process" in text and "killed by SIGKILL" in text
    assert "crashed a fresh parser process on its own (killed by SIGABRT)" in text
    events = {getattr(r, "event", None) for r in caplog.records}
    assert {"parser_died", "parser_killed", "parser_crashed"} <= events
    assert all(getattr(r, "geometry_id", None) for r in caplog.records if getattr(r, "event", None))


def killed_once_glb(npz_path: str) -> bytes:
    """A preview function that kills its own process the first time, then renders for real."""
    flag = Path(npz_path + ".killed")
    if not flag.exists():
        flag.touch()
        os.kill(os.getpid(), signal.SIGKILL)
    return REAL_STORED_GLB(npz_path)


def test_a_preview_whose_process_dies_is_rendered_again(tmp_path, monkeypatch):
    async def scenario(client: httpx.AsyncClient) -> None:
        gid = (await _post(client, SMALL)).json()["id"]
        monkeypatch.setattr(files_routes, "stored_glb", killed_once_glb)
        r = await client.get(f"/v1/geometries/{gid}/file.glb")
        assert r.status_code == 200, r.text
        assert r.content[:4] == b"glTF"
        (tmp_path / "data" / "geometries" / f"{gid}.npz.killed").unlink()

    run_app(tmp_path, scenario)


def test_a_parse_past_the_time_limit_is_refused_and_the_slot_recovers(tmp_path, monkeypatch):
    monkeypatch.setattr(parser_pool, "ingest", SimpleNamespace(ingest=misbehaving_ingest))

    async def scenario(client: httpx.AsyncClient) -> None:
        t0 = time.monotonic()
        body = _problem(await _post(client, marked(MARK_SLOW)), 422)
        assert "longer than the limit of 3 s" in body["detail"]
        assert time.monotonic() - t0 < 10
        assert (await _post(client, SMALL)).status_code == 201

    run_app(tmp_path, scenario, parse_timeout_s=3.0, parse_express_bytes=0)


@pytest.mark.parametrize("express", [0, 1024 * 1024])
def test_a_small_upload_waits_behind_a_large_one_only_without_the_express_slot(tmp_path, express):
    """Measured here: a 24 KB PLY sent while a ~10 MB OBJ parses (one parse worker)."""
    big = big_obj()

    async def scenario(client: httpx.AsyncClient) -> None:
        await _post(client, SMALL)  # warm the processes
        big_task = asyncio.create_task(_post(client, big, "big.obj"))
        await asyncio.sleep(0.3)
        t0 = time.monotonic()
        small = await _post(client, SMALL)
        took = time.monotonic() - t0
        assert small.status_code == 201
        assert (await big_task).status_code == 201
        print(f"express={express}: small upload {took:.2f} s behind the big one")
        if express:
            assert took < 0.5, took
        else:
            assert took > 0.3 or big_task.done(), took

    run_app(tmp_path, scenario, parse_workers=1, parse_express_bytes=express)
