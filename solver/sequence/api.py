"""solver.register_sequence: a template tracked through the frames of an animation, then refined jointly."""
from __future__ import annotations

import operator
import time

import numpy as np
import trimesh

from ..errors import InvalidGeometryError, InvalidLandmarksError
from ..geometry import Surface, as_surface
from ..global_matching import global_pass
from ..matching import final_matches
from ..params import coerce_params
from ..pipeline import graph_levels, solve_levels
from ..prealign import rigid_icp
from ..progress import pair_passes, report
from ..source import check_landmarks, orient_target_like_source, prepare_source, solver_frame
from .parallel import frame_threads, map_frames, thread_budget
from .params import SequenceParams
from .progress import as_urshape, finalized, first_frame_steps, refine_passes, urshape_merges, urshape_steps
from .refine import refine
from .result import FrameResult, SequenceResult
from .tracker import Tracker, track_frames
from .tracking import DataSample, TargetCache, term_energies
from .trajectory import SequenceTransforms, TrajectoryTerm
from .urshape import build_urshape, grow_urshape


def register_sequence(template, frames, params: SequenceParams | dict | None = None, landmarks=None,
                      progress=None, *, threads: int | None = None, _template_is_frame0: bool = False
                      ) -> SequenceResult:
    """Deform `template` into every frame of `frames`.

    template  : trimesh.Trimesh, trimesh.PointCloud, Surface or (N, 3) array; None takes the first frame, or
                with params.urshape builds an urshape from all frames (in frame 0's pose; a point cloud once
                another frame added points)
    frames    : list of the same kinds (noisy, partial, any sizes), in time order
    params    : SequenceParams (or a dict of its fields); defaults when None
    landmarks : (template_vertex_indices (L,), points (T, L, 3)) with one row of target points per frame
                (a NaN row leaves that frame without landmarks), or None
    progress  : callable(SequenceProgress) after the urshape's steps, the first frame's steps, each tracked frame
                and each refinement pass; an exception it raises stops the solve
    threads   : threads the solve runs its own work on, KD-tree queries included (see parallel.thread_budget; the
                results are the same for any value); None: the budget in force (solver.threads.thread_budget), else
                up to 4 by the machine's cores. Pass max(1, cores // processes) when running several. numpy's BLAS
                threads are not counted: limit them with OPENBLAS_NUM_THREADS (the service does, SOLVER_BLAS_THREADS).
    """
    if threads is not None:
        try:
            count = None if isinstance(threads, bool) else operator.index(threads)     # numpy integers too
        except TypeError:
            count = None
        if count is None or count < 1:
            raise ValueError(f"threads: expected a whole number >= 1 or None, got {threads!r}")
        threads = count
    with thread_budget(threads):      # None: the budget already in force (a grown urshape's tracking runs)
        return _register_sequence(template, frames, params, landmarks, progress, _template_is_frame0)


