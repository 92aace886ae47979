"""register_sequence's inputs checked before any work: the frames as surfaces, the template against params.urshape,
and the landmarks (one row of target points per frame)."""
from __future__ import annotations

import numpy as np
import trimesh

from ..errors import InvalidGeometryError, InvalidLandmarksError
from ..geometry import Surface, as_surface
from ..source import check_landmarks
from .params import SequenceParams


def frame_surfaces(frames) -> list[Surface]:
    """`frames` (a list of geometries, or a (T, N, 3) array) as one Surface per frame, each checked (solver.geometry
    .as_surface); a frame listed many times (one object) is checked and held once. Raises InvalidGeometryError for
    a single geometry or no frame."""
    if isinstance(frames, (trimesh.Trimesh, trimesh.PointCloud, Surface, str)) or (
            isinstance(frames, np.ndarray) and frames.ndim != 3):
        raise InvalidGeometryError(f"frames: a list of geometries (or a (T, N, 3) array), got one "
                                   f"{type(frames).__name__}" + (f" of shape {frames.shape}"
                                                                 if isinstance(frames, np.ndarray) else ""))
    frames = list(frames) if frames is not None else []
    if not frames:
        raise InvalidGeometryError("frames: a sequence needs at least one frame")
    seen: dict[int, Surface] = {}
    return [seen[id(f)] if id(f) in seen else seen.setdefault(id(f), as_surface(f, name=f"frames[{i}]"))
            for i, f in enumerate(frames)]


def check_request(template, surfaces: list[Surface], params: SequenceParams, landmarks) -> None:
    """The template and the landmarks against params.urshape (an urshape is built from the frames and has no vertex
    numbering of its own), and with no template the landmarks against frame 0 (the template then). Raises
    InvalidGeometryError or InvalidLandmarksError."""
    if template is not None and params.urshape:
        raise InvalidGeometryError("template: params.urshape builds the template from the frames; pass no template, "
                                   "or urshape=False")
    if landmarks is not None and params.urshape and len(surfaces) > 1:
        raise InvalidLandmarksError("landmarks index the template's vertices: they need a template (or the first "
                                    "frame as it), not an urshape")
    if template is None and landmarks is not None:
        check_sequence_landmarks(landmarks, len(surfaces[0].vertices), len(surfaces))


def check_sequence_landmarks(landmarks, num_template: int, num_frames: int):
    """(template vertex indices (L,) int64, target points (T, L, 3), NaN where a landmark is absent in a frame) of
    `landmarks`, checked against a template of `num_template` vertices and `num_frames` frames; (None, None) for
    none. Raises InvalidLandmarksError (±inf is an error, NaN is 'absent')."""
    if landmarks is None:
        return None, None
    try:
        idx, pts = landmarks
        pts = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidLandmarksError("landmarks must be (template_indices (L,), points (T, L, 3))") from exc
    if pts.ndim != 3 or pts.shape[0] != num_frames or pts.shape[2] != 3:
        raise InvalidLandmarksError(f"landmark points must have shape (T={num_frames}, L, 3); got {pts.shape}")
    filled = np.where(np.isnan(pts), 0.0, pts)
    for t in range(num_frames):
        check_landmarks((idx, filled[t]), num_template)
    idx, _ = check_landmarks((idx, filled[0]), num_template)
    if idx is None:
        return None, None
    return idx, pts
