"""Sequences (animation reconstruction): one template deformed into every frame of an animation.

    result = solver.register_sequence(template, frames, params=solver.SequenceParams(), landmarks=None,
                                      progress=None)

api.py          register_sequence: the stages below in turn, with their timings
inputs.py       the frames, template and landmarks checked before any work
template.py     the template: the one given, frame 0, or an urshape (urshape.py)
prepared.py     the sequence in the template's solver units: each frame's target and landmarks
first_frame.py  frame 0 by the pair registration
tracker.py      frames 1 .. T-1, each from the frames before it (Tracker; the steps in tracking.py)
refine.py       the joint refinement over all frames (data + ARAP per frame, acceleration and velocity
                on the node trajectories), one sparse block-banded system per pass
assemble.py     the SequenceResult: each frame's final matches and energies, in the caller's units
progress.py     each stage's share of the progress fraction, and its SequenceProgress records
trajectory.py   the sequence-level energy terms and the frame-major stacking of the unknowns
"""
from .api import register_sequence
from .params import SequenceParams
from .result import FrameResult, SequenceProgress, SequenceResult

__all__ = ["FrameResult", "SequenceParams", "SequenceProgress", "SequenceResult", "register_sequence"]
