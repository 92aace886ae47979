"""The tracking loop: frames 1 .. T-1 fit one after the other, each from the frames before it (tracking.py's steps),
with a refit when the extrapolated start went wrong and the frame stiffness chosen from the frames' noise."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from ..deformation import NodeTransforms
from ..energies import total_energy
from ..graph import DeformationGraph
from ..progress import report
from ..reused_factor import StageFactors
from ..source import PreparedSource, orient_target_like_source
from ..target import PreparedTarget
from .noise import noise_measurable, residual_noise, stiffness_for_noise
from .parallel import Helper, Prefetch
from .params import SequenceParams
from .progress import tracked
from .tracking import DataSample, FrameFit, Landmarks, causal_priors, extrapolate, fit_frame, frame_terms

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
TEMPLATE_NOISE_SHARE = np.sqrt(0.5)
"""When frame 0 is the template, frame 1's offsets hold the noise of two noisy surfaces (the template's and frame
1's): σ is this x theirs. Empirical (were the two noises independent and simply added, it would be the exact
share; measured, the offsets' σ is only 0.9-1.2x one surface's, as nearest-neighbour matches pick the closer
noisy points), calibrated in solver.sequence.noise: λ 0.19-0.25 at 0.5 % noise, where a fixed 0.2 is the best of
0.1 / 0.2 / 0.3 / 0.6 on average over the crane, gallop and cow."""


@dataclass(frozen=True)
class TrackedFrame:
    """What Tracker.track reports of one frame: its index, node transforms, steps, final energy (NaN when it took
    no step) and whether it was refit from frame t-1's pose."""

    index: int
    transforms: NodeTransforms
    steps: int
    energy: float
    refit: bool


class Tracker:
    """The tracking state of a sequence, from frame 0's converged fit on: the template (source, graph, data
    sample), the params (whose frame stiffness the frames' noise may raise), the reused Cholesky factors, and per
    frame so far its target, node transforms, last terms (without the causal priors; the data term first) and
    steps. track() fits the next frame.

    The frames' noise (solver.sequence.noise) is measured on frame 0's fit, or with `measure_on_frame1` (frame 0
    is the template itself, its offsets 0) on frame 1's; with the adaptive stiffness (no tracking_stiffness,
    noise_stiffness on, more than one frame) the frame stiffness is then raised for the frames after it and for
    the refinement, and the terms of the frames fit before it are rebuilt at the raised stiffness (the energies
    reported).
    """

    def __init__(self, source: PreparedSource, graph: DeformationGraph, params: SequenceParams,
                 landmarks: Callable[[int], Landmarks | None], target: PreparedTarget, transforms: NodeTransforms,
                 steps: int, num_frames: int, measure_on_frame1: bool = False):
        """source, graph: the template rigidly aligned onto frame 0, and its finest graph; landmarks(t): frame
        t's landmarks; target, transforms, steps: frame 0's target and fit."""
        self.source = source
        self.graph = graph
        self.params = params
        self.landmarks = landmarks
        self.sample = DataSample(source, graph, params.tracking_data_points)
        self.linear = StageFactors(slots=TRACKING_FACTOR_SLOTS)
        self.measure_on_frame1 = measure_on_frame1
        self.adapt = params.tracking_stiffness is None and params.noise_stiffness and num_frames > 1
        self.noise = float("nan")
        self.refits = 0
        self.targets: list[PreparedTarget] = [target]
        self.transforms: list[NodeTransforms] = [transforms]
        self.steps: list[int] = [steps]
        self._last_energy = float("inf")
        terms = self._frame_terms(0)
        if not measure_on_frame1 and noise_measurable(target, graph):
            if self._noise_measured(residual_noise(terms[0], transforms)):
                terms = self._frame_terms(0)        # frame 0's terms (its reported energies) at the raised stiffness
        self.terms: list[list] = [terms]

    def track(self, target: PreparedTarget, helper: Helper | None = None) -> TrackedFrame:
        """Fit the next frame onto `target` (its normals oriented here), from the frames before it: frame t-1's
        transforms extrapolated with their velocity, or frame t-1's own (tracking.extrapolate); with a `helper`,
        each step on two threads (same steps)."""
        index = len(self.transforms)
        params, src, graph = self.params, self.source, self.graph
        previous = self.transforms[-1]
        before = self.transforms[-2] if index >= 2 else None
        start = extrapolate(previous, before) if params.extrapolate else previous.copy()
        moved = start.apply(src.points, graph.point_nodes, graph.point_weights)
        moved_n = start.rotate_normals(src.normals, graph.point_nodes, graph.point_weights)
        orient_target_like_source(target, moved, moved_n)
        priors = causal_priors(previous, before, params)
        landmarks = self.landmarks(index)
        fit = self._fit(start, target, priors, landmarks, previous, helper)
        # safeguard: the velocity extrapolation can feed a bad fit forward (measured: a bar bent over 50 frames
        # diverged at frame 40); when the fit ends well above the last frame's energy and frame t-1's pose is a
        # better start than the extrapolated one, or the fit uses every step and is still converging, refit from
        # frame t-1 itself and keep the lower energy. (A frame that only differs, e.g. cropped, also ends well
        # above the last frame's energy: the start test spares it the refit; measured on the cropped crane, the
        # refit from frame t-1 ended within 1 % of the first fit's energy in all 5 cropped frames.)
        budget = params.tracking_iterations * params.tracking_stages
        previous_is_better_start = partial(self._starts_lower, previous, start, target, priors, landmarks)
        refit = (params.extrapolate and before is not None
                 and refit_needed(fit.history, fit.steps, budget, self._last_energy, previous_is_better_start))
        if refit:
            alt = self._fit(previous.copy(), target, priors, landmarks, previous, helper)
            if alt.history and alt.history[-1] < fit.history[-1]:
                fit = alt
            self.refits += 1
        if fit.history:
            self._last_energy = fit.history[-1]
        self.targets.append(target)
        self.transforms.append(fit.transforms)
        self.terms.append(fit.terms[:len(fit.terms) - len(priors)])
        self.steps.append(fit.steps)
        if self.measure_on_frame1 and index == 1 and noise_measurable(target, graph):
            self._measure_on_frame1()
        return TrackedFrame(index, fit.transforms, fit.steps, fit.history[-1] if fit.history else float("nan"),
                            bool(refit))

    def last_factor(self):
        """The tracking's last Cholesky factor at the frame stiffness (solver.reused_factor.StageFactors), or
        None: the refinement preconditions its frame blocks with it first."""
        return self.linear.last_factor(self.params.frame_stiffness())

    def counts(self) -> dict[str, int]:
        """The refits and the reused factors' counts, as the result's timings report them ("tracking_" + name)."""
        factors = {"tracking_" + key: value for key, value in self.linear.counts.items()}
        return {"tracking_refits": self.refits, **factors}

    def _fit(self, start: NodeTransforms, target: PreparedTarget, priors: list, landmarks: Landmarks | None,
             reference: NodeTransforms, helper: Helper | None) -> FrameFit:
        return fit_frame(start, self.sample, self.source, target, self.graph, priors, self.params, landmarks,
                         self.linear, reference, helper)

    def _frame_terms(self, index: int, reference: NodeTransforms | None = None) -> list:
        """Frame `index`'s terms at its transforms, with fresh matches (tracking.frame_terms)."""
        return frame_terms(self.transforms[index], self.sample, self.source, self.targets[index], self.graph,
                           self.params, self.landmarks(index), reference=reference)

    def _measure_on_frame1(self) -> None:
        """The noise on frame 1's fit (with fresh matches at its result, as frame 0's); when it raises the frame
        stiffness, frames 0 and 1 (fit at stiffness_end) get their terms at the raised stiffness, as every later
        frame, and frame 1's energy, at the old stiffness, is no base for the next frame's refit test."""
        fitted = self.transforms[1]
        data = frame_terms(fitted, self.sample, self.source, self.targets[1], self.graph, self.params,
                           self.landmarks(1))[0]
        if self._noise_measured(TEMPLATE_NOISE_SHARE * residual_noise(data, fitted)):
            self._last_energy = float("inf")
            self.terms[0] = self._frame_terms(0)
            self.terms[1] = self._frame_terms(1, reference=self.transforms[0])

    def _noise_measured(self, noise: float) -> bool:
        """Record the frames' noise σ; with the adaptive stiffness, the params for it. Whether the stiffness rose."""
        self.noise = noise
        raised = with_noise_stiffness(self.params, noise) if self.adapt else self.params
        if raised is self.params:
            return False
        self.params = raised
        return True

    def _starts_lower(self, first: NodeTransforms, second: NodeTransforms, target: PreparedTarget, priors: list,
                      landmarks: Landmarks | None) -> bool:
        """Whether a fit from `first` (frame t-1's pose, also the pose ARAP's reference) starts at a lower energy
        than one from `second`."""
        return (self._start_energy(first, target, priors, landmarks, first)
                < self._start_energy(second, target, priors, landmarks, first))

    def _start_energy(self, transforms: NodeTransforms, target: PreparedTarget, priors: list,
                      landmarks: Landmarks | None, reference: NodeTransforms) -> float:
        """The tracking energy of a frame at `transforms` with fresh matches (as a fit from there would start)."""
        terms = frame_terms(transforms, self.sample, self.source, target, self.graph, self.params, landmarks,
                            self.params.tracking_schedule()[0], reference) + priors
        return total_energy(terms, transforms)


