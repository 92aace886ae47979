"""The sequence's template: the one given, frame 0 itself, or an urshape built from all frames (urshape.py)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..geometry import Surface, as_surface
from .params import SequenceParams
from .progress import urshape_merges, urshape_steps
from .urshape import build_urshape, grow_urshape


@dataclass(frozen=True)
class Template:
    """The template the frames are registered with (caller units).

    surface        : its Surface
    origin         : (N, 2) for an urshape, the frame and the vertex of that frame each point came from; else None
    holds_frame0   : it holds frame 0's own points (no template given: frame 0 or an urshape, or one grown from
                     frame 0), so its fit to frame 0 leaves no noise to measure (solver.sequence.noise): the
                     frames' noise is measured on frame 1's fit
    in_frame0_pose : an urshape, or a template grown from frame 0: already in frame 0's pose, so frame 0's rigid
                     pre-alignment is skipped onto a point cloud (first_frame.py; frame 0 itself as the template
                     keeps it)
    """

    surface: Surface
    origin: np.ndarray | None
    holds_frame0: bool
    in_frame0_pose: bool


def choose_template(template, surfaces: list[Surface], params: SequenceParams,
                    track: Callable[[Surface], list[np.ndarray]], progress=None,
                    grown_from_frame0: bool = False) -> Template:
    """The given `template` (grown_from_frame0: an urshape's template while growing, urshape.grow_urshape), else
    with params.urshape and more than one frame the urshape of `surfaces` (params.urshape_method), else frame 0.

    track    : callable(template Surface) -> the template's vertices (P, 3) deformed into every frame (caller units),
               for growing an urshape (register_sequence's tracking alone)
    progress : callable(SequenceProgress) for the urshape's steps (stage "urshape"); an exception it raises stops
    """
    if template is not None:
        return Template(as_surface(template, name="template"), None, holds_frame0=grown_from_frame0,
                        in_frame0_pose=grown_from_frame0)
    if params.urshape and len(surfaces) > 1:
        if params.urshape_method == "grown":
            surface, origin = grow_urshape(surfaces, params.registration, track,
                                           progress=urshape_steps(progress, len(surfaces)))
        else:
            surface, origin = build_urshape(surfaces, params.registration,
                                            progress=urshape_merges(progress, len(surfaces)))
        return Template(with_origin_colors(surface, origin, surfaces), origin, holds_frame0=True,
                        in_frame0_pose=True)
    return Template(surfaces[0], None, holds_frame0=True, in_frame0_pose=False)


def with_origin_colors(surface: Surface, origin: np.ndarray, surfaces: list[Surface]) -> Surface:
    """An urshape `surface` with each point's color in the frame it came from (origin (N, 2): frame, vertex), when
    every frame carries colors (so the photometric term can run, solver.sequence.color); else `surface` as it is."""
    if surface.colors is not None or any(s.colors is None for s in surfaces):
        return surface
    origin = np.asarray(origin, dtype=np.int64).reshape(-1, 2)
    colors = np.empty((len(origin), 3))
    for t in np.unique(origin[:, 0]):
        rows = origin[:, 0] == t
        colors[rows] = surfaces[t].colors[origin[rows, 1]]
    return Surface(surface.vertices, surface.faces, colors)
