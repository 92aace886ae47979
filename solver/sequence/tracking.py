"""Tracking's steps: the template registered into frame 0, then carried from frame to frame.

Frame 0 gets the full pair registration (rigid pre-alignment, stiff-to-soft deformable ICP: first_frame.py).
Every later frame t starts from frame t-1's node transforms extrapolated with its velocity,

    R_j(t) = (R_j(t-1) R_j(t-2)ᵀ) R_j(t-1),     t_j(t) = 2 t_j(t-1) - t_j(t-2),

and takes a few deformable-ICP steps on a short stiff-to-soft schedule (tracking_stages stiffnesses, a
factor 10 apart, ending at the frame stiffness; measured: one soft stage slides off on a bar bent
0.16 rad per frame), optionally with the causal half of the trajectory energy pulling towards the prediction,
and with part of the ARAP weight against frame t-1's pose (pose_arap.py). The linear systems of all these
steps are solved by CG on one reused Cholesky factor (solver/reused_factor.py). The loop over the frames, with its
refits and the frame stiffness chosen from the frames' noise, is tracker.py's Tracker.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from ..deformation import NodeTransforms
from ..energies import (
    AffineConsistencyTerm,
    ArapTerm,
    OrthogonalityTerm,
    PointPairTerm,
    normal_equations_all,
    normal_operator_all,
)
from ..gauss_newton import LMState, lm_step
from ..graph import DeformationGraph
from ..matching import data_term, landmark_term, match
from ..photometric import color_agreement, color_pairs, color_residuals, color_values, gain_offset, target_color_field
from ..pipeline import color_weight
from ..source import PreparedSource
from ..spatial import KDTree
from ..target import PreparedTarget, prepare_target, thin
from .arap_pattern import ArapPattern, PatternArapTerm, PatternPoseArapTerm, PatternSum
from .params import SequenceParams
from .trajectory import TranslationPriorTerm

Landmarks = tuple[np.ndarray, np.ndarray]
"""A frame's landmarks in solver units: template vertex indices (L,) and their target points (L, 3)."""

DEFORMATIONS_KEPT = 4
"""DataSample.deformation keeps the deformed sample at this many transforms by default (the most recently used):
a tracking step deforms it at its start (matching, then the data term's normal equations) and at its candidate
(the energy, then the next step's matching). The refinement keeps two per frame (DataSample.keep_deformations)."""
DEFORMATION_CACHE_BYTES = 256 * 1024 * 1024
"""keep_deformations keeps no more entries than fit in this many bytes (each is the sample's arms and points:
3000 points with 4 blend nodes take 360 KB, so 2 x 372 frames fit; fewer than DEFORMATIONS_KEPT for samples over
64 MB an entry, e.g. 550,000 points)."""