def _register_sequence(template, frames, params, landmarks, progress, _template_is_frame0) -> SequenceResult:
    params = coerce_params(params, SequenceParams)
    reg = params.registration
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    cpu_start = time.process_time()
    if isinstance(frames, (trimesh.Trimesh, trimesh.PointCloud, Surface, str)) or (
            isinstance(frames, np.ndarray) and frames.ndim != 3):
        raise InvalidGeometryError(f"frames: a list of geometries (or a (T, N, 3) array), got one "
                                   f"{type(frames).__name__}" + (f" of shape {frames.shape}"
                                                                 if isinstance(frames, np.ndarray) else ""))
    frames = list(frames) if frames is not None else []
    if not frames:
        raise InvalidGeometryError("frames: a sequence needs at least one frame")
    seen: dict[int, Surface] = {}          # a frame listed many times (one object) is validated and held once
    surfaces = [seen[id(f)] if id(f) in seen else seen.setdefault(id(f), as_surface(f, name=f"frames[{i}]"))
                for i, f in enumerate(frames)]
    origin = None
    if template is not None and params.urshape:
        raise InvalidGeometryError("template: params.urshape builds the template from the frames; pass no template, "
                                   "or urshape=False")
    if landmarks is not None and params.urshape and len(surfaces) > 1:
        raise InvalidLandmarksError("landmarks index the template's vertices: they need a template (or the first "
                                    "frame as it), not an urshape")
    if template is None and landmarks is not None:     # checked before any work (the template is frame 0)
        _check_sequence_landmarks(landmarks, len(surfaces[0].vertices), len(surfaces))
    clock = _lap(timings, "validate", clock)
    if template is not None:
        tpl = as_surface(template, name="template")
    elif params.urshape and len(surfaces) > 1:
        if params.urshape_method == "grown":     # the urshape's pair registrations report their steps (and cancel)
            tpl, origin = grow_urshape(surfaces, reg, lambda grown: _track_template(grown, surfaces, params, progress),
                                       progress=urshape_steps(progress, len(surfaces)))
        else:
            tpl, origin = build_urshape(surfaces, reg, progress=urshape_merges(progress, len(surfaces)))
    else:
        tpl = surfaces[0]
    clock = _lap(timings, "urshape", clock)
    count = len(surfaces)
    lm_index, lm_points = _check_sequence_landmarks(landmarks, len(tpl.vertices), count)

    frame = solver_frame(tpl, reg.normal_neighbors)
    src = prepare_source(frame.surface(tpl), reg.normal_neighbors)

    cache = TargetCache(params)

    def target(i):
        return cache.prepare(frame.surface(surfaces[i]))

    def lm_of(i):
        if lm_points is None:
            return None
        ok = np.isfinite(lm_points[i]).all(axis=1)
        return (lm_index[ok], frame.to(lm_points[i][ok])) if ok.any() else None

    # --- frame 0: the full pair registration ------------------------------------------------
    targets = [target(0)]
    rot, trans = np.eye(3), np.zeros(3)
    # an urshape (or a template grown from frame 0, _template_is_frame0) is in frame 0's pose already. Onto a point
    # cloud, a rigid fit is pulled off by the parts frame 0 lacks (its boundary test does not reject their matches;
    # measured: 4 % of the diagonal on a bar missing 45 % in frame 0), so it is skipped; onto a mesh, whose boundary
    # rejects them, it moves little and is kept (measured on the benchmark's cow: 0.8°, 0.45 % of the diagonal, and
    # skipping it took the grown urshape's error 1.50 -> 2.56 %, the hierarchical 1.86 -> 2.06)
    skip_rigid = (origin is not None or _template_is_frame0) and not surfaces[0].is_mesh
    if reg.rigid_prealign and reg.rigid_iterations > 0 and not skip_rigid:
        rot, trans, _ = rigid_icp(src.points, targets[0], reg.rigid_iterations, lm_of(0), reg.landmark_weight)
    src = src.moved(rot, trans)
    orient_target_like_source(targets[0], src.points, src.normals)
    graphs = graph_levels(src, reg)
    local_progress, global_progress = pair_passes(first_frame_steps(progress, count), reg.global_matching)
    first = solve_levels(src, targets[0], graphs, lm_of(0), None, reg, local_progress)
    first_global: dict = {}
    if reg.global_matching:  # the template may be in another pose than frame 0 (legs swapped past each other)
        first, first_global = global_pass(src, targets[0], graphs, lm_of(0), reg, first, global_progress)
    transforms, first_steps = first.transforms, first.iterations
    graph = graphs[-1]
    clock = _lap(timings, "first_frame", clock)
    timings["cpu_first_frame"] = time.process_time() - cpu_start

    # --- tracking ------------------------------------------------------------------------
    tracker = Tracker(src, graph, params, lm_of, targets[0], transforms, first_steps, count,
                      measure_on_frame1=template is None or _template_is_frame0)
    track_frames(tracker, target, count, progress)
    params, targets, tracked = tracker.params, tracker.targets, tracker.transforms
    final_terms, steps_per_frame, noise, sample = tracker.terms, tracker.steps, tracker.noise, tracker.sample
    clock = _lap(timings, "tracking", clock)
    timings["cpu_tracking"] = time.process_time() - cpu_start - timings["cpu_first_frame"]
    timings.update(tracker.counts())

    # --- global refinement -----------------------------------------------------------------
    seq = SequenceTransforms(tracked)
    lms = [lm_of(i) for i in range(count)]
    history: list[float] = []
    if params.refine_iterations > 0 and count > 1:
        refine_sample = sample
        if params.refine_data_points is not None and params.refine_data_points != params.tracking_data_points:
            refine_sample = DataSample(src, graph, params.refine_data_points)
        seq, history, refine_times, _, final_terms = refine(seq, refine_sample, src, targets, graph, params, lms,
                                                            refine_passes(progress, count, params.refine_iterations),
                                                            tracker.last_factor())
        timings.update(refine_times)
    clock = _lap(timings, "refine", clock)
    timings["cpu_refine"] = time.process_time() - cpu_start - timings["cpu_first_frame"] - timings["cpu_tracking"]

    # --- results -------------------------------------------------------------------------
    trajectory = TrajectoryTerm(count, graph.num_nodes, params.acceleration_weight, params.velocity_weight)
    # energies at the final transforms, with each frame's last correspondences (of the refinement, or of tracking)
    traj_share = trajectory.per_frame_energy(seq)

    def frame_result(i, f, tgt) -> FrameResult:
        deformed, final = final_matches(src, tgt, graph, f, reg)
        energies = {**term_energies(final_terms[i], f), "trajectory": float(traj_share[i])}
        energies["total"] = float(sum(energies.values()))
        kept = None
        if params.keep_tracking:
            kept = frame.back(tracked[i].apply(src.points, graph.point_nodes, graph.point_weights))
        return FrameResult(vertices=frame.back(deformed), target_points=frame.back(final.points),
                           weights=final.weights, energies=energies, iterations=steps_per_frame[i],
                           tracked_vertices=kept)

    results = map_frames(frame_result, range(count), seq.frames, targets)
    _lap(timings, "finalize", clock)
    timings["cpu_total"] = time.process_time() - cpu_start
    report(progress, finalized(count, history[-1] if history else float("nan")))

    return SequenceResult(
        frames=results,
        node_trajectories=frame.back(seq.positions()),
        node_rest=frame.back(graph.nodes),
        template_vertices=tpl.vertices.copy(),
        template_faces=None if tpl.faces is None else tpl.faces.copy(),
        timings=timings,
        energy_history=history,
        rigid_transform=frame.rigid_back(rot, trans),
        template_origin=origin,
        first_frame_global_matching=first_global,
        frame_noise=noise * frame.scale,
        frame_stiffness=params.frame_stiffness(),
        threads=frame_threads(),
    )


