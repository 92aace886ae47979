"""The public entry point: validate, normalize, pre-align rigidly, deform, report.

The steps live in their own modules: solver.source (the solver frame and the prepared source), solver.pipeline
(graph levels and deformable ICP on them), solver.global_matching (the geodesic check and the guided solve).
"""
from __future__ import annotations

import numpy as np

from .geometry import as_surface
from .global_matching import global_pass, skipped_report
from .matching import final_matches
from .params import RegistrationParams, coerce_params
from .pipeline import graph_levels, solve_levels
from .prealign import rigid_icp
from .progress import GLOBAL_END, RIGID_DONE, STRETCH_START, pair_passes, report, scaled
from .result import Progress, RegistrationResult
from .source import check_landmarks, orient_target_like_source, prepare_source, solver_frame
from .stretch import stretch_pass
from .target import prepare_target
from .timings import Timings


def register(source, target, params: RegistrationParams | dict | None = None,
             landmarks=None, progress=None) -> RegistrationResult:
    """Deform `source` onto `target`.

    source, target : trimesh.Trimesh, trimesh.PointCloud, Surface or (N, 3) array
    params         : RegistrationParams (or a dict of its fields); defaults when None
    landmarks      : (source_vertex_indices (L,), target_points (L, 3)) or None
    progress       : callable(Progress) after each step; an exception it raises stops the solve
    """
    params = coerce_params(params, RegistrationParams)
    timings = Timings()
    with timings.stage("prepare"):
        src_surface, tgt_surface = as_surface(source, name="source"), as_surface(target, name="target")
        lm_index, lm_points = check_landmarks(landmarks, len(src_surface.vertices))
        frame = solver_frame(src_surface, params.normal_neighbors)
        tgt = prepare_target(frame.surface(tgt_surface), params.normal_neighbors, params.max_target_points)
        src = prepare_source(frame.surface(src_surface), params.normal_neighbors)
        landmarks_n = (lm_index, frame.to(lm_points)) if lm_points is not None else None
    stretching = params.stretch_refinement and params.regularizer == "arap"
    local_progress, global_progress = pair_passes(scaled(progress, 0.0, STRETCH_START) if stretching else progress,
                                                  params.global_matching)
    with timings.stage("rigid"):
        rot, trans, orientation = np.eye(3), np.zeros(3), {}
        if params.rigid_prealign and params.rigid_iterations > 0:
            rot, trans, steps, orientation = rigid_icp(
                src.points, tgt, params.rigid_iterations, landmarks_n, params.landmark_weight,
                params.rigid_orientation_search)
            report(local_progress, Progress("rigid", 0, params.stiffness_stages, max(int(steps), 1), float("nan"),
                                            RIGID_DONE))
        src = src.moved(rot, trans)
        orient_target_like_source(tgt, src.points, src.normals)
    with timings.stage("graph"):
        graphs = graph_levels(src, params)
    with timings.stage("deform"):
        solve = solve_levels(src, tgt, graphs, landmarks_n, None, params, local_progress)
        timings.update(solve.timings)
    global_report = skipped_report(orientation, params, src, tgt) if params.global_matching else {}
    if global_report is None:
        with timings.stage("global"):
            solve, global_report = global_pass(src, tgt, graphs, landmarks_n, params, solve, global_progress)
            timings.update(solve.timings)  # adds the guided solve's phases as guided_*
    stretch_report: dict = {}
    color_report = solve.color
    if stretching:
        with timings.stage("stretch"):
            solve, stretch_report = stretch_pass(src, tgt, graphs, landmarks_n, params, solve,
                                                 scaled(progress, STRETCH_START, GLOBAL_END))
            timings.update(solve.timings)  # adds the refinement's phases as stretch_*
    with timings.stage("finalize"):
        deformed, final = final_matches(src, tgt, graphs[-1], solve.transforms, params)
    report(progress, Progress("finalize", params.stiffness_stages - 1, params.stiffness_stages, solve.iterations,
                              solve.history[-1] if solve.history else float("nan"), 1.0))
    return RegistrationResult(
        vertices=frame.back(deformed), target_points=frame.back(final.points), weights=final.weights,
        energy_history=solve.history, iterations=solve.iterations, converged=solve.converged, timings=dict(timings),
        rigid_transform=frame.rigid_back(rot, trans), num_nodes=graphs[-1].num_nodes,
        node_positions=frame.back(solve.transforms.nodes + solve.transforms.translations),
        global_matching=global_report, color=solve.color or color_report or {"used": False},
        stretch=stretch_report, orientation=orientation)
