"""Frame 0: the template registered into it by the full pair registration (rigid pre-alignment, graph levels,
deformable ICP, global matching), as solver.register does, in the sequence's solver units."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..deformation import NodeTransforms
from ..global_matching import global_pass, skipped_report
from ..graph import DeformationGraph
from ..params import RegistrationParams
from ..pipeline import graph_levels, solve_levels
from ..prealign import rigid_icp
from ..progress import pair_passes
from ..source import PreparedSource, orient_target_like_source
from ..target import PreparedTarget
from .prepared import PreparedSequence
from .progress import first_frame_steps


@dataclass(frozen=True)
class FirstFrame:
    """The template registered into frame 0 (solver units).

    source          : the template rigidly pre-aligned onto frame 0 (the source every frame is tracked from)
    target          : frame 0, its normals oriented like the source's
    rotation (3, 3), translation (3,): the rigid pre-alignment x ↦ R x + t (the identity when skipped)
    graph           : the finest deformation graph, the one the sequence is tracked on
    transforms      : frame 0's node transforms on it
    iterations      : the deformation steps of frame 0's registration
    global_matching : its global matching report (solver.RegistrationResult.global_matching; empty without)
    """

    source: PreparedSource
    target: PreparedTarget
    rotation: np.ndarray
    translation: np.ndarray
    graph: DeformationGraph
    transforms: NodeTransforms
    iterations: int
    global_matching: dict


def register_first_frame(prepared: PreparedSequence, params: RegistrationParams, in_frame0_pose: bool,
                         progress=None) -> FirstFrame:
    """Frame 0's pair registration of prepared.source (in_frame0_pose: template.Template's; progress:
    callable(SequenceProgress), stage "first")."""
    target = prepared.target(0)
    landmarks = prepared.landmarks(0)
    src = prepared.source
    rot, trans, orientation = np.eye(3), np.zeros(3), {}
    # an urshape (or a template grown from frame 0) is in frame 0's pose already. Onto a point cloud, a rigid fit is
    # pulled off by the parts frame 0 lacks (its boundary test does not reject their matches; measured: 4 % of the
    # diagonal on a bar missing 45 % in frame 0), so it is skipped; onto a mesh, whose boundary rejects them, it
    # moves little and is kept (measured on the benchmark's cow: 0.8°, 0.45 % of the diagonal, and skipping it took
    # the grown urshape's error 1.50 -> 2.56 %, the hierarchical 1.86 -> 2.06)
    skip_rigid = in_frame0_pose and not prepared.surfaces[0].is_mesh
    if params.rigid_prealign and params.rigid_iterations > 0 and not skip_rigid:
        search = params.rigid_orientation_search and not in_frame0_pose
        rot, trans, _, orientation = rigid_icp(src.points, target, params.rigid_iterations, landmarks,
                                               params.landmark_weight, search)
    src = src.moved(rot, trans)
    orient_target_like_source(target, src.points, src.normals)
    graphs = graph_levels(src, params)
    local_progress, global_progress = pair_passes(first_frame_steps(progress, prepared.num_frames),
                                                  params.global_matching)
    solve = solve_levels(src, target, graphs, landmarks, None, params, local_progress)
    # the template may be in another pose than frame 0 (legs swapped past each other); not when its rigid fit is
    # settled and no colors are used (global_matching.skipped_report, as solver.register skips it)
    report = skipped_report(orientation, params, src, target) if params.global_matching else {}
    if report is None:
        solve, report = global_pass(src, target, graphs, landmarks, params, solve, global_progress)
    return FirstFrame(src, target, rot, trans, graphs[-1], solve.transforms, solve.iterations, report)
