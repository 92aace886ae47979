"""Files a crash left behind: no row refers to them, or they are temp files nobody is writing any more.

A crash between the parser's rename of geometries/<id>.npz and the insert of its row leaves a complete
file with no row; a crash a moment earlier, a `.<name>.*.tmp` file (atomic.py); a crash while an upload
arrives, its tmp/upload-*.part; a crash between the retention sweep's row change and its unlink, result
files of an expired or deleted job. `find_orphans` lists them; the runner deletes them at startup (all of
them: nothing is being written then) and in its sweep (only those older than STALE_FILE_S, so a file
whose row is a moment away is never taken).
"""
from __future__ import annotations

import sqlite3
import time
from pathlib import Path

from .layout import RESULT_FILES, DataLayout, is_id


def _rows(layout: DataLayout) -> tuple[set[str], set[str]]:
    """(geometry ids, ids of jobs whose results are kept), read from the store (read-only)."""
    db = sqlite3.connect(f"file:{layout.db_path}?mode=ro", uri=True, timeout=30)
    try:
        geometries = {r[0] for r in db.execute("SELECT id FROM geometries")}
        jobs = {r[0] for r in db.execute("SELECT id FROM jobs WHERE results_expired = 0")}
    finally:
        db.close()
    return geometries, jobs


def find_orphans(layout: DataLayout, min_age_s: float = 0.0) -> list[Path]:
    """Files under the data directory no row refers to, and temp files, last changed `min_age_s` ago or
    earlier. The rows are read after the files are listed, so a file whose row was just written is kept."""
    cutoff = time.time() - min_age_s
    candidates: list[tuple[Path, str, str]] = []  # (path, what it is, the id it belongs to)
    for path in _files(layout.tmp_dir):
        candidates.append((path, "tmp", ""))
    for path in _files(layout.geometry_dir):
        stem = path.name.removesuffix(".npz")
        candidates.append((path, "geometry" if path.suffix == ".npz" and is_id(stem) else "tmp", stem))
    for job_dir in _dirs(layout.jobs_dir):
        for path in _files(job_dir):
            kind = "result" if path.name in RESULT_FILES.values() and is_id(job_dir.name) else "tmp"
            candidates.append((path, kind, job_dir.name))
    candidates = [c for c in candidates if _mtime(c[0]) <= cutoff]
    if not candidates:
        return []
    geometries, jobs = _rows(layout)
    out = []
    for path, kind, owner_id in candidates:
        if kind == "tmp" or (kind == "geometry" and owner_id not in geometries) or \
                (kind == "result" and owner_id not in jobs):
            out.append(path)
    return out


def remove(paths: list[Path]) -> int:
    """Delete the files (and job folders left empty); returns the bytes freed."""
    freed = 0
    for path in paths:
        try:
            freed += path.stat().st_size
            path.unlink()
        except FileNotFoundError:
            continue
        parent = path.parent
        if parent.parent.name == "jobs" and is_id(parent.name):
            try:
                parent.rmdir()
            except OSError:
                pass  # not empty
    return freed


def _files(directory: Path) -> list[Path]:
    try:
        return [p for p in directory.iterdir() if p.is_file()]
    except FileNotFoundError:
        return []


def _dirs(directory: Path) -> list[Path]:
    try:
        return [p for p in directory.iterdir() if p.is_dir()]
    except FileNotFoundError:
        return []


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except FileNotFoundError:
        return float("inf")