def _track_template(template: Surface, surfaces: list[Surface], params: SequenceParams, progress) -> list[np.ndarray]:
    """The template's vertices deformed into every frame (caller units): register_sequence, tracking only (no
    refinement), for growing an urshape (urshape.grow_urshape); its progress reported as stage "urshape" (frame: the
    frame tracked)."""
    tracking = params.model_copy(update={"urshape": False, "refine_iterations": 0, "keep_tracking": False})
    # the template holds frame 0's points: the noise is measured on frame 1's fit, as without a template
    result = register_sequence(template, surfaces, tracking, progress=as_urshape(progress),
                               _template_is_frame0=True)
    return [f.vertices for f in result.frames]


def _check_sequence_landmarks(landmarks, num_template: int, num_frames: int):
    if landmarks is None:
        return None, None
    try:
        idx, pts = landmarks
        pts = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidLandmarksError("landmarks must be (template_indices (L,), points (T, L, 3))") from exc
    if pts.ndim != 3 or pts.shape[0] != num_frames or pts.shape[2] != 3:
        raise InvalidLandmarksError(f"landmark points must have shape (T={num_frames}, L, 3); got {pts.shape}")
    filled = np.where(np.isnan(pts), 0.0, pts)     # NaN: that landmark absent in that frame; ±inf is an error
    for t in range(num_frames):
        check_landmarks((idx, filled[t]), num_template)
    idx, _ = check_landmarks((idx, filled[0]), num_template)
    if idx is None:
        return None, None
    return idx, pts


def _lap(timings: dict, name: str, since: float) -> float:
    now = time.perf_counter()
    timings[name] = timings.get(name, 0.0) + now - since
    return now
