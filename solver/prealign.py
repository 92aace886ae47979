"""Rigid pre-alignment: a few rigid ICP steps, each solved in closed form (Horn 1987).

Two starts are tried, the source as given and the source moved onto the target's
centroid, and the one whose trimmed match distance ends lower is kept. With landmarks,
Horn's solution on the landmark pairs is the start and the landmarks stay in every fit.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .rigid import horn_rigid
from .spatial import query_workers
from .target import PreparedTarget, thin

RIGID_SAMPLE = 5000
"""Source points used by rigid ICP (a fixed subsample)."""
RIGID_TARGET_SAMPLE = 20000
"""Target points rigid ICP matches against: far-away queries into a big KD-tree are slow, and a
rigid fit needs no more."""
TRIM_QUANTILE = 0.8
"""Each rigid step fits the closest 80% of the matches (a trimmed ICP)."""
RIGID_TOLERANCE = 1e-7
"""Stop when the step moves points by less than this (fraction of the diagonal)."""


def rigid_icp(points: np.ndarray, target: PreparedTarget, iterations: int,
              landmarks: tuple[np.ndarray, np.ndarray] | None = None, landmark_weight: float = 10.0):
    """Rigid transform (R (3, 3), t (3,)) taking points (N, 3) onto the target, and the steps taken."""
    sample = points[thin(len(points), RIGID_SAMPLE)]
    usable = target.points[target.usable_index]
    target_points = usable[thin(len(usable), RIGID_TARGET_SAMPLE)]
    target_tree = cKDTree(target_points)
    if landmarks is not None and len(landmarks[0]) >= 3:
        lm_src, lm_tgt = points[landmarks[0]], landmarks[1]
        starts = [horn_rigid(lm_src, lm_tgt)]
    else:
        lm_src = lm_tgt = None
        tgt_centroid = usable.mean(axis=0)
        starts = [(np.eye(3), np.zeros(3)), (np.eye(3), tgt_centroid - sample.mean(axis=0))]
    best = None
    for rot, trans in starts:
        rot, trans, steps, score = _icp_from(sample, target_points, target_tree, rot, trans, iterations, lm_src,
                                             lm_tgt, landmark_weight)
        if best is None or score < best[3]:
            best = (rot, trans, steps, score)
    return best[0], best[1], best[2]


def _icp_from(sample, target_points, target_tree, rot, trans, iterations, lm_src, lm_tgt, landmark_weight):
    steps = 0
    for steps in range(1, iterations + 1):  # noqa: B007 (the steps taken are read after the loop)
        moved = sample @ rot.T + trans
        dist, j = target_tree.query(moved, k=1, workers=query_workers(len(moved)))
        matched = target_points[j]
        keep = dist <= np.quantile(dist, TRIM_QUANTILE)
        p, q = sample[keep], matched[keep]
        w = np.ones(len(p))
        if lm_src is not None:
            p = np.vstack([p, lm_src])
            q = np.vstack([q, lm_tgt])
            w = np.concatenate([w, np.full(len(lm_src), landmark_weight * len(w) / max(len(lm_src), 1))])
        new_rot, new_trans = horn_rigid(p, q, w)
        change = np.abs(sample @ (new_rot - rot).T + (new_trans - trans)).max()
        rot, trans = new_rot, new_trans
        if change < RIGID_TOLERANCE:
            break
    moved = sample @ rot.T + trans
    dist, _ = target_tree.query(moved, k=1, workers=query_workers(len(moved)))
    score = float(np.mean(np.sort(dist)[: max(1, int(TRIM_QUANTILE * len(dist)))]))
    return rot, trans, steps, score
