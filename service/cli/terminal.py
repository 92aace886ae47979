"""A one-line progress display on stderr for the CLI (redrawn in place on a terminal,
one line per stage otherwise, so logs stay readable)."""
from __future__ import annotations

import math
import sys
from typing import TextIO


class ProgressLine:
    def __init__(self, stream: TextIO | None = None):
        self._stream = stream if stream is not None else sys.stderr
        self._tty = self._stream.isatty()
        self._last_key: tuple | None = None
        self._drawn = False

    def update(self, stage: str, stage_index: int, num_stages: int, iteration: int,
               energy: float | None, fraction: float) -> None:
        width = 20
        filled = int(round(max(0.0, min(1.0, fraction)) * width))
        where = f"stage {stage_index + 1}/{num_stages}" if stage == "deform" else ""
        energy_text = f"energy {energy:.3e}" if energy is not None and math.isfinite(energy) else ""
        text = (f"{stage:<8} {where:<11} iter {iteration:>3}  {energy_text:<18} "
                f"[{'#' * filled}{'.' * (width - filled)}] {fraction * 100:5.1f}%")
        if self._tty:
            self._stream.write("\r" + text)
            self._drawn = True
        else:
            key = (stage, stage_index)
            if key == self._last_key:
                return
            self._last_key = key
            self._stream.write(text + "\n")
        self._stream.flush()

    def message(self, text: str) -> None:
        self.close()
        self._stream.write(text + "\n")
        self._stream.flush()

    def close(self) -> None:
        if self._drawn:
            self._stream.write("\n")
            self._stream.flush()
            self._drawn = False
