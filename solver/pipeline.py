"""The pair pipeline's deformation: graph levels, their stiffness schedules, and deformable ICP on them.

Deformable ICP (the seeds' algorithm): start from f = id after a rigid pre-alignment, then, for each stiffness λ
from stiff to soft, alternate

    1. correspondences for the current f (closest points, robustly filtered: solver.matching),
    2. one Levenberg-Marquardt step on E(f) = E_match(f) + λ E_reg(f) (+ landmarks),
       E_reg the chosen deformation model (ARAP, elastic or TPS: solver.regularizers),

until the relative energy change falls below the tolerance; on every graph level, coarse to fine.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .deformation import NodeTransforms
from .energies.arap import arap_edge_mismatch
from .errors import InvalidGeometryError
from .gauss_newton import LMState, lm_step
from .graph import DeformationGraph, build_graph, per_point_graph
from .matching import data_term, landmark_term, match, pair_distances
from .params import RegistrationParams
from .photometric import color_agreement, color_pairs, color_residuals, color_values, gain_offset, target_color_field
from .progress import DEFORM_END, DEFORM_SPAN, RIGID_DONE, report
from .regularizers import initial_transforms, regularizer_terms
from .result import Progress
from .reused_factor import StageFactors
from .robust import arap_edge_weights, kernel_scales, kernel_weights
from .source import PreparedSource
from .target import PreparedTarget, thin

COARSEST_NODES = 12
"""A coarse level with fewer nodes than this is skipped: it could not follow the shape."""

ROBUST_ARAP_MAX_STIFFNESS = 1.0
"""Robust ARAP (RegistrationParams.arap_robust_strain) reweights the edges only in stages this soft or softer:
the stiff stages find the large motion with plain least squares, where a robust regularizer let wrong early
matches fold a limb (measured, all stages robust: FAUST 000-007 with landmarks 0.90 -> 2.55 %)."""


AUTO_COLOR_WEIGHT = 1.0
"""color_weight None: the photometric term's weight when both inputs carry colors (bench/COLOR.md)."""


@dataclass(frozen=True)
class Guides:
    """Soft landmarks: source vertices source_index (G,) pulled onto points (G, 3), at `weight` relative to the
    data term, halved after every stage (back at `weight` on each graph level)."""

    source_index: np.ndarray
    points: np.ndarray
    weight: float


@dataclass(frozen=True)
class Solve:
    """A deformable-ICP run, on one graph level (deform_level) or on several in turn: the final transforms (on
    the last graph), the energy after each step, the steps, whether the last stage converged, seconds per phase."""

    transforms: NodeTransforms
    history: list[float]
    iterations: int
    converged: bool
    timings: dict[str, float]
    color: dict = field(default_factory=dict)
    """The photometric term's report of the last level that ran it: used, pairs, gain, offset (empty: off)."""

    def then(self, later: Solve, prefix: str | None = None) -> Solve:
        """This run followed by `later` (from this one's transforms): later's transforms and convergence, the
        histories and steps joined; the timings summed per phase, or with a `prefix`, later's added under
        prefix + phase."""
        if prefix is None:
            timings = dict(self.timings)
            for key, value in later.timings.items():
                timings[key] = timings.get(key, 0.0) + value
        else:
            timings = {**self.timings, **{prefix + key: value for key, value in later.timings.items()}}
        return Solve(later.transforms, self.history + later.history, self.iterations + later.iterations,
                     later.converged, timings, later.color or self.color)


def graph_levels(src: PreparedSource, params: RegistrationParams) -> list[DeformationGraph]:
    """Deformation graphs from coarsest to finest: the finest at the requested spacing (or node count),
    then the per-vertex graph when per_point is 'refine'; only the per-vertex graph when it is 'only'."""
    if params.per_point != "off" and len(src.points) > params.per_point_max_points:
        raise InvalidGeometryError(
            f"per_point={params.per_point!r} needs a source of at most per_point_max_points="
            f"{params.per_point_max_points} points; this one has {len(src.points)}")
    if params.per_point == "only":
        return [per_point_graph(src.points, src.faces)]
    finest = build_graph(src.points, src.faces, params.node_spacing, params.node_count, params.blend_neighbors)
    graphs = [finest]
    for level in range(1, params.coarse_levels + 1):
        spacing = finest.spacing * 2**level
        graph = build_graph(src.points, src.faces, spacing, None, params.blend_neighbors)
        if graph.num_nodes < COARSEST_NODES:
            break
        graphs.insert(0, graph)
    if params.per_point == "refine":
        graphs.append(per_point_graph(src.points, src.faces))
    return graphs


