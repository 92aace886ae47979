"""Colors in a sequence: the photometric term (solver.photometric) runs in the frame fits and the refinement when
the template and every frame carry colors, and the result reports it.

With colors on some inputs only, the term is off everywhere, frame 0's pair registration included (a sequence
is fit with one energy); without any colors nothing changes. An urshape built from colored frames takes each point's
color from the frame it came from (template.with_origin_colors). Within the fits the pair registration's rules hold:
registration.color_weight (0 turns the term off), color_mode, color_kernel_scale, color_match_scale, the gain and
offset between the template's and each frame's colors estimated from that frame's matches (color_normalize), and
the term only in stages whose stiffness is at most color_max_stiffness: with the defaults the tracking's second
stage (the frame stiffness) and the refinement, not its first (10x stiffer).
"""
from __future__ import annotations

from ..geometry import Surface
from .params import SequenceParams


def all_colored(template: Surface, surfaces: list[Surface]) -> bool:
    """Whether the template and every frame carry colors."""
    return template.colors is not None and all(s.colors is not None for s in surfaces)


def with_sequence_colors(params: SequenceParams, template: Surface, surfaces: list[Surface]) -> SequenceParams:
    """params, with registration.color_weight 0 unless the template and every frame carry colors (the same object
    when it would not change)."""
    reg = params.registration
    if all_colored(template, surfaces) or reg.color_weight == 0:
        return params
    return params.model_copy(update={"registration": reg.model_copy(update={"color_weight": 0.0})})


def color_report(terms: list[list], tracked_terms: list[list], refined: bool) -> dict:
    """The sequence's color report from each frame's final terms (the refinement's, or the tracking's when it did
    not run: refined False) and the tracking's last terms (the data term first in both; its `color` attribute is
    solver.sequence.tracking.frame_terms'): used (whether any fit ran the photometric term), refine (whether the
    refinement's last pass did), and per frame of the final terms the photometric pairs kept (0 without) and the
    gain and offset applied to the template's colors (None without)."""
    final = [getattr(frame[0], "color", None) if frame else None for frame in terms]
    tracked = [getattr(frame[0], "color", None) if frame else None for frame in tracked_terms]
    used = any(c is not None for c in final + tracked)
    if not used:
        return {"used": False}
    return {"used": True, "refine": bool(refined and any(c is not None for c in final)),
            "pairs": [0 if c is None else int(c["pairs"]) for c in final],
            "gain": [None if c is None else c["gain"] for c in final],
            "offset": [None if c is None else c["offset"] for c in final]}
