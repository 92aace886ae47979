"""Where things live under the data directory. Every path is built from ids the service made.

    DATA_DIR/jobs.sqlite3                 the store
    DATA_DIR/geometries/<id>.npz          validated vertices (V, 3) and faces (F, 3) of an upload
    DATA_DIR/jobs/<id>/result.glb|json    a finished job's results (a sequence job's also fused_template.glb
                                          and template_mesh.glb, when it has them)
    DATA_DIR/tmp/                         uploads being received, files being written
"""
from __future__ import annotations

import re
import uuid
from dataclasses import dataclass
from pathlib import Path

ID_PATTERN = r"^[0-9a-f]{32}$"
_ID_RE = re.compile(ID_PATTERN)

RESULT_FILES = {"glb": "result.glb", "json": "result.json", "fused_template": "fused_template.glb",
                "template_mesh": "template_mesh.glb"}
"""A finished job's result files by kind; every job has "glb" and "json", a sequence job "fused_template" when
its template was fused (solver.SequenceResult.fused_template) and "template_mesh" when its point-cloud template was
meshed (solver.SequenceResult.template_mesh_vertices / _faces)."""


def new_id() -> str:
    return uuid.uuid4().hex


def is_id(text: str) -> bool:
    return bool(_ID_RE.match(text))


@dataclass(frozen=True)
class DataLayout:
    root: Path

    @property
    def db_path(self) -> Path:
        return self.root / "jobs.sqlite3"

    @property
    def geometry_dir(self) -> Path:
        return self.root / "geometries"

    @property
    def jobs_dir(self) -> Path:
        return self.root / "jobs"

    @property
    def tmp_dir(self) -> Path:
        return self.root / "tmp"

    def create(self) -> None:
        for d in (self.root, self.geometry_dir, self.jobs_dir, self.tmp_dir):
            d.mkdir(parents=True, exist_ok=True)

    def geometry_path(self, geometry_id: str) -> Path:
        return self.geometry_dir / f"{_checked(geometry_id)}.npz"

    def job_dir(self, job_id: str) -> Path:
        return self.jobs_dir / _checked(job_id)

    def result_path(self, job_id: str, kind: str) -> Path:
        return self.job_dir(job_id) / RESULT_FILES[kind]


def _checked(ident: str) -> str:
    if not is_id(ident):
        raise ValueError(f"not a service id: {ident!r}")
    return ident
