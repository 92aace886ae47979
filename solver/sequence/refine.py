"""Global refinement: all frames solved jointly, with smooth node trajectories.

    E = Σ_t [E_data,t + (1 - s) λ E_arap,t + s λ E_pose,t (+ landmarks)] + α Σ_t ‖x(t+1) - 2x(t) + x(t-1)‖² / M
        + β Σ_t ‖x(t+1) - x(t)‖² / M

(E_pose,t: ARAP of frame t against frame t-1's pose at the start of the pass, held fixed during the pass,
s = pose_stiffness_share; frame 0 has the template ARAP only.)

Each pass re-matches every frame at the current deformation (correspondences then stay fixed),
assembles the normal equations of all frames, block-diagonal per frame plus the trajectory terms'
block-banded coupling (frame-major unknowns: bandwidth two frames), and takes one Levenberg-Marquardt
step on the whole system (solver: see joint.py; a sparse Cholesky of the whole, or CG preconditioned
by the per-frame blocks; the blocks are preconditioned first with the tracking's last Cholesky factor,
shared by all frames, and factored afresh only when CG on it does not converge).
"""
from __future__ import annotations

import time

from ..deformation import DOF
from ..gauss_newton import LMState
from .joint import joint_lm_step
from .tracking import frame_terms
from .trajectory import FramesTerm, SequenceTransforms, TrajectoryTerm


def refine(seq: SequenceTransforms, samples, src, targets, graph, params, landmarks_per_frame, report=None,
           shared=None):
    """`params.refine_iterations` joint passes (shared: a factor to precondition every frame block with, see
    joint.solve_joint). Returns the transforms, energy history, timings, the trajectory
    term and the last pass's per-frame terms."""
    trajectory = TrajectoryTerm(seq.num_frames, seq.num_nodes, params.acceleration_weight, params.velocity_weight)
    state = LMState()
    history: list[float] = []
    per_frame: list[list] = []
    timings = {"refine_match": 0.0}
    for it in range(params.refine_iterations):
        t0 = time.perf_counter()
        # the pose ARAP of frame t holds frame t-1 at this pass's start fixed (frame 0: the template only)
        references = [None] + seq.frames[:-1]
        per_frame = [frame_terms(f, samples, src, tgt, graph, params, lm, reference=ref)
                     for f, tgt, lm, ref in zip(seq.frames, targets, landmarks_per_frame, references)]
        timings["refine_match"] += time.perf_counter() - t0
        seq, _, energy = joint_lm_step([FramesTerm(per_frame), trajectory], seq, state, DOF * seq.num_nodes,
                                       params.refine_solver, shared)
        history.append(energy)
        if report is not None:
            report(it, energy)
    for key, value in state.timings.items():
        timings["refine_" + key] = value
    return seq, history, timings, trajectory, per_frame
