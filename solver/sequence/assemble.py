"""The sequence's result from its stages: every frame's final matches and energies, in the caller's units."""
from __future__ import annotations

from ..matching import final_matches
from ..source import PreparedSource
from .color import color_report
from .first_frame import FirstFrame
from .parallel import frame_threads, map_frames
from .prepared import PreparedSequence
from .refine import Refinement
from .result import FrameResult, SequenceResult
from .template import Template
from .tracker import Tracker
from .tracking import term_energies


def frame_results(prepared: PreparedSequence, first: FirstFrame, tracker: Tracker,
                  refinement: Refinement, fused: PreparedSource | None = None) -> list[FrameResult]:
    """One FrameResult per frame at the refined transforms (the tracked ones without a refinement), on
    parallel.map_frames: the template (the fused one when given, solver units) deformed and matched once more
    (solver.matching.final_matches), and its energies with each frame's last terms (of the refinement, or of the
    tracking) plus its share of the trajectory terms (the affine ones after a kept stretch refinement).
    tracked_vertices are the template's as tracked (not fused)."""
    params = tracker.params
    graph, frame = first.graph, prepared.frame
    src = first.source if fused is None else fused
    seq = refinement.transforms
    trajectory = seq.trajectory_term(params.acceleration_weight, params.velocity_weight, graph.spacing)
    trajectory_share = trajectory.per_frame_energy(seq)

    def frame_result(i, transforms, target) -> FrameResult:
        deformed, final = final_matches(src, target, graph, transforms, params.registration)
        energies = {**term_energies(refinement.terms[i], transforms), "trajectory": float(trajectory_share[i])}
        energies["total"] = float(sum(energies.values()))
        kept = None
        if params.keep_tracking:
            kept = frame.back(tracker.transforms[i].apply(first.source.points, graph.point_nodes,
                                                          graph.point_weights))
        return FrameResult(vertices=frame.back(deformed), target_points=frame.back(final.points),
                           weights=final.weights, energies=energies, iterations=tracker.steps[i],
                           tracked_vertices=kept)

    return map_frames(frame_result, range(seq.num_frames), seq.frames, tracker.targets)


def sequence_result(template: Template, prepared: PreparedSequence, first: FirstFrame, tracker: Tracker,
                    refinement: Refinement, frames: list[FrameResult], timings: dict[str, float],
                    fused: PreparedSource | None = None, stretch: dict | None = None,
                    mesh: tuple | str | None = None) -> SequenceResult:
    """The SequenceResult of the stages' outputs (caller units; `frames` from frame_results; fused: the fused
    template in solver units with frame 0's rigid pre-alignment applied, returned in the template's own pose; mesh:
    the template's mesh (vertices, faces, the vertices in every frame), in solver units, its vertices in fused's
    pose; or why meshing failed)."""
    frame = prepared.frame

    def template_pose(points):          # undo x' = R x + t: x = Rᵀ (x' - t), rows: (x' - t) R
        return frame.back((points - first.translation) @ first.rotation)

    fused_template = None if fused is None else template_pose(fused.points)
    error = mesh if isinstance(mesh, str) else None
    mesh = None if error is not None else mesh
    mesh_vertices = None if mesh is None else template_pose(mesh[0])
    return SequenceResult(
        frames=frames,
        node_trajectories=frame.back(refinement.transforms.positions()),
        node_rest=frame.back(first.graph.nodes),
        template_vertices=template.surface.vertices.copy(),
        template_faces=None if template.surface.faces is None else template.surface.faces.copy(),
        timings=timings,
        energy_history=refinement.history,
        rigid_transform=frame.rigid_back(first.rotation, first.translation),
        template_origin=template.origin,
        first_frame_global_matching=first.global_matching,
        frame_noise=tracker.noise * frame.scale,
        frame_stiffness=tracker.params.frame_stiffness(),
        threads=frame_threads(),
        fused_template=fused_template,
        template_mesh_vertices=mesh_vertices,
        template_mesh_faces=None if mesh is None else mesh[1],
        template_mesh_frames=None if mesh is None else frame.back(mesh[2]),
        template_mesh_error=error,
        color=color_report(refinement.terms, tracker.terms, bool(refinement.history)),
        stretch=dict(stretch) if stretch is not None else {"kept": "arap", "passes": 0},
    )
