"""A one-line progress display on stderr for the CLI: redrawn in place on a terminal; in a log, one line per
stage as it ends (its last step: how many iterations it took), so logs stay readable.

    level 1/2, stiffness stage 3/5         iter   7  energy 2.282e-05  [######..............]  29.5 %
"""
from __future__ import annotations

import math
import sys
from typing import TextIO

WIDTH = 20
"""The bar's characters."""


def progress_text(name: str, iteration: int | None, energy: float | None, fraction: float) -> str:
    """One progress line: the stage's name, its 1-based iteration, the energy, a bar and the overall %."""
    filled = int(round(max(0.0, min(1.0, fraction)) * WIDTH))
    iter_text = f"iter {iteration:>3}" if iteration is not None else ""
    energy_text = f"energy {energy:.3e}" if energy is not None and math.isfinite(energy) else ""
    return (f"{name:<44} {iter_text:<8}  {energy_text:<17}  [{'#' * filled}{'.' * (WIDTH - filled)}] "
            f"{fraction * 100:5.1f} %").rstrip()


class ProgressLine:
    def __init__(self, stream: TextIO | None = None):
        self._stream = stream if stream is not None else sys.stderr
        self._tty = self._stream.isatty()
        self._pending: tuple[str, str] | None = None   # in a log: (stage name, its latest line), written as it ends
        self._drawn = False

    def update(self, name: str, iteration: int | None, energy: float | None, fraction: float) -> None:
        """The latest step: `name` the stage ("level 1/2, stiffness stage 3/5"), `iteration` 1-based within it."""
        text = progress_text(name, iteration, energy, fraction)
        if self._tty:
            self._stream.write("\r" + text + "\x1b[K")
            self._drawn = True
            self._stream.flush()
            return
        if self._pending is not None and self._pending[0] != name:
            self._write_pending()
        self._pending = (name, text)

    def _write_pending(self) -> None:
        if self._pending is not None:
            self._stream.write(self._pending[1] + "\n")
            self._stream.flush()
            self._pending = None

    def message(self, text: str) -> None:
        self.close()
        self._stream.write(text + "\n")
        self._stream.flush()

    def close(self) -> None:
        self._write_pending()
        if self._drawn:
            self._stream.write("\n")
            self._stream.flush()
            self._drawn = False
