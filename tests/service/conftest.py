from __future__ import annotations

import pytest

from .helpers import Server


@pytest.fixture
def make_server(tmp_path):
    """Start servers on a data dir under tmp_path; every one is stopped (and its children killed) after the test."""
    started: list[Server] = []

    def make(data_dir=None, log_level="warning", **env) -> Server:
        data_dir = data_dir or tmp_path / "data"
        data_dir.mkdir(parents=True, exist_ok=True)
        server = Server(data_dir=data_dir, env={k: str(v) for k, v in env.items()},
                        log_path=tmp_path / f"server-{len(started)}.log", log_level=log_level)
        started.append(server)
        return server.start()

    yield make
    for server in started:
        server.stop()


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory):
    """One server for the tests that do not crash it: 2 workers, a 200 kB upload limit."""
    root = tmp_path_factory.mktemp("shared")
    data_dir = root / "data"
    data_dir.mkdir()
    server = Server(data_dir=data_dir, env={"DEFORMREG_WORKERS": "2", "DEFORMREG_MAX_UPLOAD_BYTES": "200000",
                                            "DEFORMREG_MAX_VERTICES": "5000", "DEFORMREG_MAX_REQUEST_BYTES": "100000"},
                    log_path=root / "server.log")
    server.start()
    yield server
    server.stop()
