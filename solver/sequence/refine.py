"""Global refinement: all frames solved jointly, with smooth node trajectories.

    E = Σ_t [E_data,t + λ E_arap,t (+ landmarks)] + α Σ_t ‖x(t+1) - 2x(t) + x(t-1)‖² / M
        + β Σ_t ‖x(t+1) - x(t)‖² / M

(ARAP against the template only: tracking's ARAP against the previous pose is not part of it; robust by
default, its edges reweighted at the start of every pass: robust_edge_weights.)

Each pass re-matches every frame at the current deformation (correspondences then stay fixed),
assembles the normal equations of all frames, block-diagonal per frame plus the trajectory terms'
block-banded coupling (frame-major unknowns: bandwidth two frames), and takes one Levenberg-Marquardt
step on the whole system (solver: see joint.py; a sparse Cholesky of the whole, or CG preconditioned
by the per-frame blocks; the blocks are preconditioned first with the tracking's last Cholesky factor,
shared by all frames, and factored afresh only when CG on it does not converge, those factors then
carried to the next pass on the same terms). The per-frame matching and normal equations run on a few
threads (parallel.py).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..deformation import DOF
from ..energies.arap import arap_edge_mismatch
from ..gauss_newton import LMState
from ..pipeline import ROBUST_ARAP_MAX_STIFFNESS
from ..robust import arap_edge_weights
from .joint import JointPreconditioner, joint_lm_step
from .parallel import map_frames
from .tracking import DEFORMATIONS_KEPT, frame_terms
from .trajectory import FramesTerm, SequenceTransforms


@dataclass(frozen=True)
class Refinement:
    """The joint refinement's outcome: every frame's transforms, the energy after each pass, its timings and
    counts (refine_*: seconds per phase, CG iterations, passes, block factorizations), and each frame's terms of the
    last pass (the data term first)."""

    transforms: SequenceTransforms
    history: list[float]
    timings: dict[str, float]
    terms: list[list]


def refine(seq: SequenceTransforms, samples, src, targets, graph, params, landmarks_per_frame, report=None,
           shared=None) -> Refinement:
    """`params.refine_iterations` joint passes from `seq` (report: callable(pass index, energy) after each; shared:
    a factor to precondition every frame block with first, see joint.JointPreconditioner)."""
    trajectory = seq.trajectory_term(params.acceleration_weight, params.velocity_weight, graph.spacing)
    state = LMState()
    preconditioner = JointPreconditioner(DOF * seq.num_nodes, shared)
    history: list[float] = []
    per_frame: list[list] = []
    timings = {"refine_match": 0.0}
    # each pass deforms the sample at every frame's transforms (matching, normal equations) and at its candidate
    # (the energy, then the next pass's matching): two per frame kept while refining
    samples.keep_deformations(2 * seq.num_frames)
    try:
        for it in range(params.refine_iterations):
            t0 = time.perf_counter()
            # template ARAP only: the pose ARAP of tracking is left out here (measured, with it in the refinement:
            # noisy crane 0.298 -> 0.310 %, noisy gallop 1.180 -> 1.185, noisy cow 1.700 -> 1.711; elastic cow
            # clean 0.409 -> 0.385)
            per_frame = map_frames(lambda f, tgt, lm: frame_terms(f, samples, src, tgt, graph, params, lm,
                                                                  edge_weights=robust_edge_weights(f, graph, params),
                                                                  color=params.refine_color),
                                   seq.frames, targets, landmarks_per_frame)
            timings["refine_match"] += time.perf_counter() - t0
            start = seq
            seq, before, energy = joint_lm_step([FramesTerm(per_frame), trajectory], seq, state,
                                                DOF * seq.num_nodes, params.refine_solver, preconditioner)
            history.append(energy)
            if report is not None:
                report(it, energy)
            if levelled_off(start, seq, before, energy, params):
                break
    finally:
        samples.keep_deformations(DEFORMATIONS_KEPT)
    for key, value in state.timings.items():
        timings["refine_" + key] = value
    timings["refine_passes"] = len(history)
    timings["refine_block_factorizations"] = preconditioner.counts["refactors"]
    return Refinement(seq, history, timings, per_frame)


def robust_edge_weights(transforms, graph, params) -> np.ndarray | None:
    """A frame's template-ARAP edge weights for one refinement pass (None: least squares): with
    params.refine_robust_arap and registration.arap_robust_strain set, and a frame stiffness of at most
    pipeline.ROBUST_ARAP_MAX_STIFFNESS (as the pair registration's soft stages), the pair registration's robust ARAP
    (solver.robust.arap_edge_weights: Cauchy IRLS on the edge mismatches at the pass's start, σ = strain x node
    spacing, mean 1), so a bend concentrates at the few edges of a joint instead of spreading (and sliding the
    surface) over all edges near it."""
    strain = params.registration.arap_robust_strain
    if not params.refine_robust_arap or strain is None:
        return None
    if params.frame_stiffness() > ROBUST_ARAP_MAX_STIFFNESS * (1 + 1e-9):     # as the pairs: soft stages only
        return None
    return arap_edge_weights(arap_edge_mismatch(graph.edges, transforms), strain, graph.spacing)


def levelled_off(start: SequenceTransforms, end: SequenceTransforms, before: float, after: float, params,
                 matrix_scale: float | None = None) -> bool:
    """A pass ends the refinement when its step lowered the energy by less than params.refine_tolerance
    (relative), or moved no node by more than registration.motion_tolerance (the pair registration's tests), or
    moved the nodes of all frames by at most params.refine_rms_motion in root-mean-square (a few poorly constrained
    nodes, e.g. where a frame is cropped, keep the largest motion above motion_tolerance). Pooled over all frames,
    like the relative energy test: a long sequence with one frame still moving can stop (the per-frame maximum
    instead kept the cropped crane at 2 passes, 5.2 -> 4.8 frames/s, errors the same to 0.001 %). matrix_scale h:
    affine nodes, whose motion also counts their matrices' change times h (a point h from its node)."""
    if params.refine_tolerance <= 0:
        return False
    moved = np.concatenate([b.translations - a.translations for a, b in zip(start.frames, end.frames)])
    if matrix_scale is not None:
        turned = np.concatenate([(b.matrices - a.matrices).reshape(-1, 9) for a, b in zip(start.frames, end.frames)])
        moved = np.concatenate([moved, matrix_scale * turned], axis=1)
    motion = float(np.abs(moved).max(initial=0.0))
    rms = float(np.sqrt(np.einsum("mi,mi->", moved, moved) / max(len(moved), 1)))
    return (motion <= params.registration.motion_tolerance
            or (params.refine_rms_motion is not None and rms <= params.refine_rms_motion)
            or before - after <= params.refine_tolerance * max(before, 1e-300))
