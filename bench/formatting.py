"""Number formatting shared by the benchmark's Markdown tables."""
from __future__ import annotations

import math


def number(x, digits=2) -> str:
    """A table cell: '-' for None or NaN, 'inf', integers as they are, 100 and up without decimals."""
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, float) and math.isinf(x):
        return "inf"
    if isinstance(x, int):
        return str(x)
    if abs(x) >= 100:
        return f"{x:.0f}"
    return f"{x:.{digits}f}"


def seconds(x) -> str:
    """A duration cell: 2 decimals under 10 s, 1 under 100 s, none above."""
    if x is None:
        return "-"
    return f"{x:.2f}" if x < 10 else f"{x:.1f}" if x < 100 else f"{x:.0f}"
