"""solver.register_sequence: a template tracked through the frames of an animation, then refined jointly.

The stages, in turn: the inputs checked (inputs.py), the template chosen (template.py: given, frame 0, or an
urshape), frame 0 registered (first_frame.py), frames 1 .. T-1 tracked (tracker.py), all frames refined jointly
(refine.py), then again with the elastic model where the shape stretches (elastic.py; a stretching shape is then
tracked again), the template refitted to all frames (fuse.py, without a template given), a point-cloud template
meshed (solver.meshing), and the result assembled
(assemble.py); the photometric term runs in the fits when the template and all frames carry colors (color.py).
The timings report each stage's wall time under its name
(validate, urshape, first_frame, tracking, refine, stretch and retrack when they ran, fuse when fused, mesh when
meshed, finalize) and process time as cpu_first_frame (everything up to frame 0's registration), cpu_tracking,
cpu_refine, cpu_stretch and cpu_retrack when they ran, cpu_fuse when fused, cpu_mesh when meshed, and cpu_total.
"""
from __future__ import annotations

import operator
from functools import partial

import numpy as np

from ..geometry import Surface
from ..graph import DeformationGraph
from ..meshing import MeshingError, mesh_from_points
from ..params import coerce_params
from ..progress import report
from ..source import PreparedSource
from ..spatial import KDTree, query_workers
from ..timings import Timings
from .assemble import frame_results, sequence_result
from .color import with_sequence_colors
from .elastic import RETRACK_POSE_SHARE, AffineSequenceTransforms, frames_coverage, stretch_sequence
from .first_frame import FirstFrame, register_first_frame
from .fuse import refit_source
from .inputs import check_request, frame_surfaces
from .noise import NOISE_CLEAN
from .parallel import thread_budget
from .params import SequenceParams
from .prepared import PreparedSequence
from .progress import as_retrack, as_urshape, finalized, fusing, refine_passes, stretch_passes
from .refine import Refinement, refine
from .result import SequenceResult
from .template import choose_template
from .tracker import Tracker, track_frames
from .tracking import DataSample
from .trajectory import SequenceTransforms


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
    with thread_budget(_thread_count(threads)):   # None: the budget already in force (a grown urshape's tracking)
        return _register_sequence(template, frames, params, landmarks, progress, _template_is_frame0)


def _register_sequence(template, frames, params, landmarks, progress, template_is_frame0: bool) -> SequenceResult:
    params = coerce_params(params, SequenceParams)
    timings = Timings()
    with timings.cpu("cpu_total"):
        with timings.cpu("cpu_first_frame"):
            with timings.stage("validate"):
                surfaces = frame_surfaces(frames)
                check_request(template, surfaces, params, landmarks)
            with timings.stage("urshape"):
                track = partial(_track_template, surfaces=surfaces, params=params, progress=progress)
                chosen = choose_template(template, surfaces, params, track, progress, template_is_frame0)
                params = with_sequence_colors(params, chosen.surface, surfaces)
            with timings.stage("first_frame"):
                prepared = PreparedSequence(chosen.surface, surfaces, landmarks, params)
                first = register_first_frame(prepared, params.registration, chosen.in_frame0_pose, progress)
        with timings.cpu("cpu_tracking"), timings.stage("tracking"):
            tracker = Tracker(first.source, first.graph, params, prepared.landmarks, first.target, first.transforms,
                              first.iterations, prepared.num_frames, measure_on_frame1=chosen.holds_frame0)
            track_frames(tracker, prepared.target, prepared.num_frames, progress)
        timings.update(tracker.counts())
        with timings.cpu("cpu_refine"), timings.stage("refine"):
            refinement = _refine_jointly(prepared, first, tracker, progress)
            timings.update(refinement.timings)
        stretch = None
        if _stretches(params, refinement, prepared.num_frames):
            with timings.cpu("cpu_stretch"), timings.stage("stretch"):
                refinement, stretch = _stretch_jointly(prepared, first, tracker, refinement, progress)
                timings.update(refinement.timings)
            if _retracks(params, stretch):
                with timings.cpu("cpu_retrack"), timings.stage("retrack"):
                    tracker, refinement, stretch = _retrack(prepared, first, params, chosen.holds_frame0, tracker,
                                                            refinement, stretch, progress)
        fused = None
        if _fuses(params, template, prepared.num_frames, tracker.noise):
            report(progress, fusing(prepared.num_frames, _last_energy(refinement)))
            with timings.cpu("cpu_fuse"), timings.stage("fuse"):
                fused, refinement = _fuse_template(prepared, first, tracker, refinement, progress)
        mesh = None
        if _meshes(params, template, chosen.surface):
            with timings.cpu("cpu_mesh"), timings.stage("mesh"):
                mesh = _template_mesh(first.source if fused is None else fused, first.graph,
                                      refinement.transforms.frames)
        with timings.stage("finalize"):
            results = frame_results(prepared, first, tracker, refinement, fused)
    report(progress, finalized(prepared.num_frames, _last_energy(refinement)))
    return sequence_result(chosen, prepared, first, tracker, refinement, results, dict(timings), fused, stretch,
                           mesh)


