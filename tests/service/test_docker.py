"""docker/: there is no Docker engine here, so check what the image would run, and run it without Docker.

The Dockerfile must install with `pip install .` and start `deformreg serve --host 0.0.0.0`
(the README's commands); its health check command is run against a real server.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _instructions() -> list[tuple[str, str]]:
    text = (REPO / "docker" / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _healthcheck_argv() -> list[str]:
    rest = next(r for w, r in _instructions() if w == "HEALTHCHECK")
    return json.loads(rest[rest.index("CMD") + 3:].strip())


def test_dockerfile_runs_the_readme_commands():
    instr = _instructions()
    assert ("RUN", "pip install .") in instr
    cmd = json.loads(next(r for w, r in instr if w == "CMD"))
    assert cmd == ["deformreg", "serve", "--host", "0.0.0.0"]
    env = " ".join(r for w, r in instr if w == "ENV")
    assert "DEFORMREG_DATA_DIR=/data" in env
    assert ("VOLUME", '["/data"]') in instr
    compose = (REPO / "docker" / "compose.yaml").read_text()
    assert "deformreg-data:/data" in compose and "dockerfile: docker/Dockerfile" in compose
    assert json.dumps(_healthcheck_argv()).replace(" ", "") in compose.replace(" ", "").replace("\"CMD\",", "")


def test_healthcheck_command_against_the_server(shared_server):
    argv = _healthcheck_argv()
    assert argv[0] == "python"
    code = argv[-1].replace("127.0.0.1:8000", f"127.0.0.1:{shared_server.port}")
    ok = subprocess.run([sys.executable, *argv[1:-1], code], timeout=30)
    assert ok.returncode == 0
    dead = subprocess.run([sys.executable, *argv[1:-1], argv[-1].replace("127.0.0.1:8000", "127.0.0.1:9")],
                          capture_output=True, timeout=30)
    assert dead.returncode != 0
