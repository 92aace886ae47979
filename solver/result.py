"""What a registration returns, and the progress record handed to callbacks."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Progress:
    """One step of the solve, as reported to the progress callback.

    stage       : "rigid", "deform" or "finalize"
    stage_index : 0-based index of the stiffness stage (0 for rigid)
    num_stages  : number of deform stages
    iteration   : step within the stage (0-based)
    energy      : total energy after the step
    fraction    : rough overall completion in [0, 1]
    """

    stage: str
    stage_index: int
    num_stages: int
    iteration: int
    energy: float
    fraction: float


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
                     guided_solve, kept ("first" or "guided"), and the two coverage scores when it ran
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
        }