def _last_energy(refinement: Refinement) -> float:
    return refinement.history[-1] if refinement.history else float("nan")


def _refine_jointly(prepared: PreparedSequence, first: FirstFrame, tracker: Tracker, progress,
                    source: PreparedSource | None = None, start: SequenceTransforms | None = None) -> Refinement:
    """The joint refinement of the tracked frames (refine.py), on refine_data_points when set apart from the
    tracking's; without refinement passes (or with one frame), the tracking as it is. source / start: another
    template (the fused one, on the same graph) and the transforms to start from (default: the tracked ones)."""
    params, count = tracker.params, prepared.num_frames
    tracked = SequenceTransforms(tracker.transforms) if start is None else start
    if params.refine_iterations <= 0 or count <= 1:
        return Refinement(tracked, [], {}, tracker.terms)
    if isinstance(tracked, AffineSequenceTransforms):          # fuse_rounds after a kept stretch refinement
        return _stretch_jointly(prepared, first, tracker, Refinement(tracked, [], {}, tracker.terms), progress,
                                source, always=True)[0]
    landmarks = [prepared.landmarks(i) for i in range(count)]
    return refine(tracked, _refinement_sample(first, tracker, source), source or first.source, tracker.targets,
                  first.graph, params, landmarks, refine_passes(progress, count, params.refine_iterations),
                  tracker.last_factor())


def _refinement_sample(first: FirstFrame, tracker: Tracker, source: PreparedSource | None = None) -> DataSample:
    """The template points of the refinement's data terms: the tracking's, or refine_data_points of them, or of
    another template (`source`, the fused one, on the same graph)."""
    params = tracker.params
    if source is not None:
        return DataSample(source, first.graph, params.refine_data_points or params.tracking_data_points)
    if params.refine_data_points is not None and params.refine_data_points != params.tracking_data_points:
        return DataSample(first.source, first.graph, params.refine_data_points)
    return tracker.sample


def _stretches(params: SequenceParams, refinement: Refinement, count: int) -> bool:
    """Whether the stretch refinement runs (SequenceParams.refine_stretch): after a joint refinement that ran."""
    return params.refine_stretch != "off" and count > 1 and bool(refinement.history)


def _retracks(params: SequenceParams, stretch: dict | None) -> bool:
    """Whether a stretching shape is tracked again (elastic.RETRACK_POSE_SHARE): after an elastic motion kept by
    refine_stretch 'auto', from a pose_stiffness_share below that."""
    return (params.refine_stretch == "auto" and stretch is not None and stretch.get("kept") == "elastic"
            and params.pose_stiffness_share < RETRACK_POSE_SHARE)


def _retrack(prepared: PreparedSequence, first: FirstFrame, params: SequenceParams, holds_frame0: bool,
             tracker: Tracker, refinement: Refinement, stretch: dict, progress) -> tuple[Tracker, Refinement, dict]:
    """Frames 1 .. T-1 tracked again from frame 0's fit with `params` but pose_stiffness_share RETRACK_POSE_SHARE (on
    the targets already prepared; the frame stiffness chosen from the noise again), refined and stretched again;
    the tracker, refinement and stretch report of whichever final motion covers the frames better
    (elastic.frames_coverage), the report's retrack entry saying which."""
    again_params = params.model_copy(update={"pose_stiffness_share": RETRACK_POSE_SHARE})
    inner = as_retrack(progress)
    again = Tracker(first.source, first.graph, again_params, prepared.landmarks, first.target, first.transforms,
                    first.iterations, prepared.num_frames, measure_on_frame1=holds_frame0)
    track_frames(again, lambda i: tracker.targets[i], prepared.num_frames, inner)
    refined = _refine_jointly(prepared, first, again, inner)
    stretched, again_report = _stretch_jointly(prepared, first, again, refined, inner)
    score_first, score_again = frames_coverage(first.source, first.graph, tracker.targets,
                                               [refinement.transforms, stretched.transforms])
    keep = bool(score_again < score_first)
    retrack = {"kept": keep, "pose_stiffness_share": RETRACK_POSE_SHARE, "score_first": float(score_first),
               "score_again": float(score_again), "stretch": again_report}
    if keep:
        return again, stretched, {**stretch, "retrack": retrack}
    return tracker, refinement, {**stretch, "retrack": retrack}


