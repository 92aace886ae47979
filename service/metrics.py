"""Prometheus text exposition (format 0.0.4) without a client library: a histogram and the renderer.

GET /metrics shows jobs by state and queue length (from the store), worker slots, and the
durations of the jobs this process has finished (a histogram per terminal status).
"""
from __future__ import annotations

import bisect
import threading
from collections.abc import Iterable, Mapping

DURATION_BUCKETS_S = (0.5, 1, 2, 5, 10, 30, 60, 120, 300, 600, 1800, 3600)
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class Histogram:
    """Cumulative-bucket histogram, one series per label value; thread-safe."""

    def __init__(self, buckets: Iterable[float] = DURATION_BUCKETS_S):
        self.buckets = tuple(sorted(buckets))
        self._lock = threading.Lock()
        self._series: dict[str, tuple[list[int], list[float]]] = {}  # label -> (bucket counts, [sum, count])

    def observe(self, label: str, value: float) -> None:
        with self._lock:
            counts, totals = self._series.setdefault(label, ([0] * (len(self.buckets) + 1), [0.0, 0]))
            counts[bisect.bisect_left(self.buckets, value)] += 1
            totals[0] += value
            totals[1] += 1

    def render(self, name: str, label_name: str, help_text: str) -> list[str]:
        lines = [f"# HELP {name} {help_text}", f"# TYPE {name} histogram"]
        with self._lock:
            for label, (counts, (total, count)) in sorted(self._series.items()):
                running = 0
                for bound, n in zip((*self.buckets, float("inf")), counts):
                    running += n
                    le = "+Inf" if bound == float("inf") else _num(bound)
                    lines.append(f'{name}_bucket{{{label_name}="{label}",le="{le}"}} {running}')
                lines.append(f'{name}_sum{{{label_name}="{label}"}} {_num(total)}')
                lines.append(f'{name}_count{{{label_name}="{label}"}} {count}')
        return lines


def gauge(name: str, help_text: str, values: Mapping[str, float] | float, label_name: str = "") -> list[str]:
    lines = [f"# HELP {name} {help_text}", f"# TYPE {name} gauge"]
    if isinstance(values, Mapping):
        lines += [f'{name}{{{label_name}="{k}"}} {_num(v)}' for k, v in sorted(values.items())]
    else:
        lines.append(f"{name} {_num(values)}")
    return lines


def _num(value: float) -> str:
    return repr(float(value)) if isinstance(value, float) and not value.is_integer() else str(int(value))