class DataSample:
    """The template points that take part in the data terms (a fixed subsample), with their blend nodes, and the
    graph's ARAP pattern (arap_pattern.ArapPattern) for the regularizers of every frame."""

    def __init__(self, src: PreparedSource, graph: DeformationGraph, count: int):
        idx = thin(len(src.points), count)
        self.index = idx
        self.rest = src.points[idx]
        self.normals = src.normals[idx]
        self.nodes_of = graph.point_nodes[idx]
        self.weights_of = graph.point_weights[idx]
        self.boundary = src.boundary[idx]
        colors = getattr(src, "colors", None)
        self.colors = None if colors is None else colors[idx]
        self.arap = ArapPattern(graph.edges, graph.num_nodes)
        self._color_values: dict[str, np.ndarray] = {}
        self._deformations: dict[int, tuple] = {}       # id(transforms) -> (transforms, arms, deformed points)
        self._kept = self._fitting(DEFORMATIONS_KEPT)
        self._lock = threading.Lock()

    def color_values(self, mode: str) -> np.ndarray | None:
        """(S, C) the sample's color channels for color_mode `mode` (solver.photometric.color_values), or None
        without colors."""
        if self.colors is None:
            return None
        values = self._color_values.get(mode)
        if values is None:
            values = self._color_values.setdefault(mode, color_values(self.colors, mode))
        return values

    def keep_deformations(self, count: int) -> None:
        """Keep the deformed sample at the `count` most recently used transforms (at least DEFORMATIONS_KEPT), as
        many as DEFORMATION_CACHE_BYTES hold (at least 1)."""
        with self._lock:
            self._kept = self._fitting(max(int(count), DEFORMATIONS_KEPT))
            self._evict()

    def _fitting(self, count: int) -> int:
        """count, or fewer (at least 1) so the entries stay within DEFORMATION_CACHE_BYTES."""
        entry = self.nodes_of.shape[0] * (3 * self.nodes_of.shape[1] + 3) * 8          # arms and points, float64
        return max(1, min(count, DEFORMATION_CACHE_BYTES // max(entry, 1)))

    def deformation(self, transforms: NodeTransforms) -> tuple[np.ndarray, np.ndarray]:
        """NodeTransforms.deform of the sample at `transforms`: arms (S, K, 3) and deformed points (S, 3), kept for
        the most recently used transforms (DEFORMATIONS_KEPT, or keep_deformations; by identity: transforms are
        never changed in place), so the matching, the data term's normal equations and its energy at one transforms
        share one computation
        (measured: a third of the data term's time in a tracking step). Thread-safe; the arrays are read-only."""
        key = id(transforms)
        with self._lock:
            hit = self._deformations.get(key)
            if hit is not None and hit[0] is transforms:
                self._deformations[key] = self._deformations.pop(key)       # the most recently used last
                return hit[1], hit[2]
        arms, moved = transforms.deform(self.rest, self.nodes_of, self.weights_of)
        arms.flags.writeable = False
        moved.flags.writeable = False
        with self._lock:
            self._deformations.pop(key, None)
            self._deformations[key] = (transforms, arms, moved)
            self._evict()
        return arms, moved

    def _evict(self) -> None:
        """Drop the least recently used entries beyond the kept count (under self._lock)."""
        while len(self._deformations) > self._kept:
            del self._deformations[next(iter(self._deformations))]


def frame_terms(transforms: NodeTransforms, sample: DataSample, src: PreparedSource, tgt: PreparedTarget,
                graph: DeformationGraph, params: SequenceParams, landmarks=None, stiffness: float | None = None,
                reference: NodeTransforms | None = None, helper=None, edge_weights: np.ndarray | None = None,
                color: bool = True) -> list:
    """Data (fresh correspondences at `transforms`), ARAP (at `stiffness`, default the frame stiffness) and
    landmark terms of one frame. With a `reference` pose (frame t-1, while tracking) and
    params.pose_stiffness_share = s > 0, the ARAP weight λ is split: (1 - s) λ against the template,
    s λ against the reference (PoseArapTerm, appended last). With a `helper` (parallel.Helper), the backward
    matches are found on its thread while this one finds the forward matches (same matches). edge_weights (E,):
    the template ARAP's per-edge weights (robust ARAP, refine.robust_edge_weights), None for all 1.

    With `color`, colors on the template and the frame and a stiffness of at most registration.color_max_stiffness,
    the data term also holds the photometric pairs of its matches (frame_color_pairs); its `color` attribute then
    reports them (pairs, gain, offset), else it is None."""
    reg = params.registration
    weight = params.frame_stiffness() if stiffness is None else stiffness
    share = params.pose_stiffness_share if reference is not None else 0.0
    terms = [frame_data_term(transforms, sample, src, tgt, graph, params, color and reg.colors_at(weight), helper)]
    if share < 1.0:
        terms.append(PatternArapTerm(graph.edges, (1.0 - share) * weight, graph.spacing, graph.num_nodes, sample.arap,
                                     edge_weights))
    if landmarks is not None and reg.landmark_weight > 0:
        terms.append(landmark_term(landmarks, src, graph, reg.landmark_weight))
    if share > 0.0:
        terms.append(PatternPoseArapTerm(graph.edges, share * weight, graph.spacing, graph.num_nodes, reference,
                                         sample.arap))
    return terms


def frame_data_term(transforms, sample: DataSample, src: PreparedSource, tgt: PreparedTarget, graph: DeformationGraph,
                    params: SequenceParams, color: bool, helper=None) -> PointPairTerm:
    """One frame's data term at `transforms`, node kind either: fresh matches of the sample onto
    params.tracking_data_points of the target's points, with the photometric pairs when `color` (frame_color_pairs;
    the term's `color` attribute then reports them, else it is None). With a `helper` (parallel.Helper), the backward
    matches are found on its thread (same matches)."""
    reg = params.registration
    target_sample = tgt.usable_index[thin(len(tgt.usable_index), params.tracking_data_points)]
    spacing = max(src.spacing, tgt.spacing)
    moved = sample.deformation(transforms)[1]
    matches, pair_weight = match(transforms, sample.rest, sample.normals, sample.nodes_of, sample.weights_of,
                                 sample.boundary, tgt, target_sample, reg, spacing, moved=moved, helper=helper)
    extra, report = None, None
    if color:
        photo = frame_color_pairs(sample, src, tgt, matches, pair_weight, moved, reg)
        if photo is not None:
            extra, pair_weight, report = photo
    data = data_term(matches, pair_weight, sample.rest, sample.nodes_of, sample.weights_of, graph.num_nodes,
                     reg.point_to_plane_weight, reg.point_to_point_weight, extra)
    data.shared_deformation = sample.deformation
    data.color = report
    return data


def frame_color_pairs(sample: DataSample, src: PreparedSource, tgt: PreparedTarget, matches, pair_weight: np.ndarray,
                      moved: np.ndarray, reg):
    """The photometric pairs of one frame's matches, as the pair registration's soft stages have them
    (solver.pipeline.deform_level, solver.photometric): (the extra point-to-plane pairs for data_term, the geometric
    pair weights (times the color agreement with registration.color_match_scale), the report {pairs, gain,
    offset}), or None when the term is off (color_weight 0, colors missing on either side, or a flat target color).
    moved (S, 3): the sample deformed at the frame's transforms. The gain and offset between the template's and the
    frame's colors are estimated from these matches (registration.color_normalize)."""
    weight = color_weight(reg, src, tgt)
    if weight <= 0 or sample.colors is None:
        return None
    field = target_color_field(tgt, reg.color_mode)
    if field is None or field.median_norm <= 0:
        return None
    values = sample.color_values(reg.color_mode)[matches.source_index]
    channels = values.shape[1]
    gain, offset = np.ones(channels), np.zeros(channels)
    kept = pair_weight > 0
    if reg.color_normalize and kept.sum() >= 10:
        gain, offset = gain_offset(values[kept], field.values[matches.target_index[kept]])
    corrected = gain * values + offset
    residuals = color_residuals(field, tgt.points, matches.target_index, corrected, moved[matches.source_index])
    extra, pairs = color_pairs(field, tgt.points, matches.target_index, matches.source_index, corrected, pair_weight,
                               residuals, weight, reg.color_kernel_scale)
    if reg.color_match_scale is not None:
        pair_weight = pair_weight * color_agreement(residuals, reg.color_match_scale)
    return extra, pair_weight, {"pairs": pairs, "gain": [float(g) for g in gain],
                                "offset": [float(o) for o in offset]}


def split_by_points(term: PointPairTerm, parts: int) -> list[PointPairTerm]:
    """The pairs of `term` in `parts` terms by consecutive ranges of its source points (their normal
    equations sum to the term's)."""
    edges = np.linspace(0, len(term.points), parts + 1).astype(np.int64)
    return [term.point_range(int(lo), int(hi)) for lo, hi in pairwise(edges)]


class TwoThreadTerms:
    """A frame's terms as one term whose normal equations are summed on two threads: the data term split in
    two by its points (split_by_points), the first half on this thread, the second half with the other terms
    (summed on the ARAP pattern, arap_pattern.PatternSum, when `pattern` is given) on the helper's; the same
    split for JᵀJ as a NormalOperator (normal_operator). Residuals and energies are the terms' own."""

    def __init__(self, terms: list, helper, pattern=None):
        self.data, *rest = terms
        self.others = [PatternSum(rest, pattern)] if pattern is not None and rest else rest
        self.terms = terms
        self.helper = helper

    def normal_equations(self, transforms: NodeTransforms):
        return self._on_two_threads(normal_equations_all, transforms)

    def normal_operator(self, transforms: NodeTransforms):
        return self._on_two_threads(normal_operator_all, transforms)

    def _on_two_threads(self, assemble, transforms: NodeTransforms):
        first, second = split_by_points(self.data, 2)
        pending = self.helper.submit(assemble, [second] + self.others, transforms)
        hess, grad, energy = assemble([first], transforms)
        h, g, e = pending.result()
        return hess + h, grad + g, energy + e

    def residuals(self, transforms: NodeTransforms) -> np.ndarray:
        return np.concatenate([term.residuals(transforms) for term in self.terms])


def term_energies(terms: list, transforms: NodeTransforms) -> dict[str, float]:
    """r·r of one frame's terms by kind: "data" (the first), "arap" (template and pose ARAP), "elastic" (the stretch
    refinement's consistency and orthogonality), "landmarks",
    "prior" (the causal trajectory terms)."""
    out: dict[str, float] = {}
    for i, term in enumerate(terms):
        r = term.residuals(transforms)
        kind = ("data" if i == 0 else "arap" if isinstance(term, ArapTerm)
                else "elastic" if isinstance(term, (AffineConsistencyTerm, OrthogonalityTerm))
                else "prior" if isinstance(term, TranslationPriorTerm) else "landmarks")
        out[kind] = out.get(kind, 0.0) + float(r @ r)
    return out


def extrapolate(previous: NodeTransforms, before: NodeTransforms | None) -> NodeTransforms:
    """Frame t's start from frames t-1 and t-2 (constant velocity); frame t-1 itself without t-2."""
    if before is None:
        return previous.copy()
    turn = previous.rotations @ np.transpose(before.rotations, (0, 2, 1))
    return NodeTransforms(previous.nodes, turn @ previous.rotations,
                          2.0 * previous.translations - before.translations)


def causal_priors(previous: NodeTransforms, before: NodeTransforms | None, params: SequenceParams) -> list:
    """The acceleration and velocity terms of frame t with frames t-1 and t-2 held fixed."""
    if not params.causal_prior:
        return []
    terms = []
    if before is not None and params.acceleration_weight > 0:
        terms.append(TranslationPriorTerm(2.0 * previous.translations - before.translations,
                                          params.acceleration_weight))
    if params.velocity_weight > 0:
        terms.append(TranslationPriorTerm(previous.translations.copy(), params.velocity_weight))
    return terms


@dataclass(frozen=True)
class FrameFit:
    """One frame's fit (fit_frame): its node transforms, the energy after each step, the steps taken, and the
    last step's terms (the data term first, the priors last)."""

    transforms: NodeTransforms
    history: list[float]
    steps: int
    terms: list


def fit_frame(transforms: NodeTransforms, sample: DataSample, src: PreparedSource, tgt: PreparedTarget,
              graph: DeformationGraph, priors: list, params: SequenceParams, landmarks=None, solve=None,
              reference: NodeTransforms | None = None, helper=None) -> FrameFit:
    """A few deformable-ICP steps on one frame from `transforms`, per stage of the short tracking schedule.

    solve : the linear solver of the steps (default: a fresh sparse Cholesky each step), or an object whose
            .stage(stiffness) gives it per stage; the tracking loop passes one solver.reused_factor.StageFactors
            for the whole sequence.
    reference : frame t-1's pose, for the pose ARAP (see frame_terms)
    helper : a parallel.Helper: each step's matching and normal equations on two threads (same steps)
    """
    reg = params.registration
    state = LMState()
    history: list[float] = []
    steps = 0
    terms = []
    for stiffness in params.tracking_schedule():
        previous = None
        for _ in range(params.tracking_iterations):
            terms = frame_terms(transforms, sample, src, tgt, graph, params, landmarks, stiffness, reference,
                                helper) + priors
            before = transforms.translations
            stage_solve = solve.stage(stiffness) if hasattr(solve, "stage") else solve
            step_terms = terms if helper is None or len(terms) < 2 else [TwoThreadTerms(terms, helper, sample.arap)]
            solver_args = {}
            if stage_solve is not None:
                solver_args["solve"] = stage_solve
                if getattr(stage_solve, "accepts_operator", False):
                    # a reused factor: the data term's JᵀJ stays factored (CG needs only products with it)
                    solver_args["assemble"] = normal_operator_all
            transforms, start_energy, energy = lm_step(step_terms, transforms, state, **solver_args)
            steps += 1
            history.append(energy)
            moved = transforms.translations - before
            motion = float(np.abs(moved).max(initial=0.0))
            if motion <= reg.motion_tolerance:
                break
            if settled(moved, start_energy, energy, params.tracking_rms_motion):
                break
            if previous is not None and abs(previous - energy) <= reg.tolerance * max(previous, 1e-300):
                break
            previous = energy
    return FrameFit(transforms, history, steps, terms)


SETTLED_ENERGY_DROP = 0.01
"""settled(): a step that lowered the energy (at its own matches) by at least this fraction is still converging,
whatever its node motion (as solver.sequence.tracker.REFIT_MIN_PROGRESS: a frame stopped by settled() would not have
been refit)."""


def settled(moved: np.ndarray, start_energy: float, energy: float, rms_motion: float | None) -> bool:
    """Whether a tracking stage ends after a step that moved the nodes by `moved` (M, 3) and took the energy from
    `start_energy` to `energy`: the root-mean-square node motion is at most `rms_motion` (None: never) and the step
    lowered the energy by less than SETTLED_ENERGY_DROP.

    On noisy point clouds a few nodes keep jittering by more than registration.motion_tolerance and the energy
    keeps falling by 0.2-0.6 % per step, so neither of the registration's tests ends a stage while the fit as a whole
    has stopped moving (bench/SEQUENCES.md: noisy crane, RMS motion 3.3, 0.9, 0.5, 0.3 x 1e-3 over a stage's 4
    steps, largest node motion 1-2 x 1e-3 throughout). The energy condition spares frames still converging with small
    steps (measured: the RMS test alone took the gallop from 0.52 to 0.76 %)."""
    if rms_motion is None or len(moved) == 0:
        return False
    rms = float(np.sqrt(np.einsum("mi,mi->", moved, moved) / len(moved)))
    return rms <= rms_motion and start_energy - energy < SETTLED_ENERGY_DROP * max(start_energy, 1e-300)


CACHED_CONNECTIVITIES = 2
"""Mesh connectivities TargetCache keeps (the most recently used): a cropped frame between full ones then does not
evict the full frames' connectivity."""


class TargetCache:
    """Frames are often meshes with one connectivity: their boundary flags and vertex-face table are
    computed once per connectivity, for the CACHED_CONNECTIVITIES most recently used (solver.target.prepare_target
    does the rest, and everything for other frames)."""

    def __init__(self, params: SequenceParams, size: int = CACHED_CONNECTIVITIES):
        self.reg = params.registration
        self.size = size
        self.entries: list[tuple] = []          # (faces, boundary, vertex_faces), most recently used last

    def _lookup(self, num_points: int, faces: np.ndarray):
        for k, entry in enumerate(self.entries):
            cached, boundary, _ = entry
            if cached.shape == faces.shape and len(boundary) == num_points and np.array_equal(cached, faces):
                self.entries.append(self.entries.pop(k))
                return entry
        return None

    def prepare(self, surface) -> PreparedTarget:

        from ..normals import mesh_vertex_normals
        pts, faces = surface.vertices, surface.faces
        entry = None
        if surface.is_mesh and len(pts) <= self.reg.max_target_points:
            entry = self._lookup(len(pts), faces)
        if entry is None:
            tgt = prepare_target(surface, self.reg.normal_neighbors, self.reg.max_target_points)
            used = np.zeros(len(pts), dtype=bool)
            if surface.is_mesh:
                used[faces.ravel()] = True
            if self.size > 0 and surface.is_mesh and used.all() and tgt.faces is not None:
                self.entries.append((faces, tgt.boundary.copy(), tgt.vertex_faces))
                del self.entries[:-self.size]
            return tgt
        _, boundary, vertex_faces = entry
        normals = mesh_vertex_normals(pts, faces)
        edge = pts[faces[:, [1, 2, 0]]] - pts[faces]
        spacing = float(np.linalg.norm(edge, axis=2).mean())
        return PreparedTarget(points=pts, normals=normals, boundary=boundary.copy(),
                              usable_index=np.arange(len(pts)), tree=KDTree(pts), spacing=spacing, faces=faces,
                              vertex_faces=vertex_faces, colors=surface.colors)
