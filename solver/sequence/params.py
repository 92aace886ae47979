"""Sequence parameters: the pair registration's parameters plus the tracking and trajectory fields.

Lengths are fractions of the template's bounding-box diagonal (the solver frame), as for pairs.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..params import RegistrationParams, Section, sectioned_schema

SEQUENCE_SECTIONS = (
    Section("registration", "Pair registration (the first frame; matching, graph and robustness for all)",
            ("registration",)),
    Section("tracking", "Tracking (frame t from frame t-1)",
            ("extrapolate", "tracking_iterations", "tracking_stages", "tracking_stiffness", "noise_stiffness",
             "pose_stiffness_share", "tracking_rms_motion", "tracking_data_points")),
    Section("trajectories", "Trajectories", ("acceleration_weight", "velocity_weight", "causal_prior")),
    Section("refinement", "Joint refinement over all frames",
            ("refine_iterations", "refine_tolerance", "refine_rms_motion", "refine_robust_arap", "refine_solver",
             "refine_data_points", "refine_color", "refine_stretch", "stretch_passes")),
    Section("template", "Template and output",
            ("urshape", "urshape_method", "fuse_template", "fuse_rounds", "mesh_template", "keep_tracking")),
)
"""SequenceParams' fields by group, in declaration order (tests check the cover)."""


