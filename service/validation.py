"""Checks of a job request against the stored geometries (the parts pydantic cannot see)."""
from __future__ import annotations

from typing import Any

from .problems import ProblemError
from .records import GeometryRecord
from .schemas import LandmarksIn


def checked_landmarks(landmarks: LandmarksIn | None, source: GeometryRecord, limit: int) -> dict[str, Any] | None:
    """The landmarks as stored, or a 422 when there are too many or an index is not a source vertex."""
    if landmarks is None:
        return None
    if len(landmarks.source_indices) > limit:
        raise ProblemError(422, f"landmarks: {len(landmarks.source_indices)} pairs exceed the limit of {limit}",
                           title="Invalid landmarks")
    bad = [i for i in landmarks.source_indices if not 0 <= i < source.num_vertices]
    if bad:
        raise ProblemError(422, f"landmarks: source index {bad[0]} is out of range; the source has "
                                f"{source.num_vertices} vertices", title="Invalid landmarks")
    return {"source_indices": landmarks.source_indices, "target_points": [list(p) for p in landmarks.target_points]}


def existing(role: str, ident: str, geometry: GeometryRecord | None) -> GeometryRecord:
    """The geometry a job names; 404 when it does not exist or belongs to another API key (the same answer)."""
    if geometry is None:
        raise ProblemError(404, f"{role}: no geometry with id '{ident[:64]}'", title="Unknown geometry")
    return geometry
