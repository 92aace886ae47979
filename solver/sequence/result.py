"""What a sequence registration returns, and the progress record handed to callbacks."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SequenceProgress:
    """One step of a sequence solve.

    stage      : "urshape" (building one: the steps of its tracking runs and pair registrations; fraction 0),
                 "first" (the full registration of frame 0), "track", "refine", "stretch" (the elastic refinement,
                 SequenceParams.refine_stretch), "retrack" (a stretching shape tracked again, its inner stage in
                 pair_stage), "fuse" (the template refitted to
                 all frames, as it starts) or "finalize"
    frame      : 0-based frame just finished (for "refine": the pass index; for "urshape": the frame its tracking
                 run finished, 0 in a registration, or for urshape_method "hierarchical" the frame pairs merged)
    num_frames : frames in the sequence
    iteration  : steps taken in this frame fit / refinement pass
    energy     : energy after the step
    fraction   : rough overall completion in [0, 1]
    num_passes : the refinement's pass budget (SequenceParams.refine_iterations; it may stop sooner), for "refine"
    pair_stage : the pair registration's own stage name (solver.Progress.stage_name), for "first"; the inner
                 stage's name (SequenceProgress.stage_name), for "retrack"
    stage_name : all of it in words, counted from 1: "building the urshape", "first frame, level 1/2, stiffness
                 stage 3/5", "tracking frame 4/10", "refinement pass 2/10", "fusing the template", "finalize"
    """

    stage: str
    frame: int
    num_frames: int
    iteration: int
    energy: float
    fraction: float
    num_passes: int = 0
    pair_stage: str = ""

    @property
    def stage_name(self) -> str:
        if self.stage == "first":
            return ", ".join(p for p in ("first frame", self.pair_stage) if p)
        if self.stage == "track":
            return f"tracking frame {self.frame + 1}/{self.num_frames}"
        if self.stage == "refine":
            return f"refinement pass {self.frame + 1}" + (f"/{self.num_passes}" if self.num_passes else "")
        if self.stage == "stretch":
            return f"stretch refinement pass {self.frame + 1}" + (f"/{self.num_passes}" if self.num_passes else "")
        if self.stage == "retrack":
            return ", ".join(p for p in ("tracking again for the stretch", self.pair_stage) if p)
        if self.stage == "fuse":
            return "fusing the template"
        if self.stage == "urshape":
            return "building the urshape"
        return self.stage


@dataclass(frozen=True)
class FrameResult:
    """The template deformed into one frame, in the caller's coordinates.

    vertices      : (N, 3) deformed template vertices, in template order
    target_points : (N, 3) matched frame point per template vertex
    weights       : (N,) in [0, 1]; 0 where the match was rejected (no data there, e.g. a cropped part)
    energies      : final energies of this frame: "data", "arap" ("elastic" instead when the stretch refinement
                    was kept), "trajectory" (its share of the acceleration and velocity terms on the node
                    positions, and on the node matrices after a kept stretch refinement), "total"; after a
                    robust refinement (SequenceParams.refine_robust_arap) "arap" is the reweighted ARAP of its
                    last pass
    iterations    : Gauss-Newton steps of this frame's tracking fit
    tracked_vertices : (N, 3) before the global refinement, when SequenceParams.keep_tracking
    """

    vertices: np.ndarray
    target_points: np.ndarray
    weights: np.ndarray
    energies: dict[str, float]
    iterations: int
    tracked_vertices: np.ndarray | None = field(default=None, repr=False)

    def metrics(self) -> dict:
        d = np.linalg.norm(self.vertices - self.target_points, axis=1)
        ok = self.weights > 0
        return {
            "num_vertices": len(self.vertices),
            "iterations": int(self.iterations),
            "matched_fraction": float(ok.mean()) if len(ok) else 0.0,
            "residual_mean": float(d[ok].mean()) if ok.any() else None,
            "residual_p95": float(np.percentile(d[ok], 95)) if ok.any() else None,
            "energies": {k: float(v) for k, v in self.energies.items()},
        }


@dataclass(frozen=True)
class SequenceResult:
    """frames: one FrameResult per input frame; node_trajectories (T, M, 3) the deformation-graph node
    positions g_j + t_j(t) per frame; node_rest (M, 3) the nodes on the (rigidly pre-aligned) template;
    template_vertices / template_faces: the template used (the given one, the first frame, or the urshape,
    whose points' provenance is template_origin); timings in seconds;
    energy_history: the total energy after each refinement step; frame_noise / frame_stiffness: the noise measured
    on frame 0 (on frame 1 without a template) and the frame stiffness used (SequenceParams.noise_stiffness)."""

    frames: list[FrameResult]
    node_trajectories: np.ndarray
    node_rest: np.ndarray
    template_vertices: np.ndarray
    template_faces: np.ndarray | None
    timings: dict[str, float]
    energy_history: list[float]
    rigid_transform: np.ndarray
    template_origin: np.ndarray | None = field(default=None, repr=False)
    """(N, 2) for an urshape: the frame and the vertex of that frame each template point came from."""
    first_frame_global_matching: dict = field(default_factory=dict)
    """The global matching report of the template-to-first-frame registration (RegistrationResult's)."""
    frame_noise: float = float("nan")
    """σ of the first frame's point-to-plane offsets after its fit, in the caller's units (solver.sequence.noise);
    measured on frame 1 when frame 0 is the template (none given, or an urshape); NaN for one such frame alone, or
    a frame with fewer than solver.sequence.noise.MIN_POINTS_PER_NODE points per graph node."""
    frame_stiffness: float = float("nan")
    """The ARAP weight of the frame fits and the refinement (SequenceParams.tracking_stiffness, or the one chosen
    from frame_noise; measured on frame 1, it applies from frame 2 on and in the refinement)."""
    fused_template: np.ndarray | None = field(default=None, repr=False)
    """(N, 3) the template's vertices refitted to all frames' data (SequenceParams.fuse_template), in the template's
    own pose and order (its faces, template_faces, kept); None when not fused. The frames' vertices are it deformed."""
    template_mesh_vertices: np.ndarray | None = field(default=None, repr=False)
    """(V, 3) the template meshed when it is a point cloud (SequenceParams.mesh_template; solver.meshing): a surface
    through the fused template's points when fused, else the template's, in the template's own pose (V is not the
    template's point count); None when not meshed."""
    template_mesh_faces: np.ndarray | None = field(default=None, repr=False)
    """(F, 3) the faces of template_mesh_vertices; None when not meshed."""
    template_mesh_error: str | None = None
    """Why the template's points gave no mesh (solver.meshing.MeshingError's message), when meshing was asked for and
    failed; None otherwise."""
    template_mesh_frames: np.ndarray | None = field(default=None, repr=False)
    """(T, V, 3) the template mesh in every frame (caller units): each vertex moved by the frame's deformation as its
    nearest template point's blend nodes and weights say; None when not meshed."""
    threads: int = 1
    """The threads per-frame work ran on (register_sequence's `threads`, or the default by the machine's cores)."""
    color: dict = field(default_factory=lambda: {"used": False})
    """The photometric term's report (solver.sequence.color.color_report): used; when used, refine (whether the
    refinement ran it) and per frame its pairs, gain and offset in the final terms."""

    stretch: dict = field(default_factory=lambda: {"kept": "arap", "passes": 0})
    """The stretch refinement's report (SequenceParams.refine_stretch; solver.sequence.elastic.stretch_sequence):
    kept ("elastic": the frames are the elastic motion's, or "arap"), passes, score_arap and score_elastic (the
    coverage scores summed over the frames; None when not measured) and first_pass_ratio; passes 0 when it did not
    run. After an elastic motion kept in 'auto', retrack: whether the sequence tracked again with a higher
    pose_stiffness_share won (kept), that share, the two motions' coverage scores (score_first, score_again) and the
    second run's own stretch report (stretch)."""

    @property
    def num_frames(self) -> int:
        return len(self.frames)

    def _mesh_metrics(self) -> dict | None:
        """{"vertices", "faces"} counts of the template mesh, {"error"} when meshing it failed, None when not asked."""
        if self.template_mesh_faces is not None:
            return {"vertices": int(len(self.template_mesh_vertices)), "faces": int(len(self.template_mesh_faces))}
        return None if self.template_mesh_error is None else {"error": self.template_mesh_error}

    def metrics(self) -> dict:
        return {
            "num_frames": self.num_frames,
            "num_nodes": int(self.node_trajectories.shape[1]),
            "timings": {k: float(v) for k, v in self.timings.items()},
            "energy_history": [float(e) for e in self.energy_history],
            "frames": [f.metrics() for f in self.frames],
            "first_frame_global_matching": dict(self.first_frame_global_matching),
            "frame_noise": float(self.frame_noise),
            "frame_stiffness": float(self.frame_stiffness),
            "threads": int(self.threads),
            "fused_template": self.fused_template is not None,
            "template_mesh": self._mesh_metrics(),
            "color": dict(self.color),
            "stretch": dict(self.stretch),
        }