def track_frames(tracker: Tracker, target: Callable[[int], PreparedTarget], num_frames: int,
                 progress=None) -> Tracker:
    """Frames 1 .. num_frames - 1 tracked in turn (`tracker` holds frame 0), each step on two threads (a
    parallel.Helper) and the targets target(t) prepared ahead (a parallel.Prefetch); `progress`
    (callable(SequenceProgress)) after each frame. Returns `tracker`, holding every frame."""
    with Helper() as helper, Prefetch(target, num_frames, start=1) as upcoming:
        for i in range(1, num_frames):
            frame = tracker.track(upcoming.get(i), helper)
            report(progress, tracked(i, num_frames, frame.steps, frame.energy))
    return tracker


def refit_needed(history: list[float], steps: int, budget: int, last_energy: float, previous_is_better_start) -> bool:
    """Whether a tracked frame is refit from frame t-1's pose: its fit used every step of the budget and was still
    converging (REFIT_MIN_PROGRESS), or it ended above REFIT_ENERGY_RATIO x the last frame's energy and
    previous_is_better_start() (called only then) says frame t-1's pose starts lower than the extrapolation."""
    if not history:
        return False
    if steps >= budget and len(history) >= 2 and history[-1] < (1.0 - REFIT_MIN_PROGRESS) * history[-2]:
        return True
    return history[-1] > REFIT_ENERGY_RATIO * last_energy and bool(previous_is_better_start())


def with_noise_stiffness(params: SequenceParams, noise: float) -> SequenceParams:
    """params with the frame stiffness for frames of point-to-plane noise σ = `noise` (solver.sequence.noise); a
    copy by model_copy, which does not validate (the value is positive). The same object when it would not change."""
    stiffness = stiffness_for_noise(params.frame_stiffness(), noise)
    if stiffness == params.frame_stiffness():
        return params
    return params.model_copy(update={"tracking_stiffness": stiffness})
