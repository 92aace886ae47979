"""solver.register_sequence: a template tracked through the frames of an animation, then refined jointly."""
from __future__ import annotations

import operator
import time
from functools import partial

import numpy as np
import trimesh

from ..energies import total_energy
from ..errors import InvalidGeometryError, InvalidLandmarksError
from ..geometry import Surface, as_surface
from ..global_matching import global_pass
from ..matching import final_matches
from ..params import coerce_params
from ..pipeline import graph_levels, solve_levels
from ..prealign import rigid_icp
from ..progress import pair_passes
from ..reused_factor import StageFactors
from ..source import check_landmarks, orient_target_like_source, prepare_source, solver_frame
from .noise import noise_measurable, residual_noise, stiffness_for_noise
from .parallel import Helper, Prefetch, frame_threads, map_frames, thread_budget
from .params import SequenceParams
from .refine import refine
from .result import FrameResult, SequenceProgress, SequenceResult
from .tracking import (
    DataSample,
    TargetCache,
    causal_priors,
    extrapolate,
    fit_frame,
    frame_terms,
    term_energies,
)
from .trajectory import SequenceTransforms, TrajectoryTerm
from .urshape import build_urshape, grow_urshape

TRACKING_FACTOR_SLOTS = 2
"""Cholesky factors the tracking keeps per stage (solver.reused_factor.ReusedFactor's slots)."""
REFIT_ENERGY_RATIO = 3.0
"""A tracked frame whose final energy exceeds this x the previous frame's is refit without extrapolation."""
REFIT_MIN_PROGRESS = 0.01
"""A tracked frame that used every step of its budget is also refit when its last step still lowered the energy
by at least this fraction (it was still converging from a poor extrapolated start). Noisy frames use every step
too, but their energy has levelled off, so they are not refit (measured: refitting every frame that used its
budget doubled the noisy crane's steps and took the noisy gallop from 1.18 to 1.55 %; with this test the gallop
goes from 0.69 to 0.54 % clean and 0.80 to 0.58 % cropped against no budget refit, noisy frames unchanged)."""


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
        def building(p):                    # the urshape's pair registrations: their steps, and a cancel
            progress(SequenceProgress("urshape", 0, len(surfaces), p.iteration, p.energy, 0.0))
        if params.urshape_method == "grown":
            tpl, origin = grow_urshape(surfaces, reg, lambda grown: _track_template(grown, surfaces, params, progress),
                                       progress=building if progress is not None else None)
        else:
            def merging(done, merges, p):
                progress(SequenceProgress("urshape", done, len(surfaces), p.iteration, p.energy, 0.0))
            tpl, origin = build_urshape(surfaces, reg, progress=merging if progress is not None else None)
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
    first_progress = None
    if progress is not None:
        def first_progress(p):
            progress(SequenceProgress("first", 0, count, p.iteration, p.energy, 0.1 * p.fraction))
    local_progress, global_progress = pair_passes(first_progress, reg.global_matching)
    first = solve_levels(src, targets[0], graphs, lm_of(0), None, reg, local_progress)
    first_global: dict = {}
    if reg.global_matching:  # the template may be in another pose than frame 0 (legs swapped past each other)
        first, first_global = global_pass(src, targets[0], graphs, lm_of(0), reg, first, global_progress)
    transforms, first_steps = first.transforms, first.iterations
    graph = graphs[-1]
    clock = _lap(timings, "first_frame", clock)
    timings["cpu_first_frame"] = time.process_time() - cpu_start

    # --- tracking ------------------------------------------------------------------------
    sample = DataSample(src, graph, params.tracking_data_points)
    tracked = [transforms]
    first_terms = frame_terms(transforms, sample, src, targets[0], graph, params, lm_of(0))
    # the noise of the frames, on frame 0's converged fit; when frame 0 is the template itself (its offsets are 0),
    # on frame 1's, by the tracking (_track)
    adapt = params.tracking_stiffness is None and params.noise_stiffness and count > 1
    frame0_is_template = template is None or _template_is_frame0
    noise = float("nan")
    if not frame0_is_template and noise_measurable(targets[0], graph):
        noise = residual_noise(first_terms[0], transforms)
        raised = _with_noise_stiffness(params, noise) if adapt else params
        if raised is not params:        # frame 0's terms (its reported energies) at the raised stiffness
            params = raised
            first_terms = frame_terms(transforms, sample, src, targets[0], graph, params, lm_of(0))
    final_terms = [first_terms]
    steps_per_frame = [first_steps]
    linear = StageFactors(slots=TRACKING_FACTOR_SLOTS)
    with Helper() as helper, Prefetch(target, count, start=1) as upcoming:
        tracked, targets, final_terms, steps_per_frame, refits, measured = _track(
            src, graph, sample, params, upcoming, helper, linear, lm_of, progress, tracked, targets, final_terms,
            steps_per_frame, count, frame0_is_template, adapt)
    if measured is not None:
        noise, raised = measured
        if raised is not params:
            params = raised
            # frames 0 and 1 were fit at stiffness_end: their last terms (the reported energies when there is no
            # refinement) at the raised stiffness, as every later frame's
            final_terms[0] = frame_terms(tracked[0], sample, src, targets[0], graph, params, lm_of(0))
            final_terms[1] = frame_terms(tracked[1], sample, src, targets[1], graph, params, lm_of(1),
                                         reference=tracked[0])
    clock = _lap(timings, "tracking", clock)
    timings["cpu_tracking"] = time.process_time() - cpu_start - timings["cpu_first_frame"]
    timings["tracking_refits"] = refits
    for key, value in linear.counts.items():
        timings["tracking_" + key] = value

    # --- global refinement -----------------------------------------------------------------
    seq = SequenceTransforms(tracked)
    lms = [lm_of(i) for i in range(count)]
    history: list[float] = []
    if params.refine_iterations > 0 and count > 1:
        def report(it, energy):
            if progress is not None:
                progress(SequenceProgress("refine", it, count, it + 1, energy,
                                          0.6 + 0.35 * (it + 1) / params.refine_iterations))
        refine_sample = sample
        if params.refine_data_points is not None and params.refine_data_points != params.tracking_data_points:
            refine_sample = DataSample(src, graph, params.refine_data_points)
        seq, history, refine_times, _, final_terms = refine(seq, refine_sample, src, targets, graph, params, lms, report,
                                                            linear.last_factor(params.frame_stiffness()))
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
    if progress is not None:
        progress(SequenceProgress("finalize", count - 1, count, 0, history[-1] if history else float("nan"), 1.0))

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
    def aligning(p: SequenceProgress) -> None:
        progress(SequenceProgress("urshape", p.frame, p.num_frames, p.iteration, p.energy, 0.0))

    tracking = params.model_copy(update={"urshape": False, "refine_iterations": 0, "keep_tracking": False})
    # the template holds frame 0's points: the noise is measured on frame 1's fit, as without a template
    result = register_sequence(template, surfaces, tracking, progress=aligning if progress is not None else None,
                               _template_is_frame0=True)
    return [f.vertices for f in result.frames]


