"""Markers by module, so a subset can be run or left out (`-m "not slow"`, `-m browser`); the plain
`python -m pytest -q` runs everything.

    browser  drives Debian's chromium (tests/service/test_browser.py)
    dask     runs jobs on a local Dask cluster (tests/service/test_dask.py)
    slow     a module whose tests take seconds each (full registrations, sequences, crash drills)
"""
from __future__ import annotations

from pathlib import Path

import pytest

MODULE_MARKERS = {
    "test_browser.py": ("browser", "slow"),
    "test_dask.py": ("dask", "slow"),
}
SLOW_MODULES = {
    "test_sequence.py", "test_fused_template.py", "test_sequence_speed.py", "test_sequence_threads.py",
    "test_sequence_jobs.py", "test_crash_drill.py", "test_schemathesis.py", "test_registration.py", "test_models.py",
    "test_geodesic_match.py", "test_faults.py", "test_storage_faults.py",
}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        name = Path(str(item.fspath)).name
        markers = set(MODULE_MARKERS.get(name, ()))
        if name in SLOW_MODULES:
            markers.add("slow")
        for marker in sorted(markers):
            item.add_marker(getattr(pytest.mark, marker))
