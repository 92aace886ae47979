"""The public entry point: validate, normalize, pre-align, deform, report."""
from __future__ import annotations


def register(source, target, params=None, landmarks=None, progress=None):
    raise NotImplementedError("being written")