def _with_noise_stiffness(params: SequenceParams, noise: float) -> SequenceParams:
    """params with the frame stiffness for frames of point-to-plane noise σ = `noise` (solver.sequence.noise); a
    copy by model_copy, which does not validate (the value is positive)."""
    stiffness = stiffness_for_noise(params.frame_stiffness(), noise)
    if stiffness == params.frame_stiffness():
        return params
    return params.model_copy(update={"tracking_stiffness": stiffness})


TEMPLATE_NOISE_SHARE = np.sqrt(0.5)
"""When frame 0 is the template, frame 1's offsets hold the noise of two noisy surfaces (the template's and frame
1's): σ is this x theirs. Empirical (were the two noises independent and simply added, it would be the exact
share; measured, the offsets' σ is only 0.9-1.2x one surface's, as nearest-neighbour matches pick the closer
noisy points), calibrated in solver.sequence.noise: λ 0.19-0.25 at 0.5 % noise, where a fixed 0.2 is the best of
0.1 / 0.2 / 0.3 / 0.6 on average over the crane, gallop and cow."""


def _track(src, graph, sample, params, upcoming, helper, linear, lm_of, progress, tracked, targets, final_terms,
           steps_per_frame, count, measure_on_frame1=False, adapt=False):
    """Frames 1 .. count-1, each from the ones before (targets from `upcoming`, a parallel.Prefetch).

    measure_on_frame1: when frame 0 is the template, the frames' noise is measured on frame 1's fit (with fresh
    matches at its result, as frame 0's), and with `adapt` the frame stiffness raised from frame 2 on (and for the
    refinement); the last returned value is then (σ, the params for the rest: the same object when not raised),
    else None."""
    last_energy = float("inf")
    refits = 0
    measured = None
    for i in range(1, count):
        tgt = upcoming.get(i)
        previous = tracked[-1]
        before = tracked[-2] if len(tracked) >= 2 else None
        start = extrapolate(previous, before) if params.extrapolate else previous.copy()
        moved = start.apply(src.points, graph.point_nodes, graph.point_weights)
        moved_n = start.rotate_normals(src.normals, graph.point_nodes, graph.point_weights)
        orient_target_like_source(tgt, moved, moved_n)
        priors = causal_priors(previous, before, params)
        fitted, history, steps, last_terms = fit_frame(start, sample, src, tgt, graph, priors, params, lm_of(i), linear,
                                                        previous, helper)
        # safeguard: the velocity extrapolation can feed a bad fit forward (measured: a bar bent over 50 frames
        # diverged at frame 40); when the fit ends well above the last frame's energy and frame t-1's pose is a
        # better start than the extrapolated one, or the fit uses every step and is still converging, refit from
        # frame t-1 itself and keep the lower energy. (A frame that only differs, e.g. cropped, also ends well
        # above the last frame's energy: the start test spares it the refit; measured on the cropped crane, the
        # refit from frame t-1 ended within 1 % of the first fit's energy in all 5 cropped frames.)
        budget = params.tracking_iterations * params.tracking_stages

        previous_is_better_start = partial(_lower_start, previous, start, sample, src, tgt, graph, priors, params,
                                           lm_of(i))
        if (params.extrapolate and before is not None
                and refit_needed(history, steps, budget, last_energy, previous_is_better_start)):
            alt = fit_frame(previous.copy(), sample, src, tgt, graph, priors, params, lm_of(i),
                            linear, previous, helper)
            if alt[1] and alt[1][-1] < history[-1]:
                fitted, history, steps, last_terms = alt
            refits += 1
        last_energy = history[-1] if history else last_energy
        targets.append(tgt)
        tracked.append(fitted)
        final_terms.append(last_terms[:len(last_terms) - len(priors)])
        steps_per_frame.append(steps)
        if measure_on_frame1 and i == 1 and noise_measurable(tgt, graph):
            data = frame_terms(fitted, sample, src, tgt, graph, params, lm_of(i))[0]
            noise = TEMPLATE_NOISE_SHARE * residual_noise(data, fitted)
            raised = _with_noise_stiffness(params, noise) if adapt else params
            if raised is not params:
                params = raised
                last_energy = float("inf")     # frame 1's energy is at the old stiffness: no refit test against it
            measured = (noise, params)
        if progress is not None:
            progress(SequenceProgress("track", i, count, steps, history[-1] if history else float("nan"),
                                      0.1 + 0.5 * i / max(count - 1, 1)))
    return tracked, targets, final_terms, steps_per_frame, refits, measured