class SequenceParams(BaseModel):
    """How to track a template through a sequence of frames and refine all frames jointly."""

    model_config = ConfigDict(extra="forbid", frozen=True, json_schema_extra=sectioned_schema(SEQUENCE_SECTIONS))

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
                    "raised with the frames' measured noise (noise_stiffness). Clean frames want it soft, noisy "
                    "point clouds stiffer (bench/SEQUENCES.md).")
    noise_stiffness: bool = Field(
        True,
        description="With tracking_stiffness None: raise the frame stiffness with the noise of the frames, measured "
                    "once on the first frame's converged fit as the robust σ of its point-to-plane offsets "
                    "(solver.sequence.noise): stiffness_end while σ is at most 0.0014 of the diagonal (clean "
                    "surfaces), rising linearly to 3x stiffness_end at 0.0036 (0.5 % noise per coordinate). When "
                    "frame 0 is the template (none given, or an urshape) σ is measured on frame 1's fit and the "
                    "stiffness raised from frame 2 on; it is not measured on frames with fewer than 3 points per "
                    "graph node. The result reports σ and the stiffness used (frame_noise, frame_stiffness).")
    pose_stiffness_share: float = Field(
        0.5, ge=0.0, le=1.0,
        description="Share (0 to 1) of the frame stiffness that tracking puts on ARAP against the previous frame's "
                    "pose instead of the template (solver.sequence.pose_arap; the refinement keeps the template "
                    "ARAP): 0 regularizes against the template only; larger values let a stretch accumulate over "
                    "the frames. 0.8 suits shapes that stretch a lot; it lets a fast, near-isometric motion drift.")
    tracking_rms_motion: float | None = Field(
        5e-4, ge=1e-5, le=1e-2,
        description="A stage of a frame fit also ends after a step whose root-mean-square node motion is at most "
                    "this (fraction of the diagonal, 1e-5 to 1e-2) and which lowered the energy by less than 1 % "
                    "(tracking.settled); None: only the registration's tests (energy change, largest node motion), "
                    "which noisy point clouds never pass.")
    tracking_data_points: int = Field(
        3000, ge=100, le=10_000_000,
        description="Template points in the data term of each frame fit (a fixed subsample).")

    # --- trajectories ---------------------------------------------------------------
    acceleration_weight: float = Field(
        0.01, ge=0.0, le=1e8,
        description="Weight of Σ‖x(t+1) - 2x(t) + x(t-1)‖² on the node positions (per frame and per node, relative "
                    "to the per-frame data term, which is a mean over points).")
    velocity_weight: float = Field(
        0.0005, ge=0.0, le=1e8, description="Weight of the weak damping term Σ‖x(t+1) - x(t)‖² on the node positions.")
    causal_prior: bool = Field(
        True, description="While tracking frame t, also apply the acceleration and velocity terms towards the "
                          "already tracked frames t-1 and t-2 (the causal half of the trajectory energy).")
    # --- global refinement ------------------------------------------------------------
    refine_iterations: int = Field(
        10, ge=0, le=100,
        description="Passes of the global refinement, at most (0 to 100; see refine_tolerance): each re-matches "
                    "every frame, then takes one joint Gauss-Newton step over all frames; 0 keeps the tracking "
                    "result.")
    refine_tolerance: float = Field(
        0.006, ge=0.0, le=1.0,
        description="The refinement stops before refine_iterations passes when a pass lowered the energy by less "
                    "than this fraction (0 to 1), or moved no node by more than registration.motion_tolerance, or "
                    "moved the nodes by at most refine_rms_motion in root-mean-square; 0 always takes "
                    "refine_iterations passes.")
    refine_rms_motion: float | None = Field(
        3e-4, ge=1e-5, le=1e-2,
        description="The refinement also stops after a pass whose root-mean-square node motion over all frames is at "
                    "most this (fraction of the diagonal, 1e-5 to 1e-2; not when refine_tolerance is 0); None: only "
                    "the energy and largest-motion tests.")
    refine_robust_arap: bool = Field(
        True,
        description="The refinement's ARAP is robust: at the start of every pass each frame's graph edges are "
                    "reweighted by the Cauchy kernel of their mismatch at registration.arap_robust_strain (as in "
                    "the pair registration's soft stages; least squares when that is null or the frame stiffness "
                    "is above 1). Tracking stays least squares.")
    refine_solver: Literal["auto", "direct", "pcg"] = Field(
        "auto",
        description="Linear solver of the joint system: one sparse Cholesky of the whole ('direct'), or conjugate "
                    "gradients preconditioned by the per-frame blocks ('pcg', linear in the frame count); 'auto' "
                    "takes 'direct' for small systems.")
    refine_data_points: int | None = Field(
        None, ge=100, le=10_000_000,
        description="Template points in the data term of the refinement; None takes tracking_data_points.")
    refine_color: bool = Field(
        True,
        description="The refinement's data terms hold the photometric pairs too, as the tracking's do (when the "
                    "template and every frame carry colors and registration.color_weight is not 0; "
                    "bench/COLOR.md); false: the refinement matches geometry alone.")
    refine_stretch: Literal["auto", "on", "off"] = Field(
        "off",
        description="After the joint refinement, all frames again with the elastic model (affine nodes whose "
                    "matrices and translations follow smooth trajectories; stretch costs registration."
                    "stretch_rigidity x what ARAP charges; photometric pairs as in the refinement; "
                    "solver.sequence.elastic), for shapes that stretch: 'auto' first tries one elastic pass on the "
                    "last 3 frames and goes on only when it covers them better (where nothing stretches that pass "
                    "is all it costs), keeps the elastic motion when it covers the "
                    "frames clearly better than the ARAP motion (the pair registration's stretch test, summed over "
                    "the frames) and then tracks the frames again with pose_stiffness_share 0.8 (when lower), "
                    "keeping the motion that covers them better; it stops after one pass when that pass covers them "
                    "no better. 'on' always keeps it (no second tracking). 'off' (the default: with 'auto' a "
                    "stretching shape takes several times as long, also where ARAP is already close; "
                    "bench/SEQUENCES.md) does not run it.")
    stretch_passes: int = Field(
        5, ge=1, le=100,
        description="Passes of the elastic refinement (refine_stretch), at most: each re-matches every frame and "
                    "takes one joint Gauss-Newton step; it stops sooner by the refinement's tolerances.")

    # --- template and output ---------------------------------------------------------
    urshape: bool = Field(
        False,
        description="With no template: build an urshape from all frames (urshape_method, see "
                    "solver.sequence.urshape) instead of taking the first frame as the template.")
    urshape_method: Literal["grown", "hierarchical"] = Field(
        "grown",
        description="How an urshape is built: 'grown' (frame 0 grown by the parts it lacks, each from the first "
                    "frame showing it, carried back through the tracking; solver.sequence.urshape.grow_urshape) or "
                    "'hierarchical' (the seeds' merging and alignment of frame pairs, level by level, each pair by "
                    "a pair registration).")
    fuse_template: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Refit the template's shape to the data of all frames after the refinement "
                    "(solver.sequence.fuse): every frame's points are carried back into the template's pose through "
                    "the inverse of their frame's deformation and each template point is projected, along the normal, "
                    "onto a robust plane fit to that fused cloud, so the frames' noise averages out of the template "
                    "(the result's fused_template; the frames' vertices are the fused template deformed). 'auto': on "
                    "when no template is given (frame 0's points or an urshape are the template) and the frames' "
                    "measured noise (frame_noise, see noise_stiffness) is above the clean level, 0.0014 of the "
                    "diagonal; off for a given template and on clean frames. 'on' / 'off': always / never.")
    fuse_rounds: int = Field(
        1, ge=1, le=5,
        description="Rounds of the template fit (1 to 5), with fuse_template on: each round after the first runs "
                    "the joint refinement again on the fused template, then refits it to the refined motion; each "
                    "costs a refinement (bench/SEQUENCES.md).")
    mesh_template: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Mesh a template that has no faces (solver.meshing: surface nets on the signed distance to its "
                    "points' oriented tangent planes): the fused template when fused, else the template used; the "
                    "result's template_mesh_vertices / template_mesh_faces in the template's pose and "
                    "template_mesh_frames, the mesh in every frame (where the data stops, the mesh stops within 2 of "
                    "its cells; a cell is 2 sample spacings). 'auto': when no template is given and the one used is a "
                    "point cloud (frame 0's points or an urshape); 'on': also for a given point-cloud template; "
                    "'off': never. A mesh template is not meshed again. Points that give no surface (too few, too "
                    "sparse, a far outlier) leave the mesh out and say why (the result's template_mesh_error, "
                    "metrics.template_mesh.error).")
    keep_tracking: bool = Field(
        False, description="Also return each frame's vertices before the refinement (for comparisons).")

    @model_validator(mode="after")
    def _check_pair_model(self) -> SequenceParams:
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
