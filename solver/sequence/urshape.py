"""An urshape: one template built from the frames themselves, by hierarchical merging and alignment.

The seeds' factorization: the frames are merged pairwise, level by level. At each level, shape b (the
right one of a pair) is registered into shape a's pose (solver.register, the pair registration), and the
deformed points of b that lie farther than MERGE_SPACINGS sample spacings from a are added to a: they fill
a's holes (a cropped or occluded part seen in another frame) without doubling the density where both saw
the surface. The left shape is kept as it is, so the result stays in frame 0's pose and contains frame 0's
points unchanged, followed by the points each other frame contributed. The urshape is a point cloud; the
sequence is then registered with it as the template (tracking and the global optimization).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import Surface
from ..registration import register
from ..target import thin

MERGE_SPACINGS = 2.0
"""A deformed point joins the merged shape when no point of it lies within this many spacings."""


@dataclass
class _Piece:
    surface: Surface
    origin: np.ndarray      # (P, 2): frame index, vertex index in that frame


def _spacing(points: np.ndarray) -> float:
    sample = points[thin(len(points), 2000)]
    d, _ = cKDTree(points).query(sample, k=2)
    return float(np.median(d[:, 1]))


def build_urshape(surfaces: list[Surface], registration_params, max_points: int | None = None, progress=None):
    """(points (P, 3), origin (P, 2) [frame, vertex]) of the urshape of `surfaces` (in frame 0's pose).

    progress : callable(merges done, merges in all, solver.Progress of the pair registration under way), after
               each step of the len(surfaces) - 1 pair registrations; an exception it raises stops the build
    """
    pieces = [_Piece(s, np.stack([np.full(len(s.vertices), i), np.arange(len(s.vertices))], axis=1))
              for i, s in enumerate(surfaces)]
    limit = max_points or 2 * max(len(s.vertices) for s in surfaces)
    merges, done = len(surfaces) - 1, 0
    while len(pieces) > 1:
        merged = []
        for k in range(0, len(pieces) - 1, 2):
            a, b = pieces[k], pieces[k + 1]
            step = None if progress is None else (lambda p, done=done: progress(done, merges, p))
            moved = register(b.surface, a.surface, registration_params, progress=step).vertices
            done += 1
            dist, _ = cKDTree(a.surface.vertices).query(moved, k=1)
            new = dist > MERGE_SPACINGS * _spacing(a.surface.vertices)
            room = max(limit - len(a.surface.vertices), 0)
            add = np.flatnonzero(new)[thin(int(new.sum()), room)] if room else np.zeros(0, dtype=np.int64)
            faces = a.surface.faces if len(add) == 0 else None
            merged.append(_Piece(Surface(np.vstack([a.surface.vertices, moved[add]]), faces),
                                 np.vstack([a.origin, b.origin[add]])))
        if len(pieces) % 2:
            merged.append(pieces[-1])
        pieces = merged
    return pieces[0].surface, pieces[0].origin