def refit_needed(history: list[float], steps: int, budget: int, last_energy: float, previous_is_better_start) -> bool:
    """Whether a tracked frame is refit from frame t-1's pose: its fit used every step of the budget and was still
    converging (REFIT_MIN_PROGRESS), or it ended above REFIT_ENERGY_RATIO x the last frame's energy and
    previous_is_better_start() (called only then) says frame t-1's pose starts lower than the extrapolation."""
    if not history:
        return False
    if steps >= budget and len(history) >= 2 and history[-1] < (1.0 - REFIT_MIN_PROGRESS) * history[-2]:
        return True
    return history[-1] > REFIT_ENERGY_RATIO * last_energy and bool(previous_is_better_start())


def _lower_start(first, second, sample, src, tgt, graph, priors, params, landmarks) -> bool:
    """Whether a fit from `first` (frame t-1's pose, also the pose ARAP's reference) starts at a lower energy than
    one from `second`."""
    return (_start_energy(first, sample, src, tgt, graph, priors, params, landmarks, first)
            < _start_energy(second, sample, src, tgt, graph, priors, params, landmarks, first))


def _start_energy(transforms, sample, src, tgt, graph, priors, params, landmarks, reference) -> float:
    """The tracking energy of a frame at `transforms` with fresh matches (as a fit from there would start)."""
    terms = frame_terms(transforms, sample, src, tgt, graph, params, landmarks, params.tracking_schedule()[0],
                        reference) + priors
    return total_energy(terms, transforms)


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
