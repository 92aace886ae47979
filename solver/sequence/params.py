"""Sequence parameters: the pair registration's parameters plus the tracking and trajectory fields.

Lengths are fractions of the template's bounding-box diagonal (the solver frame), as for pairs.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..params import RegistrationParams


class SequenceParams(BaseModel):
    """How to track a template through a sequence of frames and refine all frames jointly."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    registration: RegistrationParams = Field(
        default_factory=RegistrationParams,
        description="The pair registration used for the first frame (stiff-to-soft schedule, rigid pre-alignment), "
                    "and its matching, graph and robustness settings for every frame.")

    # --- tracking (frame t from frame t-1) ---------------------------------------
    extrapolate: bool = Field(
        True, description="Start frame t from frame t-1 extrapolated with its velocity (else from frame t-1 itself).")
    tracking_iterations: int = Field(
        4, ge=1, le=200, description="Gauss-Newton steps per stage of a frame fit after the first, at most.")
    tracking_stages: int = Field(
        2, ge=1, le=10,
        description="Stiffness stages of each frame fit after the first, a factor 10 apart, ending at the frame "
                    "stiffness (1: the frame stiffness only).")
    tracking_stiffness: float | None = Field(
        None, gt=0.0, le=1e8,
        description="ARAP weight of the frame fits and the refinement; None takes the registration's stiffness_end, "
                    "raised with the frames' measured noise (noise_stiffness). Measured: on the stretching cow 1.0 "
                    "doubles the error of 0.1; noisy point-cloud frames want it stiffer (bench/SEQUENCES.md, 0.1 -> "
                    "0.3 with 0.5 % noise: crane 0.288 -> 0.239 %, gallop 1.163 -> 1.066, cow 1.81 -> 1.82; 1.0: "
                    "crane 0.216 but gallop 2.35), clean frames softer (on clean meshes 0.3: crane 0.041 -> 0.060; "
                    "0.2: gallop 0.41 -> 0.53).")
    noise_stiffness: bool = Field(
        True,
        description="With tracking_stiffness None: raise the frame stiffness with the noise of the frames, measured "
                    "once on the first frame's converged fit (the robust σ of its point-to-plane offsets, "
                    "solver.sequence.noise): stiffness_end while σ is at most 0.0014 of the diagonal (clean "
                    "surfaces), rising linearly to 3x stiffness_end at 0.0036 (0.5 % noise per coordinate; "
                    "measured 0.1 -> 0.3: noisy crane 0.288 -> 0.239 %, noisy gallop 1.163 -> 1.066). When frame "
                    "0 is the template (none given, or an urshape) σ is measured on frame 1's fit instead and the "
                    "stiffness raised from frame 2 on (an urshape holding frame 1's points reads it low); not measured on frames with fewer than 3 points per graph "
                    "node, where the fit follows the noise. The result reports σ and the stiffness used (frame_noise, "
                    "frame_stiffness).")
    pose_stiffness_share: float = Field(
        0.5, ge=0.0, le=1.0,
        description="Share of the frame stiffness that tracking puts on ARAP against the previous frame's pose "
                    "instead of the template (solver.sequence.pose_arap; the refinement keeps the template ARAP): "
                    "0 regularizes against the template only; larger values let a stretch accumulate over the "
                    "frames. Measured (0 -> 0.5, bench/SEQUENCES.md): elastic cow 0.60 -> 0.41 % mean error, "
                    "noisy cow 2.02 -> 1.72, crane 0.041 -> 0.041, noisy crane 0.288 -> 0.298, gallop "
                    "0.68 -> 0.69, noisy gallop 1.18 -> 1.18. For a shape that stretches a lot (the cow's edges "
                    "up to 40 %) take 0.8: cow 0.375 -> 0.344, noisy 1.822 -> 1.500, cropped 0.808 -> 0.514; "
                    "not for one that moves fast and stretches little (edges 14 %): gallop 0.409 -> 0.838, "
                    "cropped 0.462 -> 1.001; the crane is the same.")
    tracking_rms_motion: float | None = Field(
        5e-4, ge=1e-5, le=1e-2,
        description="A stage of a frame fit also ends after a step whose root-mean-square node motion is at most "
                    "this (fraction of the diagonal, 1e-5 to 1e-2) and which lowered the energy by less than 1 % "
                    "(tracking.settled); None: only the registration's tests (energy change, largest node motion), "
                    "which noisy point clouds never pass. Measured (bench/SEQUENCES.md), None -> 5e-4: noisy crane "
                    "115 -> 97 Gauss-Newton steps over 15 frames, 0.295 -> 0.285 % mean error; gallop and cow "
                    "errors unchanged (the clean cow refits 2 more frames: 88 -> 103 steps); 1e-3 takes 86 steps on the noisy crane but a noisy bent bar from 0.63 to 0.68 %.")
    tracking_data_points: int = Field(
        3000, ge=100, le=10_000_000,
        description="Template points in the data term of each frame fit (a fixed subsample).")
    refine_data_points: int | None = Field(
        None, ge=100, le=10_000_000,
        description="Template points in the data term of the refinement; None takes tracking_data_points.")

    # --- trajectories ---------------------------------------------------------------
    acceleration_weight: float = Field(
        0.01, ge=0.0, le=1e8,
        description="Weight of Σ‖x(t+1) - 2x(t) + x(t-1)‖² on the node positions (per frame and per node, relative "
                    "to the per-frame data term, which is a mean over points).")
    velocity_weight: float = Field(
        0.0005, ge=0.0, le=1e8, description="Weight of the weak damping term Σ‖x(t+1) - x(t)‖² on the node positions.")
    causal_prior: bool = Field(
        True, description="While tracking frame t, also apply the acceleration and velocity terms towards the "
                          "already tracked frames t-1 and t-2 (the causal half of the trajectory energy). Measured "
                          "with the default weights: gallop 1.02 -> 0.68 % mean error, cow 0.66 -> 0.60 %, cow with "
                          "cropped frames 2.54 -> 1.77 % (tracking only).")

    # --- global refinement ------------------------------------------------------------
    refine_iterations: int = Field(
        10, ge=0, le=100,
        description="Passes of the global refinement, at most (see refine_tolerance): each re-matches every frame, "
                    "then takes one joint Gauss-Newton step over all frames; 0 keeps the tracking result. Measured "
                    "(bench/SEQUENCES.md) with the robust refinement, 5 -> 10: gallop 0.463 -> 0.409 % (10 passes; "
                    "the robust edge weights keep improving, the least-squares refinement stopped after 5 at "
                    "0.520), cropped gallop 0.514 -> 0.462, noisy gallop 1.178 -> 1.161, noisy cow "
                    "1.75 -> 1.77 (9 passes, 1.0 -> 0.9 frames/s); the clean cow stops after 5, the crane after 1-2.")
    refine_tolerance: float = Field(
        0.006, ge=0.0, le=1.0,
        description="The refinement stops before refine_iterations passes when a pass lowered the energy by less "
                    "than this fraction, or moved no node by more than registration.motion_tolerance, or moved the nodes by at "
                    "most refine_rms_motion in root-mean-square; 0 always "
                    "takes refine_iterations passes. Measured (bench/SEQUENCES.md): the clean crane stops after 1 "
                    "pass (its nodes move < motion_tolerance), the noisy crane after 2 (its second pass lowers the "
                    "energy by 0.50 %); the cow's second pass lowers it by 0.62 %, the gallop's by 1.6 %.")
    refine_rms_motion: float | None = Field(
        3e-4, ge=1e-5, le=1e-2,
        description="The refinement also stops after a pass whose root-mean-square node motion over all frames is at "
                    "most this (fraction of the diagonal, 1e-5 to 1e-2; not when refine_tolerance is 0); None: only "
                    "the energy and largest-motion tests. Measured (bench/SEQUENCES.md): the cropped crane's first "
                    "pass moves its nodes by 0.24e-3 RMS (largest 1.8e-3, near the cropped parts) and its second "
                    "lowers the energy by 0.02 %: 2 -> 1 passes, 0.050 % either way; the smallest RMS motion of a "
                    "pass the gallop and cow take is 0.42e-3.")
    refine_robust_arap: bool = Field(
        True,
        description="The refinement's ARAP is robust: at the start of every pass each frame's graph edges are "
                    "reweighted by the Cauchy kernel of their mismatch at registration.arap_robust_strain (as the "
                    "pair registration's soft stages: least squares when that is null or the frame stiffness is "
                    "above 1). Tracking stays least squares (robust in the tracking fits' soft stage as well, "
                    "measured: gallop 0.58 -> 0.95 % tracked). Measured "
                    "(bench/SEQUENCES.md, least squares -> robust, 10 passes at most): gallop 0.520 -> 0.409 % "
                    "mean error (worst frame 0.891 -> 0.784), cropped gallop 0.574 -> 0.462, cow 0.410 -> 0.375, "
                    "cropped cow 0.863 -> 0.808, crane 0.041 / 0.050 (clean / cropped) unchanged; noisy point "
                    "clouds the same or a little worse: crane 0.285 -> 0.288, gallop 1.169 -> 1.163, cow 1.70 -> "
                    "1.77 (mean of 5 runs with the template jittered by 1e-9: the noisy cow varies by ±0.03).")
    refine_solver: Literal["auto", "direct", "pcg"] = Field(
        "auto",
        description="Linear solver of the joint system: one sparse Cholesky of the whole ('direct'), or conjugate "
                    "gradients preconditioned by the per-frame blocks ('pcg', linear in the frame count); 'auto' "
                    "takes 'direct' for small systems.")
    urshape: bool = Field(
        False,
        description="With no template: build an urshape from all frames (urshape_method, see "
                    "solver.sequence.urshape) instead of taking the first frame as the template.")
    urshape_method: Literal["grown", "hierarchical"] = Field(
        "grown",
        description="How an urshape is built: 'grown' (frame 0 grown by the parts it lacks, each from the first "
                    "frame showing it, carried back through the tracking; solver.sequence.urshape.grow_urshape) or "
                    "'hierarchical' (the seeds' merging and alignment of frame pairs, level by level, each pair by "
                    "a pair registration). Measured (bench/SEQUENCES.md, every third frame cropped by 30 %, error "
                    "over the template's points / coverage %): cow 1.86 / 0.53 hierarchical -> 1.50 / 0.45 grown, "
                    "gallop 4.66 / 0.30 -> 0.80 / 0.26 (hierarchical lands the swinging legs beside themselves: "
                    "12,558 points for 8431 vertices; grown 8809), crane 0.063 / 0.069 -> 0.067 / 0.073; the first "
                    "frame alone 1.00 / 3.82, 1.44 / 1.20, 0.051 / 1.90. Grown takes 25-120 s on these, "
                    "hierarchical 50-70 s.")
    keep_tracking: bool = Field(
        False, description="Also return each frame's vertices before the refinement (for comparisons).")

    @model_validator(mode="after")
    def _check_pair_model(self) -> "SequenceParams":
        reg = self.registration
        if reg.regularizer != "arap" or reg.per_point != "off" or reg.robust_kernel != "none":
            raise ValueError("sequences track with the ARAP model on one graph and no robust kernel: "
                             "registration.regularizer must be 'arap', per_point 'off' and robust_kernel 'none'")
        return self

    def tracking_schedule(self) -> list[float]:
        end = self.frame_stiffness()
        return [end * 10.0 ** k for k in range(self.tracking_stages - 1, -1, -1)]

    def frame_stiffness(self) -> float:
        return self.tracking_stiffness if self.tracking_stiffness is not None else self.registration.stiffness_end
