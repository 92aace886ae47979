"""Sequences (animation reconstruction): one template deformed into every frame of an animation.

    result = solver.register_sequence(template, frames, params=solver.SequenceParams(), landmarks=None,
                                      progress=None)

tracking.py   frame 0 by the pair registration, then frame to frame from a velocity extrapolation
refine.py     the joint refinement over all frames (data + ARAP per frame, acceleration and velocity
              on the node trajectories), one sparse block-banded system per pass
trajectory.py the sequence-level energy terms and the frame-major stacking of the unknowns
"""
from .api import register_sequence
from .params import SequenceParams
from .result import FrameResult, SequenceProgress, SequenceResult

__all__ = ["FrameResult", "SequenceParams", "SequenceProgress", "SequenceResult", "register_sequence"]
