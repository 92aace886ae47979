"""Which way round the target is: rigid hypotheses from local-descriptor matches, and a consensus that ranks them.

A rigid fit's trimmed distance cannot tell a posed body from the same body turned 180° about its vertical axis:
the two overlap about equally well (FAUST pose 8: the turned fit scores as low as, or lower than, the true one).
Local shape can: the nose lands on the back of the head, the toes on the heels. So:

1. both shapes are voxel-sampled at one voxel size (SAMPLE_POINTS on the source) and described by
   solver.descriptors.local_descriptors; each source sample is matched to the target sample with the nearest
   descriptor;
2. RANSAC (Fischler and Bolles 1981) over RANSAC_TRIPLES triples of matches whose three edge lengths agree
   (EDGE_TOLERANCE) and are long enough for a stable rotation (MIN_EDGE): each triple's rigid fit (Kabsch) is
   ranked by its consensus on a subset, and the best HYPOTHESES distinct ones (ROTATION_SEPARATION apart) are
   returned;
3. consensus(R, t): the share of the source samples whose descriptor match lies within CONSENSUS_DISTANCE of where
   the rigid motion puts them. Most matches are wrong under any motion (articulation moves the limbs, descriptors
   are ambiguous), but the true orientation gathers about twice as many as the turned one (FAUST pose 8:
   0.11-0.16 against 0.05-0.07).

Everything is in solver units (the source's diagonal is 1) and deterministic (a fixed seed).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .descriptors import local_descriptors, voxel_sample, voxel_size_for

SAMPLE_POINTS = 2000
"""Source samples the descriptors are computed on (the target gets the same voxel size)."""
CONSENSUS_DISTANCE = 0.05
"""A descriptor match agrees with a rigid motion when it lies this close (solver units) to the moved sample."""
RANSAC_TRIPLES = 4000
EDGE_TOLERANCE = 0.1
"""A triple is used when its source and target edge lengths differ by at most this fraction."""
MIN_EDGE = 0.1
"""... and all three source edges are at least this long (solver units)."""
SCREEN_MATCHES = 400
"""The triples' fits are ranked by their consensus on this many matches (a fixed subset)."""
HYPOTHESES = 3
ROTATION_SEPARATION = 30.0
"""Hypotheses returned are at least this many degrees apart."""
SEED = 1


@dataclass(frozen=True)
class OrientationCues:
    """Source samples (S, 3) and, for each, the target sample with the nearest descriptor (S, 3)."""

    source: np.ndarray
    matched: np.ndarray

    def consensus(self, rot: np.ndarray, trans: np.ndarray) -> float:
        """The share of source samples whose match lies within CONSENSUS_DISTANCE of where x -> rot x + trans puts
        them."""
        moved = self.source @ rot.T + trans
        return float(np.mean(np.linalg.norm(moved - self.matched, axis=1) < CONSENSUS_DISTANCE))


def orientation_cues(src_points: np.ndarray, tgt_points: np.ndarray) -> OrientationCues:
    """Voxel samples of both shapes (points (N, 3) / (M, 3)) and their descriptor matches."""
    size = voxel_size_for(src_points, SAMPLE_POINTS)
    si, ti = voxel_sample(src_points, size), voxel_sample(tgt_points, size)
    source, target = src_points[si], tgt_points[ti]
    src_desc, tgt_desc = local_descriptors(source), local_descriptors(target)
    _, matches = cKDTree(tgt_desc).query(src_desc, k=1)
    return OrientationCues(source, target[matches])


def ransac_hypotheses(cues: OrientationCues) -> list[tuple[np.ndarray, np.ndarray]]:
    """Up to HYPOTHESES rigid motions (R (3, 3), t (3,)) with the highest screened consensus, best first."""
    rng = np.random.default_rng(SEED)
    p, q = cues.source, cues.matched
    if len(p) < 3:
        return []
    triples = rng.integers(0, len(p), size=(RANSAC_TRIPLES, 3))
    pa, qa = p[triples], q[triples]                                        # (B, 3, 3): triple, corner, xyz
    edges_p = np.linalg.norm(pa - np.roll(pa, 1, axis=1), axis=2)          # (B, 3)
    edges_q = np.linalg.norm(qa - np.roll(qa, 1, axis=1), axis=2)
    usable = np.all((edges_p >= MIN_EDGE) & (np.abs(edges_q - edges_p) <= EDGE_TOLERANCE * edges_p), axis=1)
    if not usable.any():
        return []
    rot, trans = kabsch(pa[usable], qa[usable])
    screen = np.sort(rng.choice(len(p), size=min(SCREEN_MATCHES, len(p)), replace=False))
    moved = np.einsum("bij,sj->bsi", rot, p[screen]) + trans[:, None, :]   # (B', S', 3)
    support = np.mean(np.linalg.norm(moved - q[screen][None], axis=2) < CONSENSUS_DISTANCE, axis=1)
    chosen: list[int] = []
    for b in np.argsort(-support, kind="stable"):
        if len(chosen) == HYPOTHESES:
            break
        if all(rotation_angle(rot[b], rot[c]) >= ROTATION_SEPARATION for c in chosen):
            chosen.append(int(b))
    return [(rot[b], trans[b]) for b in chosen]


def kabsch(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per batch b, the rotation R (B, 3, 3) and translation t (B, 3) minimizing Σ_i |R p_bi + t - q_bi|² for
    paired points p, q (B, K, 3) (Kabsch 1976; a reflection is turned into the nearest rotation)."""
    p_bar, q_bar = p.mean(axis=1), q.mean(axis=1)
    cov = np.einsum("bki,bkj->bij", p - p_bar[:, None], q - q_bar[:, None])   # Σ (p - p̄)(q - q̄)ᵀ
    u, _, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", vt.transpose(0, 2, 1), u.transpose(0, 2, 1))))
    sign[sign == 0] = 1.0
    d = np.ones((len(p), 3))
    d[:, 2] = sign
    rot = np.einsum("bji,bj,bkj->bik", vt, d, u)                           # V diag(1, 1, sign) Uᵀ
    return rot, q_bar - np.einsum("bij,bj->bi", rot, p_bar)


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    """The angle in degrees of the rotation between rotations a and b (3, 3)."""
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0))))
