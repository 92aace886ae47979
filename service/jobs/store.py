"""The job store: one SQLite database (stdlib sqlite3, WAL) in the data directory.

Two tables: `geometries` (one row per validated upload; the arrays are a .npz file beside
the database) and `jobs` (one row per registration job). Every state change is committed
(synchronous=FULL) before the caller reports it, so a crash never loses an answered request.

The service process and its solver processes open the same file: the service changes a
job's status; a solver process only writes the job's `progress` and reads `stop_requested`.
One connection per JobStore, guarded by a lock; call the methods from worker threads, not
from the event loop.
"""
from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .records import GeometryRecord, JobError, JobRecord, JobStatus, NewJob, StopReason

SCHEMA = """
CREATE TABLE IF NOT EXISTS geometries (
    id           TEXT PRIMARY KEY,
    kind         TEXT NOT NULL,
    num_vertices INTEGER NOT NULL,
    num_faces    INTEGER NOT NULL,
    bounds       TEXT NOT NULL,
    format       TEXT NOT NULL,
    filename     TEXT NOT NULL,
    size_bytes   INTEGER NOT NULL,
    created_at   REAL NOT NULL,
    owner        TEXT NOT NULL DEFAULT ''
);
CREATE TABLE IF NOT EXISTS jobs (
    seq             INTEGER PRIMARY KEY AUTOINCREMENT,
    id              TEXT NOT NULL UNIQUE,
    status          TEXT NOT NULL,
    source_id       TEXT NOT NULL,
    target_id       TEXT NOT NULL,
    params          TEXT NOT NULL,
    landmarks       TEXT,
    idempotency_key TEXT UNIQUE,
    request_hash    TEXT NOT NULL,
    created_at      REAL NOT NULL,
    started_at      REAL,
    finished_at     REAL,
    attempts        INTEGER NOT NULL DEFAULT 0,
    progress        TEXT,
    error           TEXT,
    metrics         TEXT,
    stop_requested  TEXT,
    result_etags    TEXT,
    results_expired INTEGER NOT NULL DEFAULT 0,
    worker_pid      INTEGER,
    owner           TEXT NOT NULL DEFAULT '',
    result_bytes    INTEGER NOT NULL DEFAULT 0,
    kind            TEXT NOT NULL DEFAULT 'registration',
    frame_ids       TEXT,
    frame_rate      REAL
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs (status, seq);
"""

INDEXES = """
CREATE INDEX IF NOT EXISTS jobs_owner ON jobs (owner, seq);
CREATE INDEX IF NOT EXISTS geometries_owner ON geometries (owner);
"""

ADDED_COLUMNS = {
    # table: [(column, declaration)] added after the first release; old databases get them on open
    "geometries": [("owner", "TEXT NOT NULL DEFAULT ''"), ("has_colors", "INTEGER NOT NULL DEFAULT 0")],
    "jobs": [("owner", "TEXT NOT NULL DEFAULT ''"), ("result_bytes", "INTEGER NOT NULL DEFAULT 0"),
             ("kind", "TEXT NOT NULL DEFAULT 'registration'"), ("frame_ids", "TEXT"), ("frame_rate", "REAL")],
}

_UNFINISHED = (JobStatus.QUEUED.value, JobStatus.RUNNING.value)

_USES = ("(j.source_id = {g} OR j.target_id = {g}"
         " OR EXISTS (SELECT 1 FROM json_each(COALESCE(j.frame_ids, '[]')) WHERE value = {g}))")
"""SQL: job row `j` uses geometry {g} as its source, target or one of its frames (a sequence job)."""


class StoreError(Exception):
    """A write the store refused: the base of its exceptions."""


class IdempotencyConflict(StoreError):
    """An Idempotency-Key was reused with a different request body."""

    def __init__(self, job_id: str):
        super().__init__(job_id)
        self.job_id = job_id


class QueueFull(StoreError):
    """Too many queued jobs; the caller should retry later."""


class TooManyJobs(StoreError):
    """The owner already has `limit` queued or running jobs."""

    def __init__(self, limit: int):
        super().__init__(limit)
        self.limit = limit


def _dumps(value: Any) -> str | None:
    return None if value is None else json.dumps(value, allow_nan=False)


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


