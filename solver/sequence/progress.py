"""Sequence progress: each stage's share of a sequence solve's overall fraction, and the SequenceProgress records
and callbacks of its stages (solver.progress does the same for a pair solve).

    urshape       URSHAPE_FRACTION (its steps are not counted in the shares)
    first frame   [0, FIRST_END]                            the pair registration's own fraction, scaled
    tracking      (FIRST_END, FIRST_END + TRACK_SPAN]       evenly per frame 1 .. T-1
    refinement    (TRACK_END, TRACK_END + REFINE_SPAN]      evenly per pass of refine_iterations
    stretch       FUSE_FRACTION                             after each pass of the stretch refinement (when it runs)
    retrack       FUSE_FRACTION                             tracking a stretching shape again (when it runs)
    fuse          FUSE_FRACTION                             as the template fit starts (when it runs)
    finalize      FINALIZE_FRACTION
"""
from __future__ import annotations

from ..result import Progress
from .result import SequenceProgress

URSHAPE_FRACTION = 0.0
"""Building an urshape (its tracking runs, its pair registrations) reports this fraction throughout."""
FIRST_END = 0.1
"""Frame 0's pair registration maps its fraction in [0, 1] onto [0, FIRST_END]."""
TRACK_SPAN = 0.5
"""The tracked frames' share after FIRST_END: frame t of T reports FIRST_END + TRACK_SPAN t / (T - 1)."""
TRACK_END = 0.6
"""Where the refinement starts: FIRST_END + TRACK_SPAN."""
REFINE_SPAN = 0.35
"""The refinement passes' share after TRACK_END: pass k (1-based) of n reports TRACK_END + REFINE_SPAN k / n."""
FUSE_FRACTION = TRACK_END + REFINE_SPAN
"""The template fit (solver.sequence.fuse) reports this as it starts."""
FINALIZE_FRACTION = 1.0
"""The last record, once every frame's result is assembled."""


def first_frame_steps(progress, num_frames: int):
    """A callback(solver.Progress) for frame 0's pair registration: its steps as stage "first" (None without
    `progress`)."""
    if progress is None:
        return None

    def first(p: Progress) -> None:
        progress(SequenceProgress("first", 0, num_frames, p.iteration, p.energy, FIRST_END * p.fraction,
                                  pair_stage=p.stage_name))
    return first


def tracked(frame: int, num_frames: int, steps: int, energy: float) -> SequenceProgress:
    """The record of tracked frame `frame` (1 .. num_frames - 1), after its `steps` steps ending at `energy`."""
    return SequenceProgress("track", frame, num_frames, steps, energy,
                            FIRST_END + TRACK_SPAN * frame / max(num_frames - 1, 1))


def refine_passes(progress, num_frames: int, passes: int):
    """A callback(pass index, energy) for the refinement's `passes` passes, as stage "refine" (None without
    `progress`)."""
    if progress is None:
        return None

    def refined(index: int, energy: float) -> None:
        progress(SequenceProgress("refine", index, num_frames, index + 1, energy,
                                  TRACK_END + REFINE_SPAN * (index + 1) / passes, num_passes=passes))
    return refined


def stretch_passes(progress, num_frames: int, passes: int):
    """A callback(pass index, energy) for the stretch refinement's passes (at most `passes`), as stage "stretch"
    (None without `progress`)."""
    if progress is None:
        return None

    def stretched(index: int, energy: float) -> None:
        progress(SequenceProgress("stretch", index, num_frames, index + 1, energy, FUSE_FRACTION, num_passes=passes))
    return stretched


def as_retrack(progress):
    """A callback(SequenceProgress) for tracking a stretching shape again (its tracking, refinement and stretch
    records), as stage "retrack" with the inner stage's name (None without `progress`)."""
    if progress is None:
        return None

    def again(p: SequenceProgress) -> None:
        progress(SequenceProgress("retrack", p.frame, p.num_frames, p.iteration, p.energy, FUSE_FRACTION,
                                  pair_stage=p.stage_name))
    return again


def fusing(num_frames: int, energy: float) -> SequenceProgress:
    """The record as the template fit starts; `energy` the refinement's last (NaN without)."""
    return SequenceProgress("fuse", num_frames - 1, num_frames, 0, energy, FUSE_FRACTION)


def finalized(num_frames: int, energy: float) -> SequenceProgress:
    """The last record: every frame's result assembled; `energy` the refinement's last (NaN without)."""
    return SequenceProgress("finalize", num_frames - 1, num_frames, 0, energy, FINALIZE_FRACTION)


def urshape_steps(progress, num_frames: int):
    """A callback(solver.Progress) for a grown urshape's pair registrations, as stage "urshape" frame 0 (None
    without `progress`)."""
    if progress is None:
        return None

    def building(p: Progress) -> None:
        progress(SequenceProgress("urshape", 0, num_frames, p.iteration, p.energy, URSHAPE_FRACTION))
    return building


def urshape_merges(progress, num_frames: int):
    """A callback(merges done, merges in all, solver.Progress) for a hierarchical urshape's pair registrations, as
    stage "urshape" with frame = the merges done (None without `progress`)."""
    if progress is None:
        return None

    def merging(done: int, merges: int, p: Progress) -> None:
        progress(SequenceProgress("urshape", done, num_frames, p.iteration, p.energy, URSHAPE_FRACTION))
    return merging


def as_urshape(progress):
    """A callback(SequenceProgress) for a grown urshape's tracking runs: their records as stage "urshape", the frame
    they report kept (None without `progress`)."""
    if progress is None:
        return None

    def aligning(p: SequenceProgress) -> None:
        progress(SequenceProgress("urshape", p.frame, p.num_frames, p.iteration, p.energy, URSHAPE_FRACTION))
    return aligning
