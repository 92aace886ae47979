"""An urshape: one template built from the frames themselves: grown through the tracking (grow_urshape, the
default, see there), or by the seeds' hierarchical merging and alignment (build_urshape, below).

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

from ..geometry import Surface
from ..registration import register
from ..spatial import KDTree
from ..target import point_cloud_inliers, thin

MERGE_SPACINGS = 2.0
"""A deformed point joins the merged shape when no point of it lies within this many spacings."""


@dataclass
class _Piece:
    surface: Surface
    origin: np.ndarray      # (P, 2): frame index, vertex index in that frame


def _spacing(points: np.ndarray) -> float:
    sample = points[thin(len(points), 2000)]
    d, _ = KDTree(points).query(sample, k=2)
    return float(np.median(d[:, 1]))


def build_urshape(surfaces: list[Surface], registration_params, max_points: int | None = None, progress=None):
    """(points (P, 3), origin (P, 2) [frame, vertex]) of the urshape of `surfaces` (in frame 0's pose).

    progress : callable(merges done, merges in all, solver.Progress of the pair registration under way), after
               each step of the len(surfaces) - 1 pair registrations; an exception it raises stops the build
    A point-cloud piece's outliers (solver.target.point_cloud_inliers) are not added.
    """
    pieces = [_Piece(s, np.stack([np.full(len(s.vertices), i), np.arange(len(s.vertices))], axis=1))
              for i, s in enumerate(surfaces)]
    limit = max_points or 2 * max(len(s.vertices) for s in surfaces)
    merges, done = len(surfaces) - 1, 0
    # each input point's outlier flag, looked up through a piece's origin (a merged piece has no faces even when
    # every frame is a mesh, so the test is on the frames as given)
    inlier = np.concatenate([point_cloud_inliers(s, registration_params.normal_neighbors) for s in surfaces])
    offsets = np.concatenate([[0], np.cumsum([len(s.vertices) for s in surfaces])[:-1]])
    while len(pieces) > 1:
        merged = []
        for k in range(0, len(pieces) - 1, 2):
            a, b = pieces[k], pieces[k + 1]
            step = None if progress is None else (lambda p, done=done: progress(done, merges, p))
            moved = register(b.surface, a.surface, registration_params, progress=step).vertices
            done += 1
            dist, _ = KDTree(a.surface.vertices).query(moved, k=1)
            new = dist > MERGE_SPACINGS * _spacing(a.surface.vertices)
            new &= inlier[offsets[b.origin[:, 0]] + b.origin[:, 1]]                      # not b's outliers
            room = max(limit - len(a.surface.vertices), 0)
            add = np.flatnonzero(new)[thin(int(new.sum()), room)] if room else np.zeros(0, dtype=np.int64)
            faces = a.surface.faces if len(add) == 0 else None
            merged.append(_Piece(Surface(np.vstack([a.surface.vertices, moved[add]]), faces),
                                 np.vstack([a.origin, b.origin[add]])))
        if len(pieces) % 2:
            merged.append(pieces[-1])
        pieces = merged
    return pieces[0].surface, pieces[0].origin


# --- grown by tracking ---------------------------------------------------------------------------------------
GROW_ROUNDS = 4
"""grow_urshape adds the parts one frame saw at most this many times (each costs one tracking run)."""
GROW_MIN_SHARE = 0.01
"""... and only from a frame with at least this share of its points (and GROW_MIN_POINTS) uncovered."""
GROW_MIN_POINTS = 10
ALIGN_NEIGHBORS = 12
"""Tracked template points whose rigid motion carries a frame's point back into the template's pose."""


def rigid_carry(queries: np.ndarray, start: np.ndarray, end: np.ndarray, k: int = ALIGN_NEIGHBORS) -> np.ndarray:
    """(Q, 3) queries (Q, 3) carried from one pose to another, each by the rigid motion (Horn's closed form, one
    per query) taking its k nearest `start` points (N, 3) to their positions `end` (N, 3) in the other pose."""
    if len(queries) == 0:
        return np.zeros((0, 3))
    k = int(min(k, len(start)))
    _, idx = KDTree(start).query(queries, k=k)
    idx = idx.reshape(len(queries), k)
    y, x = start[idx], end[idx]                                               # (Q, k, 3): from y to x
    cy, cx = y.mean(axis=1), x.mean(axis=1)
    h = np.einsum("qki,qkj->qij", y - cy[:, None], x - cx[:, None])           # Σ (y - ȳ)(x - x̄)ᵀ = U S Vᵀ
    u, _, vt = np.linalg.svd(h)
    v, ut = np.transpose(vt, (0, 2, 1)), np.transpose(u, (0, 2, 1))
    v[:, :, 2] *= np.where(np.linalg.det(v @ ut) < 0, -1.0, 1.0)[:, None]     # a rotation, not a reflection
    return np.einsum("qij,qj->qi", v @ ut, queries - cy) + cx                # R = V Uᵀ: R (y - ȳ) ≈ x - x̄


def grow_urshape(surfaces: list[Surface], registration_params, track, max_points: int | None = None,
                 progress=None):
    """(Surface in frame 0's pose, origin (P, 2) [frame, vertex]): frame 0 grown by the parts it lacks, each taken
    from the first frame that shows it, carried back through the tracking.

    track    : callable(template Surface) -> [(P, 3) the template deformed into frame t, for every frame t] (the
               template tracked through the frames; solver.sequence.api runs register_sequence without refinement)
    progress : callable(solver.Progress) after each step of the pair registrations; an exception it raises stops

    Each round tracks the template through the frames and looks for the first frame (not yet exhausted) with at
    least GROW_MIN_SHARE of its points (and GROW_MIN_POINTS) farther than MERGE_SPACINGS spacings (the larger of
    frame 0's and its own) from the template deformed into it: a part the template lacks. That frame is carried
    into the template's pose, each point by the rigid motion of its neighbourhood (rigid_carry: the ALIGN_NEIGHBORS
    nearest tracked template points, fit from frame t to the template), registered onto the template from there
    (solver.register, no rigid pre-alignment), and its far points that also lie farther than MERGE_SPACINGS from
    the template in the template's pose are added (the others were tracking error, not a missing part). A frame
    that adds too few is exhausted, and the search goes on in the same round; the next round tracks the grown
    template, so the part is tracked too and later frames add only what is still missing. At most GROW_ROUNDS
    rounds. A point-cloud frame's outliers (solver.target.point_cloud_inliers, the targets' own test) are neither
    counted nor added. Taking a part from the first frame that shows it keeps the carry short (measured with the
    rigid carry
    alone: frame 1's points within 0.09-0.44 % of their true place on the three benchmark sequences, the cow's
    frames 4-8's 15-30 %; with the registration, a bar's missing end bent by 0.16 rad 1.52 -> 1.31 %, and the
    urshape's error over its points on the benchmark's cow 1.77 -> 1.34 %; with the test in the template's pose
    and the frames' own spacing 1.50 %, coverage 0.51 -> 0.45 %, bench/SEQUENCES.md).
    """
    rest = np.asarray(surfaces[0].vertices, dtype=np.float64)
    spacing0 = _spacing(rest)
    limit = max_points or 2 * max(len(s.vertices) for s in surfaces)
    points, faces = rest, surfaces[0].faces
    origin = np.stack([np.zeros(len(rest), dtype=np.int64), np.arange(len(rest))], axis=1)
    merge_params = registration_params.model_copy(update={"rigid_prealign": False})    # carried: already close
    gaps = [MERGE_SPACINGS * max(spacing0, _spacing(np.asarray(s.vertices))) for s in surfaces]
    exhausted: set[int] = set()
    inliers: dict[int, np.ndarray] = {}
    for _ in range(GROW_ROUNDS):
        if len(points) >= limit:
            break
        deformed = track(Surface(points, faces))
        grown = False
        for t in range(1, len(surfaces)):
            if t in exhausted:
                continue
            frame_points = np.asarray(surfaces[t].vertices, dtype=np.float64)
            gap = gaps[t]
            need = max(GROW_MIN_POINTS, int(np.ceil(GROW_MIN_SHARE * len(frame_points))))
            dist, _ = KDTree(deformed[t]).query(frame_points, k=1)
            far = np.flatnonzero(dist > gap)
            if len(far) < need:
                continue
            if t not in inliers:                # a point cloud's outliers are no missing part
                inliers[t] = point_cloud_inliers(surfaces[t], registration_params.normal_neighbors)
            far = far[inliers[t][far]]
            if len(far) < need:
                continue
            # frame t into the template's pose: carried by the tracking, then registered onto the template (the
            # part follows the deformation of the frame's whole shape, not only the rigid motion of its border)
            carried = Surface(rigid_carry(frame_points, deformed[t], points), surfaces[t].faces)
            moved = register(carried, Surface(points, faces), merge_params, progress=progress).vertices[far]
            dist, _ = KDTree(points).query(moved, k=1)
            new = np.flatnonzero(dist > gap)
            new = new[thin(len(new), max(limit - len(points), 0))]
            exhausted.add(t)                    # its part is in now (or it had none): not looked at again
            if len(new) < need:
                continue
            points = np.vstack([points, moved[new]])
            origin = np.vstack([origin, np.stack([np.full(len(new), t), far[new]], axis=1)])
            faces = None
            grown = True
            break
        if not grown:
            break                                                       # every frame is covered
    return Surface(points, faces), origin
