"""Parser processes SIGKILLed at random moments while 20 clients upload valid files: every upload ends 201,
or 503 with Retry-After (its parser was killed under it twice), never 422 or 500; afterwards every
accepted geometry is there and nothing is left in tmp/."""
from __future__ import annotations

import os
import random
import signal
import threading
import time
from collections import Counter

import httpx
import trimesh

from .helpers import ply_bytes, sphere
from .test_reliability_parser import _forkserver_children

CLIENTS = 20
RUN_S = 8.0


def test_random_parser_kills_never_blame_a_valid_upload(make_server):
    server = make_server(DEFORMREG_WORKERS=1, DEFORMREG_PARSE_WORKERS=2)
    solver_processes = _forkserver_children(server)
    files = [("small.ply", ply_bytes(sphere(2))), ("medium.ply", ply_bytes(sphere(4))),
             ("medium.obj", trimesh.creation.icosphere(subdivisions=5).export(file_type="obj").encode())]
    outcomes: Counter[str] = Counter()
    accepted: list[str] = []
    bad: list[str] = []
    lock = threading.Lock()
    stop = threading.Event()

    def client(seed: int) -> None:
        rng = random.Random(seed)
        with httpx.Client(base_url=server.url, timeout=60) as c:
            while not stop.is_set():
                name, data = rng.choice(files)
                r = c.post("/v1/geometries", files={"file": (name, data)})
                with lock:
                    outcomes[str(r.status_code)] += 1
                    if r.status_code == 201:
                        accepted.append(r.json()["id"])
                    elif not (r.status_code == 503 and r.headers.get("retry-after")):
                        bad.append(f"{r.status_code} {r.text[:200]}")

    kills = 0

    def killer() -> None:
        nonlocal kills
        rng = random.Random(7)
        while not stop.is_set():
            time.sleep(rng.uniform(0.05, 0.4))
            parsers = sorted(_forkserver_children(server) - solver_processes)
            if parsers:
                try:
                    os.kill(rng.choice(parsers), signal.SIGKILL)
                    kills += 1
                except ProcessLookupError:
                    pass

    threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)] + [threading.Thread(target=killer)]
    for t in threads:
        t.start()
    time.sleep(RUN_S)
    stop.set()
    for t in threads:
        t.join(60)
    print(f"{kills} parser kills, outcomes {dict(outcomes)}")
    assert bad == [], bad[:5]
    assert kills >= 10 and outcomes["201"] > 50, (kills, outcomes)
    with httpx.Client(base_url=server.url, timeout=30) as c:
        for gid in accepted[:: max(1, len(accepted) // 40)]:
            assert c.get(f"/v1/geometries/{gid}").status_code == 200
        assert c.post("/v1/geometries", files={"file": files[0]}).status_code == 201
    assert list((server.data_dir / "tmp").glob("upload-*.part")) == []
    assert "Traceback" not in server.log_path.read_text()