def _stretch_jointly(prepared: PreparedSequence, first: FirstFrame, tracker: Tracker, refinement: Refinement,
                     progress, source: PreparedSource | None = None, always: bool = False) -> tuple[Refinement, dict]:
    """The stretch refinement (elastic.stretch_sequence) after the joint one; always: kept whatever it scores."""
    params = tracker.params
    if always:
        params = params.model_copy(update={"refine_stretch": "on"})
    landmarks = [prepared.landmarks(i) for i in range(prepared.num_frames)]
    return stretch_sequence(refinement, _refinement_sample(first, tracker, source), source or first.source,
                            tracker.targets, first.graph, params, landmarks,
                            stretch_passes(progress, prepared.num_frames, params.stretch_passes))


def _fuses(params: SequenceParams, template, count: int, noise: float) -> bool:
    """Whether the template is refitted to all frames (SequenceParams.fuse_template; 'auto': when none is given and
    the frames' measured noise σ (solver units, NaN when not measured) is above noise.NOISE_CLEAN: on clean frames the
    plane fits' bias at curved parts costs more than the noise they remove)."""
    if count < 2 or params.fuse_template == "off":
        return False
    return params.fuse_template == "on" or (template is None and bool(noise > NOISE_CLEAN))


def _meshes(params: SequenceParams, template, used: Surface) -> bool:
    """Whether the template used is meshed (SequenceParams.mesh_template; 'auto': none given, and the one used, frame
    0 or an urshape, has no faces)."""
    if used.faces is not None or params.mesh_template == "off":
        return False
    return params.mesh_template == "on" or template is None


def _template_mesh(source: PreparedSource, graph: DeformationGraph, frames: list) -> tuple | str:
    """(vertices (V, 3), faces (F, 3), the vertices in every frame (T, V, 3)), solver units: a mesh through the
    template's points and normals (solver.meshing), deformed by each frame's node transforms `frames` with the
    blend nodes and weights of each vertex's nearest template point; the MeshingError's message when its points
    give no surface (too few, too sparse, a far outlier)."""
    try:
        vertices, faces = mesh_from_points(source.points, source.normals)
    except MeshingError as exc:
        return str(exc)
    _, nearest = KDTree(source.points).query(vertices, k=1, workers=query_workers(len(vertices)))
    nodes, weights = graph.point_nodes[nearest], graph.point_weights[nearest]
    return vertices, faces, np.stack([t.apply(vertices, nodes, weights) for t in frames])


def _fuse_template(prepared: PreparedSequence, first: FirstFrame, tracker: Tracker, refinement: Refinement,
                   progress) -> tuple[PreparedSource, Refinement]:
    """The template refitted to all frames at the refined motion (fuse.refit_source), fuse_rounds times, the
    refinement run again on the fused template between rounds: the fused template (solver units, frame 0's rigid
    pre-alignment applied) and the last refinement (its timings added up over the runs)."""
    params = tracker.params
    neighbors = params.registration.normal_neighbors
    fused = refit_source(first.source, first.graph, refinement.transforms.frames, tracker.targets, neighbors)
    for _ in range(params.fuse_rounds - 1):
        again = _refine_jointly(prepared, first, tracker, progress, fused, refinement.transforms)
        timings = {k: refinement.timings.get(k, 0) + v for k, v in again.timings.items()}
        refinement = Refinement(again.transforms, refinement.history + again.history, timings, again.terms)
        fused = refit_source(fused, first.graph, refinement.transforms.frames, tracker.targets, neighbors)
    return fused, refinement


def _track_template(template: Surface, surfaces: list[Surface], params: SequenceParams, progress) -> list[np.ndarray]:
    """The template's vertices deformed into every frame (caller units): register_sequence, tracking only (no
    refinement), for growing an urshape (urshape.grow_urshape); its progress reported as stage "urshape" (frame: the
    frame tracked)."""
    tracking = params.model_copy(update={"urshape": False, "refine_iterations": 0, "keep_tracking": False,
                                         "mesh_template": "off"})
    # the template holds frame 0's points: the noise is measured on frame 1's fit, as without a template
    result = register_sequence(template, surfaces, tracking, progress=as_urshape(progress),
                               _template_is_frame0=True)
    return [f.vertices for f in result.frames]


def _thread_count(threads) -> int | None:
    """register_sequence's `threads`: None, or a whole number >= 1 (numpy integers too; not a bool). Raises
    ValueError."""
    if threads is None:
        return None
    try:
        count = None if isinstance(threads, bool) else operator.index(threads)
    except TypeError:
        count = None
    if count is None or count < 1:
        raise ValueError(f"threads: expected a whole number >= 1 or None, got {threads!r}")
    return count
