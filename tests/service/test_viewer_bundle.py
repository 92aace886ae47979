"""The viewer shipped in service/static/viewer/ is what viewer/ builds: `npm ci` from the lockfile
and `node build.mjs` into a temp folder, then every file must be byte-identical.

Rebuild after changing viewer/: `cd viewer && npm ci && npm run build`. Skipped without node and
npm, except under CI=true, where it fails.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess

import pytest

from .helpers import REPO

VIEWER = REPO / "viewer"
SHIPPED = REPO / "service" / "static" / "viewer"


def _digests(folder) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def test_shipped_viewer_matches_a_fresh_build(tmp_path):
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        if os.environ.get("CI") == "true":
            pytest.fail("CI=true but node/npm are missing: the viewer bundle cannot be checked")
        pytest.skip("node and npm are needed to rebuild the viewer")
    work = tmp_path / "viewer"
    shutil.copytree(VIEWER, work, ignore=shutil.ignore_patterns("node_modules"))
    env = {**os.environ, "npm_config_update_notifier": "false", "npm_config_fund": "false",
           "npm_config_audit": "false"}
    install = subprocess.run([npm, "ci", "--ignore-scripts", "--no-audit", "--no-fund"], cwd=work, env=env,
                             capture_output=True, text=True, timeout=300)
    assert install.returncode == 0, install.stderr[-3000:]
    out = tmp_path / "built"
    build = subprocess.run([node, "build.mjs", str(out)], cwd=work, capture_output=True, text=True, timeout=120)
    assert build.returncode == 0, build.stderr[-3000:]
    assert _digests(out) == _digests(SHIPPED), (
        "service/static/viewer/ is not what viewer/ builds: run `cd viewer && npm ci && npm run build` and commit")
