"""What a registration returns, and the progress record handed to callbacks."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Progress:
    """One step of the solve, as reported to the progress callback.

    stage       : "rigid" (the pre-alignment, once done), "deform" (a deformable ICP step), "global" (the
                  global matching's geodesic check, as it starts) or "finalize"
    stage_index : 0-based index of the stiffness stage in the level's schedule (0 outside "deform")
    num_stages  : stiffness stages in the level's schedule (a coarse level runs the stiff half of
                  stiffness_stages, a polish guided_polish_stages)
    iteration   : 1-based: steps taken in the stage, the reported one included ("rigid": the rigid steps,
                  "finalize": every deformation step of the solve kept)
    energy      : total energy after the step (NaN outside "deform" and "finalize")
    fraction    : rough overall completion in [0, 1]
    level       : 0-based graph level of a "deform" step (coarse to fine)
    num_levels  : graph levels of the solve
    phase       : the solve a "deform" step belongs to: "" the first one, "guided" (global matching's guided
                  solve), "polish" (its polish), "stretch" (the stretch refinement)
    stage_name  : all of it in words, counted from 1: "rigid", "level 1/2, stiffness stage 3/5",
                  "global check", "guided solve, level 2/2, stiffness stage 1/5", "polish, stiffness stage 1/2",
                  "stretch refinement, stiffness stage 1/4",
                  "finalize" (a single level is not named)
    """

    stage: str
    stage_index: int
    num_stages: int
    iteration: int
    energy: float
    fraction: float
    level: int = 0
    num_levels: int = 1
    phase: str = ""

    @property
    def stage_name(self) -> str:
        if self.stage == "global":
            return "global check"
        if self.stage != "deform":
            return self.stage
        parts = [{"guided": "guided solve", "polish": "polish", "stretch": "stretch refinement"}.get(self.phase,
                                                                                                    self.phase)]
        if self.num_levels > 1 and self.phase not in ("polish", "stretch"):
            parts.append(f"level {self.level + 1}/{self.num_levels}")
        parts.append(f"stiffness stage {self.stage_index + 1}/{self.num_stages}")
        return ", ".join(p for p in parts if p)


@dataclass(frozen=True)
class RegistrationResult:
    """The deformed source and its correspondence field, in the caller's coordinates.

    vertices       : (N, 3) deformed source vertices, in source order
    target_points  : (N, 3) matched target point per source vertex
    weights        : (N,) in [0, 1]; 0 where the match was rejected
    energy_history : total energy after each Gauss-Newton step
    iterations     : Gauss-Newton steps taken (rigid steps not counted)
    converged      : the last stage met the tolerance before max_iterations
    timings        : seconds per phase
    rigid_transform: (4, 4) the rigid pre-alignment applied to the source
    num_nodes      : deformation-graph size
    node_positions : (M, 3) deformed node positions
    global_matching: the geodesic check's report (empty when off): anchors, guides, disagreement,
                     guided_solve, kept ("first" or "guided"), and the two coverage scores and the noise scale they
                     were measured with when it ran; when the rigid fit was settled and no colors are used
                     {"skipped": "settled", "kept": "first", "guided_solve": false}
                     (solver.global_matching.skipped_report: no part can be on a wrong one)
    color          : the photometric term's report: used (bool); when used, pairs (kept in its last step),
                     gain and offset (per channel, last stage) applied to the source's colors
    stretch        : the stretch refinement's report (empty when off; solver.stretch.stretch_pass): kept ("arap"
                     or "elastic"), its steps, the two coverage scores and their noise scale, the graph's edge
                     strain in both results, whether the refinement used colors (a kept colored one is polished
                     once more: polish_ratio, its score over the refinement's, polish_iterations, polished; one
                     not kept runs again on the geometry alone: colored_ratio, its score over ARAP's)
    orientation    : the rigid pre-alignment's orientation search (empty when it did not run;
                     solver.prealign.rigid_icp): kept ("given" or "searched"), the descriptor consensus of the given
                     and the kept orientation, the angle between them, the candidates compared, fit (the given
                     orientation's largest rigid distance over the target's point spacing, on a point cloud over 3x
                     its widest local gaps if larger: solver.prealign.settled_fit) and settled (true when that fit
                     left no orientation to search for: the search was skipped, and without colors the global
                     matching too; the report has only kept, settled, fit and turned_deg)
    """

    vertices: np.ndarray
    target_points: np.ndarray
    weights: np.ndarray
    energy_history: list[float]
    iterations: int
    converged: bool
    timings: dict[str, float]
    rigid_transform: np.ndarray
    num_nodes: int
    node_positions: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 3)))
    global_matching: dict = field(default_factory=dict)
    color: dict = field(default_factory=lambda: {"used": False})
    stretch: dict = field(default_factory=dict)
    orientation: dict = field(default_factory=dict)

    def metrics(self) -> dict:
        """A JSON-ready summary: residuals in absolute units and the solve's statistics."""
        d = np.linalg.norm(self.vertices - self.target_points, axis=1)
        ok = self.weights > 0
        return {
            "num_vertices": int(len(self.vertices)),
            "num_nodes": int(self.num_nodes),
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
            "matched_fraction": float(ok.mean()) if len(ok) else 0.0,
            "residual_mean": float(d[ok].mean()) if ok.any() else None,
            "residual_p95": float(np.percentile(d[ok], 95)) if ok.any() else None,
            "final_energy": float(self.energy_history[-1]) if self.energy_history else None,
            "energy_history": [float(e) for e in self.energy_history],
            "timings": {k: float(v) for k, v in self.timings.items()},
            "global_matching": dict(self.global_matching),
            "color": dict(self.color),
            "stretch": dict(self.stretch),
            "orientation": dict(self.orientation),
        }