def level_schedule(params: RegistrationParams, level: int, num_levels: int) -> list[float]:
    """Stiffness per stage on one level: a coarse level runs the stiff half of the schedule (it only finds
    the large motion), the finest graph all of it, and a per-vertex refinement level the softest stage."""
    schedule = params.stiffness_schedule()
    finest_graph = num_levels - 1 - (params.per_point == "refine")
    if level > finest_graph:
        return schedule[-1:]
    if level < finest_graph:
        return schedule[: max(1, (len(schedule) + 1) // 2)]
    return schedule


def solve_levels(src: PreparedSource, tgt: PreparedTarget, graphs: list[DeformationGraph], landmarks,
                 guides: Guides | None, params: RegistrationParams, progress) -> Solve:
    """Deformable ICP from f = id on every graph level, coarse to fine, each level from the coarser one's result."""
    transforms = initial_transforms(params.regularizer, graphs[0].nodes)
    solve = None
    for level, graph in enumerate(graphs):
        if level > 0:  # carry the coarser level's deformation onto this graph's nodes
            coarse = graphs[level - 1]
            transforms = transforms.resampled(graph.nodes, coarse.point_nodes[graph.node_index],
                                              coarse.point_weights[graph.node_index])
        result = deform_level(src, tgt, graph, transforms, landmarks, params, progress, level, len(graphs),
                              level_schedule(params, level, len(graphs)), guides)
        solve = result if solve is None else solve.then(result)
        transforms = result.transforms
    return solve


def color_weight(params: RegistrationParams, src: PreparedSource, tgt: PreparedTarget) -> float:
    """The photometric term's weight: 0 unless both inputs carry colors; color_weight, or AUTO_COLOR_WEIGHT when
    None."""
    if src.colors is None or tgt.colors is None:
        return 0.0
    return AUTO_COLOR_WEIGHT if params.color_weight is None else float(params.color_weight)


def deform_level(src: PreparedSource, tgt: PreparedTarget, graph: DeformationGraph, transforms: NodeTransforms,
                 landmarks, params: RegistrationParams, progress, level: int, num_levels: int,
                 schedule: list[float], guides: Guides | None = None, factors: StageFactors | None = None) -> Solve:
    """The stiff-to-soft deformable ICP loop on one graph (level `level` of `num_levels`), from `transforms`.

    schedule : stiffness per stage (level_schedule: the stiff half on a coarse level)
    guides   : soft landmarks (global_matching's geodesic guides), or None
    factors  : the linear solves' reused factors (a StageFactors per stage by default)
    """
    data_idx = thin(len(src.points), params.max_data_points)
    rest = src.points[data_idx]
    rest_normals = src.normals[data_idx]
    nodes_of = graph.point_nodes[data_idx]
    weights_of = graph.point_weights[data_idx]
    target_sample = tgt.usable_index[thin(len(tgt.usable_index), params.max_data_points)]
    spacing = max(src.spacing, tgt.spacing)
    state = LMState()
    timings = {"correspondences": 0.0}
    history: list[float] = []
    full = params.stiffness_schedule()
    scales = kernel_scales(params.robust_scale_start, params.robust_scale_end, len(full), graph.spacing, spacing)
    # the kernel scale follows the stage's place in the full schedule (a refinement's softest stage is narrowest)
    first = len(full) - len(schedule) if schedule[0] != full[0] else 0
    scales = scales[first:first + len(schedule)]
    rigidities = params.rigidity_schedule()[first:first + len(schedule)]
    iterations = 0
    converged = False
    lm_weight = params.landmark_weight
    guide_weight = guides.weight if guides is not None else 0.0
    factors = factors if factors is not None else StageFactors()
    robust_arap = params.regularizer == "arap" and params.arap_robust_strain is not None
    photo_weight = color_weight(params, src, tgt)
    field_t = target_color_field(tgt, params.color_mode) if photo_weight > 0 else None
    if field_t is not None and field_t.median_norm <= 0:
        field_t = None
    src_values = color_values(src.colors[data_idx], params.color_mode) if field_t is not None else None
    color_report: dict = {}
    for stage, stiffness in enumerate(schedule):
        previous = None
        converged = False
        gain = offset = None
        for it in range(params.max_iterations):
            t0 = time.perf_counter()
            matches, pair_weight = match(transforms, rest, rest_normals, nodes_of, weights_of,
                                         src.boundary[data_idx], tgt, target_sample, params, spacing)
            if params.robust_kernel != "none":
                pair_weight = pair_weight * kernel_weights(
                    params.robust_kernel, pair_distances(transforms, rest, nodes_of, weights_of, matches),
                    scales[stage])
            photo = None
            if field_t is not None and params.colors_at(stiffness):
                photo, gain, offset = _color_pairs(field_t, tgt, matches, pair_weight, src_values, transforms, rest,
                                                   nodes_of, weights_of, params, gain, offset)
                if params.color_match_scale is not None:
                    pair_weight = pair_weight * color_agreement(photo[1], params.color_match_scale)
            timings["correspondences"] += time.perf_counter() - t0
            extra = None
            if photo is not None:
                extra, pairs = color_pairs(field_t, tgt.points, matches.target_index, matches.source_index, photo[0],
                                           photo[2], photo[1], photo_weight, params.color_kernel_scale)
                color_report = {"used": True, "pairs": pairs, "gain": [float(g) for g in gain],
                                "offset": [float(o) for o in offset]}
            terms = [data_term(matches, pair_weight, rest, nodes_of, weights_of, graph.num_nodes,
                               params.point_to_plane_weight, params.point_to_point_weight, extra)]
            if landmarks is not None and lm_weight > 0:
                terms.append(landmark_term(landmarks, src, graph, lm_weight))
            if guides is not None:
                terms.append(landmark_term((guides.source_index, guides.points), src, graph, guide_weight))
            edge_weights = None
            if robust_arap and stiffness <= ROBUST_ARAP_MAX_STIFFNESS * (1 + 1e-9):
                edge_weights = arap_edge_weights(arap_edge_mismatch(graph.edges, transforms),
                                                 params.arap_robust_strain, graph.spacing)
            terms += regularizer_terms(params.regularizer, graph, stiffness, rigidities[stage], edge_weights)
            before = transforms.translations
            transforms, _, energy = lm_step(terms, transforms, state, solve=factors.stage(stage))
            motion = float(np.abs(transforms.translations - before).max(initial=0.0))
            history.append(energy)
            iterations += 1
            done = level + (stage + (it + 1) / params.max_iterations) / len(schedule)
            fraction = RIGID_DONE + DEFORM_SPAN * done / num_levels
            report(progress, Progress("deform", stage, len(schedule), it + 1, energy, min(fraction, DEFORM_END),
                                      level=level, num_levels=num_levels))
            settled = previous is not None and abs(previous - energy) <= params.tolerance * max(previous, 1e-300)
            if settled or (it > 0 and motion <= params.motion_tolerance):
                converged = True
                break
            previous = energy
        if params.landmark_decay:
            lm_weight *= 0.5
        guide_weight *= 0.5
    timings.update(state.timings)
    return Solve(transforms, history, iterations, converged, timings, color_report)


def _color_pairs(field_t, tgt: PreparedTarget, matches, pair_weight, src_values, transforms, rest, nodes_of,
                 weights_of, params: RegistrationParams, gain, offset):
    """The photometric term's inputs for this step's matches: ((source colors after gain and offset (P, C), their
    color residuals (P, C), the pair weights (P,)), gain, offset). The gain and offset
    are estimated at a stage's first step (gain None) from the kept pairs, then kept for the stage."""
    values = src_values[matches.source_index]
    kept = pair_weight > 0
    if gain is None:
        channels = values.shape[1]
        gain, offset = np.ones(channels), np.zeros(channels)
        if params.color_normalize and kept.sum() >= 10:
            gain, offset = gain_offset(values[kept], field_t.values[matches.target_index[kept]])
    corrected = gain * values + offset
    i = matches.source_index
    moved = transforms.apply(rest[i], nodes_of[i], weights_of[i])
    resid = color_residuals(field_t, tgt.points, matches.target_index, corrected, moved)
    return (corrected, resid, pair_weight), gain, offset
