"""deformreg's solver: deformable ICP on a deformation graph, solved with sparse Gauss-Newton.

    import solver
    result = solver.register(source, target, params=solver.RegistrationParams(), landmarks=None, progress=None)

The numerics only: numpy, scipy and trimesh; never the web layer.
"""
from .errors import (
    DeformregError,
    InvalidGeometryError,
    InvalidLandmarksError,
    RegistrationCancelled,
    UnsupportedFormatError,
)
from .geometry import Surface, as_surface, validate_surface
from .io import SUPPORTED_FORMATS, format_from_name, load_landmarks, load_surface, sniff_format
from .params import RegistrationParams
from .registration import register
from .result import Progress, RegistrationResult
from .sequence import FrameResult, SequenceParams, SequenceProgress, SequenceResult, register_sequence

__all__ = [
    "DeformregError", "InvalidGeometryError", "InvalidLandmarksError", "RegistrationCancelled",
    "UnsupportedFormatError", "Surface", "as_surface", "validate_surface", "SUPPORTED_FORMATS",
    "format_from_name", "load_landmarks", "load_surface", "sniff_format", "RegistrationParams",
    "register", "Progress", "RegistrationResult",
    "register_sequence", "SequenceParams", "SequenceResult", "FrameResult", "SequenceProgress",
]
