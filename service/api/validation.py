"""Checks of a job request against the stored geometries (the parts pydantic cannot see)."""
from __future__ import annotations

from typing import Any

from ..jobs.records import GeometryRecord
from .problems import ProblemError
from .schemas import LandmarksIn, SequenceLandmarksIn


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


def checked_sequence_landmarks(landmarks: SequenceLandmarksIn | None, template_vertices: int, num_frames: int,
                               limit: int, urshape: bool) -> dict[str, Any] | None:
    """A sequence job's landmarks as stored, or a 422: one row per frame, indices on the template."""
    if landmarks is None:
        return None
    bad = "Invalid landmarks"
    if urshape:
        raise ProblemError(422, "landmarks need a template (or the first frame as it), not an urshape", title=bad)
    if len(landmarks.template_indices) > limit:
        raise ProblemError(422, f"landmarks: {len(landmarks.template_indices)} exceed the limit of {limit}", title=bad)
    if len(landmarks.points) != num_frames:
        raise ProblemError(422, f"landmarks: {len(landmarks.points)} rows of points for {num_frames} frames", title=bad)
    out_of_range = [i for i in landmarks.template_indices if not 0 <= i < template_vertices]
    if out_of_range:
        raise ProblemError(422, f"landmarks: template index {out_of_range[0]} is out of range; the template has "
                                f"{template_vertices} vertices", title=bad)
    return {"template_indices": landmarks.template_indices,
            "points": [None if row is None else [list(p) for p in row] for row in landmarks.points]}
