"""The public entry point: validate, normalize, pre-align rigidly, deform, report.

Deformable ICP (the seeds' algorithm): start from f = id after a rigid pre-alignment,
then, for each stiffness λ from stiff to soft, alternate

    1. correspondences for the current f (closest points, robustly filtered),
    2. one Levenberg-Marquardt step on E(f) = E_match(f) + λ E_reg(f) (+ landmarks),
       E_reg the chosen deformation model (ARAP, elastic or TPS: solver.regularizers),

until the relative energy change falls below the tolerance.

Everything runs in a normalized frame (source bounding-box centre at the origin, source
diagonal 1), so lengths in the parameters are fractions of the diagonal.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .spatial import query_workers

from .correspondence import Matches, backward_matches, closest_on_target, forward_matches
from .deformation import NodeTransforms
from .energies import PointPairTerm
from .energies.arap import arap_edge_mismatch
from .errors import InvalidGeometryError, InvalidLandmarksError
from .geodesic_match import ANCHOR_CANDIDATES, GeodesicMatches, geodesic_matches, geodesic_sides, spread_sample
from .gauss_newton import LMState, lm_step
from .reused_factor import StageFactors
from .geometry import MAX_COORDINATE, Surface, as_surface
from .graph import DeformationGraph, build_graph, per_point_graph
from .normals import mesh_boundary_vertices, mesh_vertex_normals, point_cloud_normals
from .params import RegistrationParams, coerce_params
from .prealign import rigid_icp
from .regularizers import initial_transforms, regularizer_terms
from .robust import arap_edge_weights, kernel_scales, kernel_weights
from .result import Progress, RegistrationResult
from .target import PreparedTarget, point_cloud_inliers, prepare_target, thin


COARSEST_NODES = 12
"""A coarse level with fewer nodes than this is skipped: it could not follow the shape."""


@dataclass(frozen=True)
class _Frame:
    """x_solver = (x - center) / scale."""

    center: np.ndarray
    scale: float

    def to(self, x: np.ndarray) -> np.ndarray:
        return (x - self.center) / self.scale

    def back(self, x: np.ndarray) -> np.ndarray:
        return x * self.scale + self.center


OUTLIER_FRAME_RATIO = 1.5
"""solver_frame: a point cloud whose bounding-box diagonal is over this x that of its inliers is sized by them."""


def solver_frame(surface: Surface, normal_neighbors: int) -> _Frame:
    """The solver units of a source or template: its bounding box centred at 0 with diagonal 1. A point cloud with
    gross outliers (solver.target.point_cloud_inliers; they make the diagonal over OUTLIER_FRAME_RATIO x its
    inliers') is sized by its inliers, so the relative settings (node spacing, match distances) keep their meaning
    (measured: 3 points 100 units off a 3-unit bar left a sequence 2 graph nodes and 1-4 % errors)."""
    frame = _Frame(center=surface.bounds.mean(axis=0), scale=surface.diagonal)
    if surface.is_mesh:
        return frame
    inliers = surface.vertices[point_cloud_inliers(surface, normal_neighbors)]
    low, high = inliers.min(axis=0), inliers.max(axis=0)
    diagonal = float(np.linalg.norm(high - low))
    if diagonal > 0 and frame.scale > OUTLIER_FRAME_RATIO * diagonal:
        return _Frame(center=(low + high) / 2, scale=diagonal)
    return frame


@dataclass(frozen=True)
class _Source:
    """The source in solver units: points (N, 3), normals (N, 3), boundary (N,), sample spacing."""

    points: np.ndarray
    faces: np.ndarray | None
    normals: np.ndarray
    boundary: np.ndarray
    spacing: float


def register(source, target, params: RegistrationParams | dict | None = None,
             landmarks=None, progress=None) -> RegistrationResult:
    """Deform `source` onto `target`.

    source, target : trimesh.Trimesh, trimesh.PointCloud, Surface or (N, 3) array
    params         : RegistrationParams (or a dict of its fields); defaults when None
    landmarks      : (source_vertex_indices (L,), target_points (L, 3)) or None
    progress       : callable(Progress) after each step; an exception it raises stops the solve
    """
    params = coerce_params(params, RegistrationParams)
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    src_surface = as_surface(source, name="source")
    tgt_surface = as_surface(target, name="target")
    lm_index, lm_points = _check_landmarks(landmarks, len(src_surface.vertices))

    frame = solver_frame(src_surface, params.normal_neighbors)
    tgt = prepare_target(Surface(frame.to(tgt_surface.vertices), tgt_surface.faces), params.normal_neighbors,
                         params.max_target_points)
    src = _prepare_source(Surface(frame.to(src_surface.vertices), src_surface.faces), params.normal_neighbors)
    lm_points = frame.to(lm_points) if lm_points is not None else None
    landmarks_n = (lm_index, lm_points) if lm_points is not None else None
    clock = _lap(timings, "prepare", clock)

    global_on = params.global_matching
    first_progress = _scaled(progress, 0.0, 0.7 if global_on else 1.0)
    rot, trans = np.eye(3), np.zeros(3)
    if params.rigid_prealign and params.rigid_iterations > 0:
        rot, trans, _ = rigid_icp(src.points, tgt, params.rigid_iterations, landmarks_n, params.landmark_weight)
        _report(first_progress, Progress("rigid", 0, params.stiffness_stages, 0, float("nan"), 0.05))
    points = src.points @ rot.T + trans
    normals = src.normals @ rot.T
    src = _Source(points, src.faces, normals, src.boundary, src.spacing)
    _orient_target_like_source(tgt, src)
    clock = _lap(timings, "rigid", clock)

    graphs = _graph_levels(src, params)
    clock = _lap(timings, "graph", clock)

    solve = _solve(src, tgt, graphs, landmarks_n, None, params, first_progress)
    timings.update(solve.timings)
    clock = _lap(timings, "deform", clock)
    global_report: dict = {}
    if global_on:
        solve, global_report = _global_pass(src, tgt, graphs, landmarks_n, params, solve,
                                            _scaled(progress, 0.7, 0.99))
        timings.update(solve.timings)  # adds the guided solve's phases as guided_*
        clock = _lap(timings, "global", clock)
    transforms, history, iterations, converged = solve.transforms, solve.history, solve.iterations, solve.converged
    graph = graphs[-1]

    deformed = transforms.apply(src.points, graph.point_nodes, graph.point_weights)
    deformed_normals = transforms.rotate_normals(src.normals, graph.point_nodes, graph.point_weights)
    spacing = max(src.spacing, tgt.spacing)
    final = forward_matches(tgt, np.arange(len(deformed)), deformed, deformed_normals, params, spacing,
                            cKDTree(deformed) if params.reject_many_to_one else None)
    _lap(timings, "finalize", clock)
    _report(progress, Progress("finalize", params.stiffness_stages - 1, params.stiffness_stages,
                               iterations, history[-1] if history else float("nan"), 1.0))

    rigid = np.diag([1.0, 1.0, 1.0, 1.0])
    # solver frame: x' = R (x - c)/s + t  =>  in caller units x ↦ R x + (s t + c - R c)
    rigid[:3, :3] = rot
    rigid[:3, 3] = frame.scale * trans + frame.center - rot @ frame.center
    return RegistrationResult(
        vertices=frame.back(deformed),
        target_points=frame.back(final.points),
        weights=final.weights,
        energy_history=history,
        iterations=iterations,
        converged=converged,
        timings=timings,
        rigid_transform=rigid,
        num_nodes=graph.num_nodes,
        node_positions=frame.back(transforms.nodes + transforms.translations),
        global_matching=global_report,
    )


def _graph_levels(src: _Source, params: RegistrationParams) -> list[DeformationGraph]:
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


def _level_schedule(params: RegistrationParams, level: int, num_levels: int) -> list[float]:
    """Stiffness per stage on one level: a coarse level runs the stiff half of the schedule (it only finds
    the large motion), the finest graph all of it, and a per-vertex refinement level the softest stage."""
    schedule = params.stiffness_schedule()
    finest_graph = num_levels - 1 - (params.per_point == "refine")
    if level > finest_graph:
        return schedule[-1:]
    if level < finest_graph:
        return schedule[: max(1, (len(schedule) + 1) // 2)]
    return schedule


@dataclass(frozen=True)
class _Solve:
    """One deformable-ICP run over all graph levels: final transforms (on the finest graph) and statistics."""

    transforms: NodeTransforms
    history: list[float]
    iterations: int
    converged: bool
    timings: dict[str, float]


def _solve(src: _Source, tgt: PreparedTarget, graphs: list[DeformationGraph], landmarks, guides,
           params: RegistrationParams, progress) -> _Solve:
    """Deformable ICP from f = id on every graph level, coarse to fine (guides: see _deform)."""
    transforms = initial_transforms(params.regularizer, graphs[0].nodes)
    history: list[float] = []
    iterations, converged = 0, False
    timings: dict[str, float] = {}
    for level, graph in enumerate(graphs):
        if level > 0:  # carry the coarser level's deformation onto this graph's nodes
            coarse = graphs[level - 1]
            transforms = transforms.resampled(graph.nodes, coarse.point_nodes[graph.node_index],
                                              coarse.point_weights[graph.node_index])
        transforms, level_history, steps, converged, level_times = _deform(
            src, tgt, graph, transforms, landmarks, params, progress, level, len(graphs),
            schedule=_level_schedule(params, level, len(graphs)), guides=guides)
        history += level_history
        iterations += steps
        for key, value in level_times.items():
            timings[key] = timings.get(key, 0.0) + value
    return _Solve(transforms, history, iterations, converged, timings)


def _global_pass(src: _Source, tgt: PreparedTarget, graphs: list[DeformationGraph], landmarks,
                 params: RegistrationParams, first: _Solve, progress) -> tuple[_Solve, dict]:
    """Check `first` against geodesic matches; where they disagree, solve again guided by them.

    Returns the solve kept and a report: anchors, guides (sampled points that found a geodesic match),
    disagreement (the share of the sampled points whose geodesic match lies over DISAGREEMENT_DISTANCE
    from where `first` put them), guided_solve, kept ("first" or "guided"), and, when the guided solve
    ran, its steps and the two coverage scores (_coverage_score).
    """
    graph = graphs[-1]
    deformed = first.transforms.apply(src.points, graph.point_nodes, graph.point_weights)
    guides, samples = _geodesic_guides(src, tgt, deformed, params)
    report: dict = {"anchors": guides.anchors, "guides": int(len(guides.source_index)), "disagreement": 0.0,
                    "guided_solve": False, "kept": "first"}
    if len(guides.source_index) == 0:
        return first, report
    off = int(np.sum(np.linalg.norm(deformed[guides.source_index] - guides.points, axis=1) > DISAGREEMENT_DISTANCE))
    report["disagreement"] = off / samples
    if off < max(MIN_DISAGREEING, DISAGREEMENT_SHARE * samples):
        return first, report
    polish = params.guided_polish_stages > 0
    second = _solve(src, tgt, graphs, landmarks, (guides.source_index, guides.points), params,
                    _scaled(progress, 0.0, 0.85) if polish else progress)
    if polish:
        guided_steps = second.iterations
        second = _polish(src, tgt, graphs, landmarks, params, second, _scaled(progress, 0.85, 1.0))
        report["polish_iterations"] = second.iterations - guided_steps
    surface = _SurfaceSample.of(src.faces)
    score_first = _coverage_score(surface.points(deformed), tgt)
    score_second = _coverage_score(surface.points(second.transforms.apply(src.points, graph.point_nodes,
                                                                          graph.point_weights)), tgt)
    report.update(guided_solve=True, guided_iterations=second.iterations, score_first=score_first,
                  score_guided=score_second)
    timings = dict(first.timings)
    for key, value in second.timings.items():
        timings["guided_" + key] = value
    kept = second if score_second < GUIDED_MARGIN * score_first else first
    report["kept"] = "guided" if kept is second else "first"
    return _Solve(kept.transforms, kept.history, kept.iterations, kept.converged, timings), report


def _polish(src: _Source, tgt: PreparedTarget, graphs: list[DeformationGraph], landmarks,
            params: RegistrationParams, guided: _Solve, progress) -> _Solve:
    """The softest params.guided_polish_stages stages of the finest graph's schedule again, from the guided solve's
    result and without its guides: they fixed the large-scale mistake (a limb on the wrong target part), but each
    is ~2 % off, and even at the weight they end with (halved every stage) they pull the surface off the data."""
    level = len(graphs) - 1
    schedule = _level_schedule(params, level, len(graphs))[-params.guided_polish_stages:]
    transforms, history, steps, converged, times = _deform(src, tgt, graphs[level], guided.transforms, landmarks,
                                                           params, progress, level, len(graphs), schedule=schedule)
    timings = dict(guided.timings)
    for key, value in times.items():
        timings["polish_" + key] = value
    return _Solve(transforms, guided.history + history, guided.iterations + steps, converged, timings)


ROBUST_ARAP_MAX_STIFFNESS = 1.0
"""Robust ARAP (RegistrationParams.arap_robust_strain) reweights the edges only in stages this soft or softer:
the stiff stages find the large motion with plain least squares, where a robust regularizer let wrong early
matches fold a limb (measured, all stages robust: FAUST 000-007 with landmarks 0.90 -> 2.55 %, the cropped
elbow bar 0.98 -> 1.78 %; from stiffness 1 on: 0.79 and 0.38 %)."""

DISAGREEMENT_DISTANCE = 0.1
"""A geodesic match this far (fraction of the source diagonal) from the registered position disagrees."""

DISAGREEMENT_SHARE = 0.02
MIN_DISAGREEING = 5
"""A guided solve runs when more than this share of the sampled points, and at least this many, disagree."""

GUIDE_SAMPLES = 200
"""Source points matched by geodesic descriptors (farthest-point sample)."""

GUIDE_WEIGHT = 0.1
"""Weight of the geodesic guides in the guided solve, relative to the data term; halved after every stage
(and, like the landmarks' weight, back at its start on each finer graph level)."""

RELIABLE_RESIDUAL = 0.01
"""A registered point is an anchor candidate when its match weight exceeds 1/2 and its residual is under this
(or twice the sample spacing, whichever is larger)."""

COVERAGE_CAP = 0.1
"""Distances are capped at this in the coverage score, so a few far outliers do not decide it."""

COVERAGE_SURFACE_SAMPLES = 20000
"""Points on a mesh source's triangles added to its vertices in the coverage score (uniform per triangle)."""

GUIDED_MARGIN = 0.8
"""The guided solve is kept when its coverage score is below this x the first solve's (measured: 0.3 on
the horse gallop's swapped legs, 0.6 on the elastic cow 2-8, 2 on a cropped crane where it is worse)."""


def _geodesic_guides(src: _Source, tgt: PreparedTarget, deformed: np.ndarray,
                     params: RegistrationParams) -> tuple[GeodesicMatches, int]:
    """Geodesic descriptor matches of up to GUIDE_SAMPLES spread source points, anchored on the reliable
    matches of `deformed` (N, 3); and the number of points sampled. No matches when fewer than
    ANCHOR_CANDIDATES points are reliable."""
    spacing = max(src.spacing, tgt.spacing)
    normals = np.zeros_like(deformed)  # anchors are judged by distance, weight and boundary, not by normals
    matches = forward_matches(tgt, np.arange(len(deformed)), deformed, normals,
                              params.model_copy(update={"max_normal_angle": 180.0}), spacing, None)
    residual = np.linalg.norm(deformed - matches.points, axis=1)
    reliable = (matches.weights > 0.5) & (residual < max(RELIABLE_RESIDUAL, 2 * spacing))
    usable = tgt.usable_index
    src_side, tgt_side = geodesic_sides(src.points, src.faces, tgt.points[usable],
                                        tgt.faces if len(usable) == len(tgt.points) else None)
    queries = spread_sample(src_side.points, GUIDE_SAMPLES)
    candidates = np.flatnonzero(reliable[src_side.index])  # positions in src_side
    if len(candidates) < ANCHOR_CANDIDATES:
        return GeodesicMatches(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), 0), len(queries)
    anchor_src = candidates[spread_sample(src_side.points[candidates], ANCHOR_CANDIDATES)]
    _, anchor_tgt = cKDTree(tgt_side.points).query(matches.points[src_side.index[anchor_src]], k=1)
    return geodesic_matches(src_side, tgt_side, anchor_src, anchor_tgt, queries), len(queries)


@dataclass(frozen=True)
class _SurfaceSample:
    """COVERAGE_SURFACE_SAMPLES fixed points on a mesh's triangles: face ids (S,) and barycentric weights (S, 3);
    none for a point cloud."""

    faces: np.ndarray | None
    face: np.ndarray | None = None
    bary: np.ndarray | None = None

    @classmethod
    def of(cls, faces: np.ndarray | None) -> "_SurfaceSample":
        if faces is None or not len(faces):
            return cls(None)
        rng = np.random.default_rng(0)
        return cls(faces, rng.integers(0, len(faces), COVERAGE_SURFACE_SAMPLES),
                   rng.dirichlet(np.ones(3), COVERAGE_SURFACE_SAMPLES))

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """The vertices (N, 3) followed by the sample points on the triangles they span."""
        if self.faces is None:
            return vertices
        return np.concatenate([vertices, np.einsum("sk,skd->sd", self.bary, vertices[self.faces[self.face]])])


def _coverage_score(surface: np.ndarray, tgt: PreparedTarget) -> float:
    """Mean distance (capped at COVERAGE_CAP) from the usable target points to the deformed source surface
    (points (P, 3): its vertices plus, for a mesh, fixed points on its triangles — _SurfaceSample — so a coarse
    source is not charged for its vertex spacing): a part left on the wrong target part leaves target points
    unexplained and raises it. The other direction is not counted: on a partial target the source has parts
    with no counterpart."""
    usable = tgt.usable_index[thin(len(tgt.usable_index), 20000)]
    backward, _ = cKDTree(surface).query(tgt.points[usable], k=1, workers=query_workers(len(usable)))
    return float(np.minimum(backward, COVERAGE_CAP).mean())


def _scaled(progress, low: float, high: float):
    """A progress callback mapping a pass's fraction in [0, 1] onto [low, high] of the whole solve."""
    if progress is None:
        return None

    def report(record: Progress) -> None:
        progress(Progress(record.stage, record.stage_index, record.num_stages, record.iteration, record.energy,
                          low + (high - low) * record.fraction))
    return report


def _deform(src: _Source, tgt: PreparedTarget, graph: DeformationGraph, transforms: NodeTransforms, landmarks,
            params: RegistrationParams, progress, level: int, num_levels: int, schedule: list[float],
            guides=None):
    """The stiff-to-soft deformable ICP loop on one graph, from `transforms`.

    schedule : stiffness per stage (_level_schedule: the stiff half on a coarse level)
    guides   : (source_indices (G,), target_points (G, 3)) soft landmarks of weight GUIDE_WEIGHT, halved after
               every stage, or None
    Returns transforms, energy history, steps, converged, timings.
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
    guide_weight = GUIDE_WEIGHT
    factors = StageFactors()
    robust_arap = params.regularizer == "arap" and params.arap_robust_strain is not None
    for stage, stiffness in enumerate(schedule):
        previous = None
        converged = False
        for it in range(params.max_iterations):
            t0 = time.perf_counter()
            matches, pair_weight = _match(transforms, rest, rest_normals, nodes_of, weights_of,
                                          src.boundary[data_idx], tgt, target_sample, params, spacing)
            if params.robust_kernel != "none":
                pair_weight = pair_weight * kernel_weights(
                    params.robust_kernel, _pair_distances(transforms, rest, nodes_of, weights_of, matches),
                    scales[stage])
            timings["correspondences"] += time.perf_counter() - t0
            terms = [_data_term(matches, pair_weight, rest, nodes_of, weights_of, graph.num_nodes, params)]
            if landmarks is not None and lm_weight > 0:
                terms.append(_landmark_term(landmarks, src, graph, lm_weight))
            if guides is not None:
                terms.append(_landmark_term(guides, src, graph, guide_weight))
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
            fraction = 0.05 + 0.9 * done / num_levels
            _report(progress, Progress("deform", stage, len(schedule), it, energy, min(fraction, 0.95)))
            settled = previous is not None and abs(previous - energy) <= params.tolerance * max(previous, 1e-300)
            if settled or (it > 0 and motion <= params.motion_tolerance):
                converged = True
                break
            previous = energy
        if params.landmark_decay:
            lm_weight *= 0.5
        guide_weight *= 0.5
    timings.update(state.timings)
    return transforms, history, iterations, converged, timings


def _match(transforms, rest, rest_normals, nodes_of, weights_of, boundary, tgt, target_sample, params, spacing,
           moved=None, helper=None):
    """Forward (and, when on, backward) matches of the data points (U, 3) at the current deformation.

    moved  : the deformed data points (U, 3), if already computed (transforms.apply(rest, nodes_of, weights_of))
    helper : an executor with .submit (solver.sequence.parallel.Helper): the backward matches on its thread while
             this one finds the forward ones (the same matches)
    Returns the matches, with source_index local to the data points, and per-pair weights
    (P,): the match weight over the number of queries, times symmetric_weight for backward pairs.
    """
    if moved is None:
        moved = transforms.apply(rest, nodes_of, weights_of)
    moved_normals = transforms.rotate_normals(rest_normals, nodes_of, weights_of)
    local = np.arange(len(rest))
    tree = cKDTree(moved)
    closest = closest_on_target(tgt, moved, params.surface_projection)
    symmetric = params.symmetric_weight > 0
    backward_args = (tgt, target_sample, local, moved, moved_normals, boundary, params, spacing, tree, closest[2])
    pending = helper.submit(backward_matches, *backward_args) if symmetric and helper is not None else None
    forward = forward_matches(tgt, local, moved, moved_normals, params, spacing, tree, closest)
    weight = forward.weights / max(len(local), 1)
    if not symmetric:
        return forward, weight
    backward = pending.result() if pending is not None else backward_matches(*backward_args)
    weight_back = backward.weights * params.symmetric_weight / max(len(target_sample), 1)
    return Matches.concatenate([forward, backward]), np.concatenate([weight, weight_back])


def _pair_distances(transforms, rest, nodes_of, weights_of, matches: Matches) -> np.ndarray:
    """(P,) distances ‖f(v) - c‖ of the matched pairs at the current deformation."""
    i = matches.source_index
    return np.linalg.norm(transforms.apply(rest[i], nodes_of[i], weights_of[i]) - matches.points, axis=1)


def _data_term(matches: Matches, pair_weight, rest, nodes_of, weights_of, num_nodes, params) -> PointPairTerm:
    """Point-to-plane plus point-to-point on the matches; pair_weight (P,) holds weight x normalization."""
    return PointPairTerm(rest, nodes_of, weights_of, matches.source_index, matches.points, matches.normals,
                         params.point_to_plane_weight * pair_weight, params.point_to_point_weight * pair_weight,
                         num_nodes)


def _landmark_term(landmarks, src: _Source, graph: DeformationGraph, weight: float):
    idx, pts = landmarks
    count = len(idx)
    return PointPairTerm(src.points[idx], graph.point_nodes[idx], graph.point_weights[idx], np.arange(count),
                         pts, np.zeros((count, 3)), np.zeros(count), np.full(count, weight / count), graph.num_nodes)


def _prepare_source(surface: Surface, normal_neighbors: int) -> _Source:
    pts = surface.vertices
    if surface.is_mesh:
        normals = mesh_vertex_normals(pts, surface.faces)
        boundary = mesh_boundary_vertices(len(pts), surface.faces)
        loose = np.linalg.norm(normals, axis=1) == 0
        if loose.any():
            loose_n, loose_b, _ = point_cloud_normals(pts, normal_neighbors)
            normals[loose] = loose_n[loose]
        edge = pts[surface.faces[:, [1, 2, 0]]] - pts[surface.faces]
        spacing = float(np.linalg.norm(edge, axis=2).mean())
    else:
        normals, boundary, knn = point_cloud_normals(pts, normal_neighbors)
        spacing = float(np.median(knn))
    return _Source(pts, surface.faces, normals, boundary, spacing)


def _orient_target_like_source(tgt: PreparedTarget, src: _Source) -> None:
    """Flip all target normals when most matches disagree: the two inputs use opposite conventions."""
    sample = thin(len(src.points), 5000)
    _, j = tgt.tree.query(src.points[sample], k=1, workers=query_workers(len(sample)))
    dots = np.einsum("ij,ij->i", src.normals[sample], tgt.normals[tgt.usable_index[j]])
    if np.sum(dots < 0) > 0.5 * len(dots):
        tgt.flip_normals()


def _check_landmarks(landmarks, num_source: int):
    if landmarks is None:
        return None, None
    try:
        idx, pts = landmarks
        idx = np.asarray(idx)
        pts = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidLandmarksError("landmarks must be (source_indices (L,), target_points (L, 3))") from exc
    if idx.ndim != 1 or pts.ndim != 2 or pts.shape != (len(idx), 3):
        raise InvalidLandmarksError(
            f"landmarks must be (L,) indices and (L, 3) points; got {idx.shape} and {pts.shape}")
    if len(idx) == 0:
        return None, None
    if not np.issubdtype(idx.dtype, np.integer):
        if not np.all(np.isfinite(idx)) or np.any(idx != np.round(idx)):
            raise InvalidLandmarksError("landmark source indices must be integers")
    idx = idx.astype(np.int64)
    if idx.min() < 0 or idx.max() >= num_source:
        raise InvalidLandmarksError(f"landmark source indices must lie in [0, {num_source - 1}]")
    if not np.isfinite(pts).all():
        raise InvalidLandmarksError("landmark target points must be finite")
    if np.abs(pts).max() > MAX_COORDINATE:
        raise InvalidLandmarksError(f"landmark target points must lie within ±{MAX_COORDINATE:.0e} (as geometry)")
    return idx, pts


def _report(progress, record: Progress) -> None:
    if progress is not None:
        progress(record)


def _lap(timings: dict, name: str, since: float) -> float:
    now = time.perf_counter()
    timings[name] = timings.get(name, 0.0) + now - since
    return now

