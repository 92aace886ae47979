"""The stretch refinement of a sequence: every frame again with affine nodes, their motion smooth in time.

After the ARAP refinement (refine.py), the sequence's node transforms become affine (12 unknowns per node,
solver.affine) and all frames are solved jointly once more:

    E = Σ_t [E_data,t + λ (E_cons,t + κ E_orth,t) (+ landmarks)]
        + α Σ_t ‖x(t+1) - 2x(t) + x(t-1)‖² / M + β Σ_t ‖x(t+1) - x(t)‖² / M

with E_cons + κ E_orth the pair registration's elastic model (solver.energies.elastic: neighbour consistency, and
‖AᵀA - I‖² at rigidity κ = registration.stretch_rigidity, so a stretch costs κ times what ARAP charges) at the frame
stiffness λ, and the trajectory terms on x_j(t) = (t_j(t), h vec A_j(t)): the translations as in refine.py, and the
matrices scaled by the graph spacing h (the motion of a point one spacing from its node). The joint solve with the
trajectory terms is what holds the stretch against one frame's noise and a cropped frame's missing part: an elastic
pass on each frame alone (measured, bench/SEQUENCES.md) stretched the cropped frames into their holes.

Whether the shape stretches is decided by the data, as for a pair (solver.stretch): the elastic motion is kept when
it explains the frames clearly better, by the coverage score of the global matching step summed over the frames
(solver.global_matching.coverage_scores), below STRETCH_MARGIN x the ARAP motion's. Its first pass shows whether
more passes can get there (FIRST_PASS_RATIO).
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from scipy import sparse

from ..affine import AFFINE_DOF, AffineNodeTransforms
from ..energies import AffineConsistencyTerm, OrthogonalityTerm
from ..gauss_newton import LMState
from ..global_matching import coverage_scores
from ..matching import landmark_term
from ..stretch import STRETCH_CG_TOLERANCE, STRETCH_MARGIN
from .joint import JointPreconditioner, joint_lm_step
from .parallel import map_frames
from .refine import Refinement, levelled_off
from .tracking import DEFORMATIONS_KEPT, frame_data_term
from .trajectory import FramesTerm, SequenceTransforms, TrajectoryTerm

FIRST_PASS_RATIO = 0.95
"""In refine_stretch 'auto', the elastic refinement goes on after its first pass only when that pass covers the frames
at least this much better than the ARAP motion (its score below this x ARAP's). Measured (bench/SEQUENCES.md): the
first pass's ratio is 0.47-0.87 where the elastic motion is kept in the end (clean and cropped cow, clean crane;
0.47-0.78 after 5 passes), 1.01-1.13 where it is not (noisy cow and crane, the gallop's variants), so on shapes that
do not stretch the check costs one pass."""

WINDOW_FRAMES = 3
"""In refine_stretch 'auto', before the joint elastic passes, one elastic pass on the last this many frames alone
(their own joint solve, from the ARAP motion) is scored against the ARAP motion on those frames; at FIRST_PASS_RATIO
or more nothing stretches there, and the joint passes do not run. A stretch grows with the distance from the
template's pose, so the last frames show it most. Measured (bench/SEQUENCES.md): the window's ratio 0.42-0.92 where
the elastic motion was kept in the end (clean and cropped cow and crane), 0.997-1.32 where it was not (the noisy cow
and crane, the gallop's three variants), at 0.3-0.7 s against the first joint pass's 1.0-2.0 s; the sequences it
lets through end the same, bit for bit."""

MATRIX_COLUMNS = np.arange(9)
TRANSLATION_COLUMNS = np.arange(9, 12)


class AffineSequenceTransforms(SequenceTransforms):
    """The affine node transforms (solver.affine.AffineNodeTransforms) of every frame, all on one graph."""

    def updated(self, step: np.ndarray) -> AffineSequenceTransforms:
        """Apply a frame-major step (T * 12M,)."""
        size = AFFINE_DOF * self.num_nodes
        return AffineSequenceTransforms([f.updated(step[t * size:(t + 1) * size]) for t, f in enumerate(self.frames)])

    @classmethod
    def from_rigid(cls, seq: SequenceTransforms) -> AffineSequenceTransforms:
        return cls([AffineNodeTransforms.from_rigid(f) for f in seq.frames])

    def trajectory_term(self, acceleration_weight: float, velocity_weight: float,
                        spacing: float) -> AffineTrajectoryTerm:
        """The acceleration and velocity terms on the translations and on the matrices times `spacing`."""
        return AffineTrajectoryTerm(self.num_frames, self.num_nodes, acceleration_weight, velocity_weight, spacing)


class AffineTrajectoryTerm(TrajectoryTerm):
    """Acceleration (α) and velocity (β) on x_j(t) = (t_j(t), h vec A_j(t)) of all frames: linear, constant J.

    The trajectory.TrajectoryTerm with S (12M, 12M) the diagonal scaling of a frame's unknowns (1 on the translations,
    h on the matrix entries), x laid out like the unknowns (frame-major, node-major)."""

    def __init__(self, num_frames: int, num_nodes: int, acceleration_weight: float, velocity_weight: float,
                 spacing: float):
        scale = np.zeros(AFFINE_DOF)
        scale[TRANSLATION_COLUMNS] = 1.0
        scale[MATRIX_COLUMNS] = spacing
        super().__init__(num_frames, num_nodes, acceleration_weight, velocity_weight,
                         sparse.diags(np.tile(scale, num_nodes), format="csr"))

    def _stacked(self, transforms: AffineSequenceTransforms) -> np.ndarray:
        """(T * 12M,) every frame's (vec A_j, t_j), laid out like the unknowns."""
        return np.concatenate([np.concatenate([f.matrices.reshape(-1, 9), f.translations], axis=1).ravel()
                               for f in transforms.frames])


RETRACK_POSE_SHARE = 0.8
"""In refine_stretch 'auto', a sequence whose elastic motion was kept is tracked again with this share of the frame
stiffness on ARAP against the previous pose (SequenceParams.pose_stiffness_share, when that is lower), refined and
stretched again, and the motion that covers the frames better kept: against the template, tracking's ARAP holds a
stretch back frame after frame and the refinements cannot bring the drift back (measured, bench/SEQUENCES.md: the
cropped cow 0.693 -> 0.381 %, the clean cow 0.282 -> 0.258; on an articulated shape, which the test leaves alone, a
share of 0.8 lets the fast legs drift, the clean gallop 0.409 -> 0.838 %)."""

COVERAGE_POINTS = 20000
MIN_FRAME_COVERAGE_POINTS = 2000
"""The stretch test measures the frames' coverage on COVERAGE_POINTS target points in all (the pair registration's
count for one target, global_matching.COVERAGE_TARGET_POINTS), spread over the frames, and on at least
MIN_FRAME_COVERAGE_POINTS of each frame."""


def elastic_frame_terms(transforms: AffineNodeTransforms, sample, src, tgt, graph, params, landmarks=None) -> list:
    """Data (fresh correspondences at `transforms`), elastic (consistency and orthogonality at the frame stiffness and
    registration.stretch_rigidity) and landmark terms of one frame. The data term holds the photometric pairs as the
    ARAP refinement's does (params.refine_color, colors on the template and the frame, a frame stiffness of at most
    registration.color_max_stiffness; tracking.frame_color_pairs): where the geometry lets the surface slide, the
    colors hold it there as well."""
    reg = params.registration
    stiffness = params.frame_stiffness()
    data = frame_data_term(transforms, sample, src, tgt, graph, params,
                           params.refine_color and reg.colors_at(stiffness))
    terms = [data, AffineConsistencyTerm(graph.edges, stiffness, graph.spacing, graph.num_nodes),
             OrthogonalityTerm(stiffness, reg.stretch_rigidity, graph.num_nodes)]
    if landmarks is not None and reg.landmark_weight > 0:
        terms.append(landmark_term(landmarks, src, graph, reg.landmark_weight))
    return terms


def refine_elastic(seq: SequenceTransforms, samples, src, targets, graph, params, landmarks_per_frame,
                   passes: int, report=None, stop=None) -> Refinement:
    """Up to `passes` joint elastic passes from `seq` (rigid or affine nodes); each re-matches every frame. report:
    callable(pass index, energy) after each; stop: callable(Refinement so far) -> bool after each, True ends it."""
    affine = seq if isinstance(seq, AffineSequenceTransforms) else AffineSequenceTransforms.from_rigid(seq)
    trajectory = affine.trajectory_term(params.acceleration_weight, params.velocity_weight, graph.spacing)
    state = LMState()
    preconditioner = JointPreconditioner(AFFINE_DOF * seq.num_nodes, tolerance=STRETCH_CG_TOLERANCE, share_first=True)
    history: list[float] = []
    per_frame: list[list] = []
    match_seconds = 0.0
    # each pass deforms the sample at every frame's transforms (matching, normal equations) and at its candidate
    samples.keep_deformations(2 * seq.num_frames)
    try:
        for it in range(passes):
            t0 = time.perf_counter()
            per_frame = map_frames(lambda f, tgt, lm: elastic_frame_terms(f, samples, src, tgt, graph, params, lm),
                                   affine.frames, targets, landmarks_per_frame)
            match_seconds += time.perf_counter() - t0
            start = affine
            affine, before, energy = joint_lm_step([FramesTerm(per_frame), trajectory], affine, state,
                                                   AFFINE_DOF * seq.num_nodes, "pcg", preconditioner)
            history.append(energy)
            if report is not None:
                report(it, energy)
            if levelled_off(start, affine, before, energy, params, matrix_scale=graph.spacing):
                break
            if stop is not None and stop(Refinement(affine, history, {}, per_frame)):
                break
    finally:
        samples.keep_deformations(DEFORMATIONS_KEPT)
    timings = {"stretch_match": match_seconds, **{"stretch_" + k: v for k, v in state.timings.items()},
               "stretch_passes": len(history), "stretch_block_factorizations": preconditioner.counts["refactors"]}
    return Refinement(affine, history, timings, per_frame)


def frames_coverage(src, graph, targets, motions: list[SequenceTransforms]) -> np.ndarray:
    """(len(motions),) the coverage scores (solver.global_matching.coverage_scores) of the template deformed by each
    motion, summed over the frames (each frame's scores measured together, with one noise scale; on
    COVERAGE_POINTS / T target points of each of the T frames, at least MIN_FRAME_COVERAGE_POINTS)."""
    count = max(COVERAGE_POINTS // len(targets), MIN_FRAME_COVERAGE_POINTS)

    def frame_scores(t, target):
        surfaces = [m.frames[t].apply(src.points, graph.point_nodes, graph.point_weights) for m in motions]
        return coverage_scores(target, src.faces, surfaces, count)[0]

    return np.sum(map_frames(frame_scores, range(motions[0].num_frames), targets), axis=0)


def score_ratio(score_arap: float, score_elastic: float) -> float:
    """score_elastic / score_arap; 1 when both are 0 (both motions explain every frame within its noise)."""
    if score_arap <= 0:
        return 1.0 if score_elastic <= 0 else float("inf")
    return float(score_elastic / score_arap)


def window_scores(refinement: Refinement, samples, src, targets, graph, params, landmarks_per_frame):
    """(ARAP, elastic) coverage scores, summed over the last WINDOW_FRAMES frames, of the ARAP motion `refinement` and
    of one elastic pass from it on those frames, solved jointly on their own; None when the sequence has no more
    frames than the window."""
    count = refinement.transforms.num_frames
    if count <= WINDOW_FRAMES:
        return None
    last = range(count - WINDOW_FRAMES, count)
    window = type(refinement.transforms)([refinement.transforms.frames[t] for t in last])
    window_targets = [targets[t] for t in last]
    elastic = refine_elastic(window, samples, src, window_targets, graph, params,
                             [landmarks_per_frame[t] for t in last], 1)
    score_arap, score_elastic = frames_coverage(src, graph, window_targets, [window, elastic.transforms])
    return float(score_arap), float(score_elastic)


def stretch_sequence(refinement: Refinement, samples, src, targets, graph, params, landmarks_per_frame,
                     report=None) -> tuple[Refinement, dict]:
    """The elastic refinement of `refinement` (the ARAP one) as params.refine_stretch says ('off' is the caller's
    to skip): the refinement kept and a report {kept ("elastic" or "arap"), passes, score_arap, score_elastic (the
    coverage scores summed over the frames; 'on' does not measure them: None), first_pass_ratio ('auto'; None when
    the first pass already levelled off, the scores then decide), window_ratio and window_scores ('auto': the
    window's ratio and its (ARAP, elastic) scores, window_scores; at FIRST_PASS_RATIO or more the joint passes do
    not run, passes 0; None for a sequence no longer than the window)}; the kept refinement's history has the
    elastic passes' energies appended and its timings the stretch_* ones."""
    mode = params.refine_stretch
    first: dict = {}
    window, scores = None, None
    if mode == "auto":
        t0 = time.perf_counter()
        scores = window_scores(refinement, samples, src, targets, graph, params, landmarks_per_frame)
        window = None if scores is None else score_ratio(*scores)
        if window is not None and window >= FIRST_PASS_RATIO:
            return (replace(refinement, timings={**refinement.timings, "stretch_window": time.perf_counter() - t0}),
                    {"kept": "arap", "passes": 0, "score_arap": None, "score_elastic": None,
                     "first_pass_ratio": None, "window_ratio": window, "window_scores": scores})

    def after_first_pass(partial: Refinement) -> bool:
        if mode != "auto" or first:
            return False
        score_arap, score_elastic = frames_coverage(src, graph, targets, [refinement.transforms, partial.transforms])
        first["ratio"] = score_ratio(score_arap, score_elastic)
        return first["ratio"] >= FIRST_PASS_RATIO

    elastic = refine_elastic(refinement.transforms, samples, src, targets, graph, params, landmarks_per_frame,
                             params.stretch_passes, report, after_first_pass)
    out = {"passes": len(elastic.history), "score_arap": None, "score_elastic": None,
           "first_pass_ratio": first.get("ratio"),
           **({} if mode != "auto" else {"window_ratio": window, "window_scores": scores})}
    if mode == "on":
        keep = True
    elif first.get("ratio", 0.0) >= FIRST_PASS_RATIO:
        keep = False
    else:
        score_arap, score_elastic = frames_coverage(src, graph, targets, [refinement.transforms, elastic.transforms])
        out.update(score_arap=float(score_arap), score_elastic=float(score_elastic))
        keep = score_elastic < STRETCH_MARGIN * score_arap
    out["kept"] = "elastic" if keep else "arap"
    timings = {**refinement.timings, **elastic.timings}
    if not keep:
        return replace(refinement, timings=timings), out
    return Refinement(elastic.transforms, refinement.history + elastic.history, timings, elastic.terms), out
