"""Progress reporting: each phase's share of a solve's overall fraction, and callbacks mapped onto a share."""
from __future__ import annotations

from dataclasses import replace

from .result import Progress

RIGID_DONE = 0.05
"""A pass's fraction once the rigid pre-alignment is done; the deformation levels follow."""
DEFORM_SPAN = 0.9
"""The deformation levels' share of a pass, after RIGID_DONE (evenly per level)."""
DEFORM_END = 0.95
"""A pass's deformation reports at most this; the finalize step reports 1."""
LOCAL_END = 0.7
"""With global matching, the first (local) solve's pass maps onto [0, LOCAL_END] of the whole."""
GLOBAL_END = 0.99
"""... and the global pass onto [LOCAL_END, GLOBAL_END]."""
STRETCH_START = 0.8
"""With the stretch refinement (RegistrationParams.stretch_refinement), the passes before it map onto
[0, STRETCH_START] of the whole and the refinement onto [STRETCH_START, GLOBAL_END]."""
GUIDED_END = 0.85
"""Within the global pass, the guided solve maps onto [0, GUIDED_END] when a polish follows it."""


def report(progress, record: Progress) -> None:
    if progress is not None:
        progress(record)


def scaled(progress, low: float, high: float, phase: str | None = None):
    """A progress callback mapping a pass's fraction in [0, 1] onto [low, high] of the whole solve; with `phase`,
    its "deform" steps are marked as that solve's ("guided", "polish": Progress.phase)."""
    if progress is None:
        return None

    def mapped(record: Progress) -> None:
        tag = {"phase": phase} if phase is not None and record.stage == "deform" else {}
        progress(replace(record, fraction=low + (high - low) * record.fraction, **tag))
    return mapped


def pair_passes(progress, global_matching: bool):
    """Progress callbacks for a pair solve's local pass and its global pass (None without global matching)."""
    if not global_matching:
        return scaled(progress, 0.0, 1.0), None
    return scaled(progress, 0.0, LOCAL_END), scaled(progress, LOCAL_END, GLOBAL_END)
