"""Typed errors raised by the solver.

    DeformregError
     ├── InvalidGeometryError   the input surface cannot be registered (NaN, too few points, bad faces, ...)
     │    └── UnsupportedFormatError   the file type is not one we read
     ├── InvalidLandmarksError  landmark indices or points are malformed
     └── RegistrationCancelled  the progress callback asked to stop
"""


class DeformregError(Exception):
    """Base class of every error the solver raises on purpose."""


class InvalidGeometryError(DeformregError, ValueError):
    """The geometry is unusable; the message says why, in terms a user understands."""


class UnsupportedFormatError(InvalidGeometryError):
    """The file extension or content is not a format we can read."""


class InvalidLandmarksError(DeformregError, ValueError):
    """Landmarks are malformed: wrong shapes, indices out of range, non-finite points."""


class RegistrationCancelled(DeformregError):
    """Raised by a progress callback (or on its behalf) to stop a registration."""
