"""The viewer shipped in service/static/viewer/ is what viewer/ builds: `npm ci` from the lockfile
and `node build.mjs` into a temp folder, then every file must be byte-identical.

Rebuild after changing viewer/: `cd viewer && npm ci && npm run build`. Skipped without node and
npm, except under CI=true, where it fails.
"""
from __future__ import annotations

import hashlib
import subprocess

from .helpers import REPO, node_project

VIEWER = REPO / "viewer"
SHIPPED = REPO / "service" / "static" / "viewer"


def _digests(folder) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir()) if p.is_file()}


def test_shipped_viewer_matches_a_fresh_build(tmp_path):
    work = tmp_path / "viewer"
    node = node_project(VIEWER, work, "the viewer bundle cannot be checked")
    out = tmp_path / "built"
    build = subprocess.run([node, "build.mjs", str(out)], cwd=work, capture_output=True, text=True, timeout=120)
    assert build.returncode == 0, build.stderr[-3000:]
    assert _digests(out) == _digests(SHIPPED), (
        "service/static/viewer/ is not what viewer/ builds: run `cd viewer && npm ci && npm run build` and commit")
