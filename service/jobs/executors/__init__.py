"""Where jobs run, chosen by DEFORMREG_EXECUTOR: `local` (solver processes here) or `dask://HOST:PORT`.

    base.py          Executor, JobHandle, JobChannel, WorkerLost: what the runner talks to
    local.py         LocalExecutor: one single-process pool per slot; the channel is the SQLite store
    dask_cluster.py  DaskExecutor: a Dask distributed scheduler; progress and stops travel through Dask
"""
from __future__ import annotations

from ...files.layout import DataLayout
from ...settings import Settings
from ..store import JobStore
from .base import Executor, JobChannel, JobHandle, WorkerLost

__all__ = ["Executor", "JobChannel", "JobHandle", "WorkerLost", "make_executor"]


def make_executor(settings: Settings, store: JobStore, layout: DataLayout) -> Executor:
    address = settings.dask_scheduler_address
    if address is None:
        from .local import LocalExecutor

        return LocalExecutor(store, layout.db_path, settings.workers, settings.worker_memory_mb)
    try:
        from .dask_cluster import DaskExecutor
    except ImportError as exc:
        raise RuntimeError(f"DEFORMREG_EXECUTOR={settings.executor} needs Dask: pip install 'deformreg[dask]' "
                           f"(or -e '.[dask]' in a checkout); {exc}") from exc

    return DaskExecutor(store, address, connect_timeout_s=settings.dask_connect_timeout_s)
