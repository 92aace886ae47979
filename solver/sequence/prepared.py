"""The sequence in solver units: the template's solver frame and prepared points, each frame's target and
landmarks in that frame."""
from __future__ import annotations

import numpy as np

from ..geometry import Surface
from ..source import prepare_source, solver_frame
from ..target import PreparedTarget
from .inputs import check_sequence_landmarks
from .params import SequenceParams
from .tracking import Landmarks, TargetCache


class PreparedSequence:
    """The template and the frames as the solve sees them.

    frame    : the solver frame of the template (solver.source.Frame: its bounding box centred at 0, diagonal 1)
    source   : the template in solver units (solver.source.PreparedSource), before frame 0's rigid pre-alignment
    surfaces : the frames (caller units)
    target(t), landmarks(t): frame t's target and landmarks in solver units
    """

    def __init__(self, template: Surface, surfaces: list[Surface], landmarks, params: SequenceParams):
        """landmarks: (template vertex indices (L,), points (T, L, 3)) or None, checked here against `template`."""
        self.landmark_index, self.landmark_points = check_sequence_landmarks(landmarks, len(template.vertices),
                                                                             len(surfaces))
        neighbors = params.registration.normal_neighbors
        self.frame = solver_frame(template, neighbors)
        self.source = prepare_source(self.frame.surface(template), neighbors)
        self.surfaces = surfaces
        self._targets = TargetCache(params)

    @property
    def num_frames(self) -> int:
        return len(self.surfaces)

    def target(self, index: int) -> PreparedTarget:
        """Frame `index` prepared as a target (tracking.TargetCache: call from one thread at a time, frames in
        order, as parallel.Prefetch does)."""
        return self._targets.prepare(self.frame.surface(self.surfaces[index]))

    def landmarks(self, index: int) -> Landmarks | None:
        """Frame `index`'s landmarks in solver units (those with a finite target point), or None."""
        if self.landmark_points is None:
            return None
        ok = np.isfinite(self.landmark_points[index]).all(axis=1)
        return (self.landmark_index[ok], self.frame.to(self.landmark_points[index][ok])) if ok.any() else None