class JobStore:
    """Rows of geometries and jobs. Thread-safe; every write is its own committed transaction."""

    def __init__(self, db_path: Path, *, create: bool = True):
        self.db_path = Path(db_path)
        self._lock = threading.Lock()
        self._conn = sqlite3.connect(self.db_path, timeout=30.0, isolation_level=None,
                                     check_same_thread=False)
        self._conn.row_factory = sqlite3.Row
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=FULL")
        self._conn.execute("PRAGMA busy_timeout=30000")
        if create:
            with self._lock:
                self._conn.executescript(SCHEMA)
                self._add_missing_columns()
                self._conn.executescript(INDEXES)

    def _add_missing_columns(self) -> None:
        for table, columns in ADDED_COLUMNS.items():
            have = {r["name"] for r in self._conn.execute(f"PRAGMA table_info({table})")}
            for name, decl in columns:
                if name not in have:
                    self._conn.execute(f"ALTER TABLE {table} ADD COLUMN {name} {decl}")

    def ping(self) -> None:
        """A read through the connection (for /readyz); raises sqlite3.Error when the store is unusable."""
        self._one("SELECT 1 FROM jobs LIMIT 1")

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    def _one(self, sql: str, args: tuple = ()) -> sqlite3.Row | None:
        with self._lock:
            return self._conn.execute(sql, args).fetchone()

    # ----------------------------------------------------------------- geometries
    def insert_geometry(self, rec: GeometryRecord) -> None:
        with self._write() as c:
            c.execute(
                "INSERT INTO geometries (id, kind, num_vertices, num_faces, bounds, format, filename,"
                " size_bytes, created_at, owner, has_colors) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                (rec.id, rec.kind, rec.num_vertices, rec.num_faces, json.dumps(rec.bounds), rec.format,
                 rec.filename, rec.size_bytes, rec.created_at, rec.owner, int(rec.has_colors)))

    def get_geometry(self, geometry_id: str, *, owner: str | None = None) -> GeometryRecord | None:
        """The geometry, or None when there is none (or, given an owner, when it is someone else's)."""
        row = self._one("SELECT * FROM geometries WHERE id = ?", (geometry_id,))
        if row is None or (owner is not None and row["owner"] != owner):
            return None
        return _geometry(row)

    def stored_bytes(self, owner: str) -> int:
        """Bytes an owner keeps in the data directory: its geometries plus its unexpired results."""
        with self._lock:
            geoms = self._conn.execute("SELECT COALESCE(SUM(size_bytes), 0) FROM geometries WHERE owner = ?",
                                       (owner,)).fetchone()[0]
            results = self._conn.execute("SELECT COALESCE(SUM(result_bytes), 0) FROM jobs"
                                         " WHERE owner = ? AND results_expired = 0", (owner,)).fetchone()[0]
        return int(geoms) + int(results)

    def expire_geometries(self, created_before: float) -> list[str]:
        """Delete the rows of geometries created before the time that no queued or running job uses.

        Returns their ids (delete their files). In one transaction, so a job submitted meanwhile
        either sees the geometry (and keeps it) or finds it gone (GeometryGone).
        """
        with self._write() as c:
            rows = c.execute(
                "SELECT g.id FROM geometries g WHERE g.created_at < ? AND NOT EXISTS ("
                " SELECT 1 FROM jobs j WHERE j.status IN (?, ?) AND " + _USES.format(g="g.id") + ")",
                (created_before, *_UNFINISHED)).fetchall()
            ids = [r["id"] for r in rows]
            c.executemany("DELETE FROM geometries WHERE id = ?", [(i,) for i in ids])
            return ids

    def delete_geometry(self, geometry_id: str) -> bool:
        """Delete the row unless an unfinished job uses it; returns whether a row went.

        Raises GeometryInUse when a queued or running job references the geometry.
        """
        with self._write() as c:
            busy = c.execute(
                "SELECT j.id FROM jobs j WHERE j.status IN (:queued, :running) AND " + _USES.format(g=":gid")
                + " LIMIT 1", {"gid": geometry_id, "queued": _UNFINISHED[0], "running": _UNFINISHED[1]}).fetchone()
            if busy is not None:
                raise GeometryInUse(busy["id"])
            return c.execute("DELETE FROM geometries WHERE id = ?", (geometry_id,)).rowcount > 0

    # ----------------------------------------------------------------------- jobs
    def create_job(self, new: NewJob, *, max_queued: int, max_active: int | None = None) -> tuple[JobRecord, bool]:
        """Insert a queued job for `new.owner`; returns (job, created). With a known Idempotency-Key, the earlier job.

        A sequence job (kind "sequence") has its template as `source_id` ('' for none), no target ('')
        and its frames, in order, in `frame_ids`; `frame_rate` is its animation's frames per second.

        Idempotency keys are per owner (stored prefixed with the owner), so one key's jobs are
        never found through another's. The geometries must exist and be the owner's (GeometryGone).
        `max_queued`: the most queued jobs in all (QueueFull); `max_active`: the most queued or running
        jobs the owner may have (TooManyJobs).
        """
        owner = new.owner
        scoped_key = None if new.idempotency_key is None else f"{owner}:{new.idempotency_key}"
        with self._write() as c:
            if scoped_key is not None:
                row = c.execute("SELECT * FROM jobs WHERE idempotency_key = ?", (scoped_key,)).fetchone()
                if row is not None:
                    if row["request_hash"] != new.request_hash:
                        raise IdempotencyConflict(row["id"])
                    return _job(row), False
            for gid in dict.fromkeys(g for g in (new.source_id, new.target_id, *(new.frame_ids or ())) if g):
                if c.execute("SELECT 1 FROM geometries WHERE id = ? AND owner = ?", (gid, owner)).fetchone() is None:
                    raise GeometryGone(gid)
            queued = c.execute("SELECT COUNT(*) FROM jobs WHERE status = ?", (JobStatus.QUEUED.value,)).fetchone()[0]
            if queued >= max_queued:
                raise QueueFull()
            if max_active is not None:
                active = c.execute("SELECT COUNT(*) FROM jobs WHERE owner = ? AND status IN (?, ?)",
                                   (owner, *_UNFINISHED)).fetchone()[0]
                if active >= max_active:
                    raise TooManyJobs(max_active)
            c.execute(
                "INSERT INTO jobs (id, status, source_id, target_id, params, landmarks, idempotency_key,"
                " request_hash, created_at, owner, kind, frame_ids, frame_rate) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
                (new.job_id, JobStatus.QUEUED.value, new.source_id, new.target_id, json.dumps(new.params),
                 _dumps(new.landmarks), scoped_key, new.request_hash, time.time(), owner, new.kind,
                 _dumps(new.frame_ids), new.frame_rate))
            return _job(c.execute("SELECT * FROM jobs WHERE id = ?", (new.job_id,)).fetchone()), True

    def get_job(self, job_id: str, *, owner: str | None = None, kind: str | None = None) -> JobRecord | None:
        """The job, or None when there is none (or, given an owner, when it is someone else's; given a
        kind, when it is of another kind)."""
        row = self._one("SELECT * FROM jobs WHERE id = ?", (job_id,))
        if row is None or (owner is not None and row["owner"] != owner) or (kind is not None and row["kind"] != kind):
            return None
        return _job(row)

    def list_jobs(self, *, limit: int, before_seq: int | None = None, status: JobStatus | None = None,
                  owner: str | None = None, kind: str | None = None) -> list[JobRecord]:
        """Newest first; `before_seq` is the cursor (the seq of the last job of the previous page)."""
        sql, args = "SELECT * FROM jobs WHERE 1=1", []
        if kind is not None:
            sql += " AND kind = ?"
            args.append(kind)
        if owner is not None:
            sql += " AND owner = ?"
            args.append(owner)
        if before_seq is not None:
            sql += " AND seq < ?"
            args.append(before_seq)
        if status is not None:
            sql += " AND status = ?"
            args.append(status.value)
        sql += " ORDER BY seq DESC LIMIT ?"
        args.append(limit)
        with self._lock:
            return [_job(r) for r in self._conn.execute(sql, args).fetchall()]

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._conn.execute("SELECT status, COUNT(*) FROM jobs GROUP BY status").fetchall()
        return {r[0]: r[1] for r in rows}

    def running_ids(self) -> set[str]:
        with self._lock:
            rows = self._conn.execute("SELECT id FROM jobs WHERE status = ?", (JobStatus.RUNNING.value,)).fetchall()
        return {r[0] for r in rows}

    def claim_next(self) -> JobRecord | None:
        """Move the oldest queued job to running (attempts + 1) and return it; None if none is queued."""
        with self._write() as c:
            row = c.execute("SELECT id FROM jobs WHERE status = ? ORDER BY seq LIMIT 1",
                            (JobStatus.QUEUED.value,)).fetchone()
            if row is None:
                return None
            c.execute("UPDATE jobs SET status = ?, attempts = attempts + 1, started_at = ?, progress = NULL,"
                      " stop_requested = NULL, worker_pid = NULL WHERE id = ?",
                      (JobStatus.RUNNING.value, time.time(), row["id"]))
            return _job(c.execute("SELECT * FROM jobs WHERE id = ?", (row["id"],)).fetchone())

    def finish(self, job_id: str, status: JobStatus, *, error: JobError | None = None,
               metrics: dict | None = None, result_etags: dict | None = None,
               result_bytes: int = 0) -> JobRecord | None:
        """Running -> a terminal status. Returns the new row, or None when the job was not running."""
        if not status.is_terminal:
            raise ValueError(f"{status} is not a terminal status")
        with self._write() as c:
            n = c.execute(
                "UPDATE jobs SET status = ?, finished_at = ?, error = ?, metrics = ?, result_etags = ?,"
                " result_bytes = ? WHERE id = ? AND status = ?",
                (status.value, time.time(), _dumps(error.as_dict() if error else None), _dumps(metrics),
                 _dumps(result_etags), int(result_bytes), job_id, JobStatus.RUNNING.value)).rowcount
            return _job(c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()) if n else None

    def requeue(self, job_id: str, error: JobError, *, refund_attempt: bool = False) -> None:
        """Running -> queued again (its worker died); `error` records why, until the next outcome.

        refund_attempt: the run never reached the solver (its process was gone before it started),
        so it does not count against max_attempts.
        """
        with self._write() as c:
            c.execute("UPDATE jobs SET status = ?, error = ?, progress = NULL, stop_requested = NULL,"
                      " attempts = attempts - ? WHERE id = ? AND status = ?",
                      (JobStatus.QUEUED.value, json.dumps(error.as_dict()), int(refund_attempt), job_id,
                       JobStatus.RUNNING.value))

    def request_stop(self, job_id: str, reason: StopReason) -> JobRecord | None:
        """Cancel a queued job at once, or flag a running one to stop at its next iteration."""
        with self._write() as c:
            row = c.execute("SELECT status FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                return None
            if row["status"] == JobStatus.QUEUED.value:
                c.execute("UPDATE jobs SET status = ?, finished_at = ?, error = NULL WHERE id = ?",
                          (JobStatus.CANCELLED.value, time.time(), job_id))
            elif row["status"] == JobStatus.RUNNING.value:
                # a cancel never downgrades to a timeout and vice versa: the first reason wins
                c.execute("UPDATE jobs SET stop_requested = COALESCE(stop_requested, ?) WHERE id = ?",
                          (reason.value, job_id))
            return _job(c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone())

    def stop_or_delete(self, job_id: str, *, owner: str, delete_finished: bool) -> tuple[JobRecord | None, str]:
        """DELETE of a job, decided on its status in one transaction: a queued job is cancelled at once
        ("cancelled"), a running one flagged to stop as request_stop(StopReason.CANCEL) does ("stopping"), and a
        finished one (succeeded, failed or cancelled) loses its row with `delete_finished` ("deleted"; its
        Idempotency-Key goes with it), or is left as it is ("finished").

        Returns (the job as it is now, or as it was when its row went; what happened); (None, "") when `owner`
        has no such job. The caller deletes a deleted job's files after this returns: a job's results are
        written before it finishes, never after (finish() moves only a running job), and every other write
        is an UPDATE of an existing row, so neither the row nor the files reappear.
        """
        with self._write() as c:
            row = c.execute("SELECT * FROM jobs WHERE id = ? AND owner = ?", (job_id, owner)).fetchone()
            if row is None:
                return None, ""
            job = _job(row)
            if job.status is JobStatus.QUEUED:
                c.execute("UPDATE jobs SET status = ?, finished_at = ?, error = NULL WHERE id = ?",
                          (JobStatus.CANCELLED.value, time.time(), job_id))
                outcome = "cancelled"
            elif job.status is JobStatus.RUNNING:
                c.execute("UPDATE jobs SET stop_requested = COALESCE(stop_requested, ?) WHERE id = ?",
                          (StopReason.CANCEL.value, job_id))
                outcome = "stopping"
            elif delete_finished:
                c.execute("DELETE FROM jobs WHERE id = ?", (job_id,))
                return job, "deleted"
            else:
                return job, "finished"
            return _job(c.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()), outcome

    def recover_interrupted(self) -> tuple[list[str], list[str]]:
        """After a restart: running jobs go back to the queue (or to cancelled when a cancel was pending).

        Returns (requeued ids, cancelled ids).
        """
        with self._write() as c:
            rows = c.execute("SELECT id, stop_requested FROM jobs WHERE status = ?",
                             (JobStatus.RUNNING.value,)).fetchall()
            requeued, cancelled = [], []
            for r in rows:
                if r["stop_requested"] == StopReason.CANCEL.value:
                    c.execute("UPDATE jobs SET status = ?, finished_at = ? WHERE id = ?",
                              (JobStatus.CANCELLED.value, time.time(), r["id"]))
                    cancelled.append(r["id"])
                else:
                    c.execute("UPDATE jobs SET status = ?, progress = NULL, stop_requested = NULL, error = ?"
                              " WHERE id = ?",
                              (JobStatus.QUEUED.value,
                               json.dumps(JobError("interrupted", "the service restarted while this job "
                                                   "ran; it was queued again").as_dict()), r["id"]))
                    requeued.append(r["id"])
            return requeued, cancelled

    def expire_results(self, finished_before: float) -> list[str]:
        """Mark results of jobs finished before the time as expired; returns their ids (delete their files)."""
        with self._write() as c:
            rows = c.execute("SELECT id FROM jobs WHERE status = ? AND finished_at < ? AND results_expired = 0",
                             (JobStatus.SUCCEEDED.value, finished_before)).fetchall()
            ids = [r["id"] for r in rows]
            c.executemany("UPDATE jobs SET results_expired = 1 WHERE id = ?", [(i,) for i in ids])
            return ids

    # ------------------------------------------------- used by the solver process
    def set_progress(self, job_id: str, progress: dict) -> None:
        with self._write() as c:
            c.execute("UPDATE jobs SET progress = ? WHERE id = ? AND status = ?",
                      (json.dumps(progress, allow_nan=False), job_id, JobStatus.RUNNING.value))

    def set_worker_pid(self, job_id: str, pid: int) -> None:
        with self._write() as c:
            c.execute("UPDATE jobs SET worker_pid = ? WHERE id = ? AND status = ?",
                      (pid, job_id, JobStatus.RUNNING.value))

    def worker_pid(self, job_id: str) -> int | None:
        row = self._one("SELECT worker_pid FROM jobs WHERE id = ? AND status = ?",
                        (job_id, JobStatus.RUNNING.value))
        return None if row is None else row["worker_pid"]

    def stop_reason(self, job_id: str) -> StopReason | None:
        row = self._one("SELECT stop_requested FROM jobs WHERE id = ?", (job_id,))
        if row is None or row["stop_requested"] is None:
            return None
        return StopReason(row["stop_requested"])


class GeometryInUse(StoreError):
    """A queued or running job still needs this geometry."""

    def __init__(self, job_id: str):
        super().__init__(job_id)
        self.job_id = job_id


class GeometryGone(StoreError):
    """A job names a geometry that does not exist (or was deleted meanwhile)."""

    def __init__(self, geometry_id: str):
        super().__init__(geometry_id)
        self.geometry_id = geometry_id


def _geometry(row: sqlite3.Row) -> GeometryRecord:
    return GeometryRecord(id=row["id"], kind=row["kind"], num_vertices=row["num_vertices"],
                          num_faces=row["num_faces"], bounds=json.loads(row["bounds"]),
                          format=row["format"], filename=row["filename"],
                          size_bytes=row["size_bytes"], created_at=row["created_at"], owner=row["owner"],
                          has_colors=bool(row["has_colors"]))


def _job(row: sqlite3.Row) -> JobRecord:
    stop = row["stop_requested"]
    return JobRecord(
        id=row["id"], seq=row["seq"], status=JobStatus(row["status"]), source_id=row["source_id"],
        target_id=row["target_id"], params=json.loads(row["params"]), landmarks=_loads(row["landmarks"]),
        idempotency_key=row["idempotency_key"], request_hash=row["request_hash"],
        created_at=row["created_at"], started_at=row["started_at"], finished_at=row["finished_at"],
        attempts=row["attempts"], progress=_loads(row["progress"]), error=_loads(row["error"]),
        metrics=_loads(row["metrics"]), stop_requested=StopReason(stop) if stop else None,
        result_etags=_loads(row["result_etags"]), results_expired=bool(row["results_expired"]),
        owner=row["owner"], kind=row["kind"], frame_ids=_loads(row["frame_ids"]), frame_rate=row["frame_rate"],
    )
