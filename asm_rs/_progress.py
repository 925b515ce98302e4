"""Progress on stderr: one bar redrawn in place on a terminal, a line a minute into a log, and
the preparation's progress record."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Literal

_last_log_line = -math.inf  # when the last line went to a stderr that is not a terminal


def mmss(seconds: float) -> str:
    return "--" if not math.isfinite(seconds) else f"{int(seconds) // 60}m{int(seconds) % 60:02d}s"


def progress_line(done: float, text: str, final: bool) -> None:
    """One progress bar on stderr, redrawn in place; into a log file (not a terminal), one
    line a minute."""
    global _last_log_line
    bar = f"[{'#' * int(28 * max(0.0, min(1.0, done))):<28}] {text}"
    if sys.stderr.isatty():
        sys.stderr.write(f"\r{bar} " + ("\n" if final else ""))
    else:
        now = time.perf_counter()
        if not final and now - _last_log_line < 60.0:
            return
        _last_log_line = now
        sys.stderr.write(bar + "\n")
    sys.stderr.flush()


@dataclass(frozen=True)
class PrepareProgress:
    """Where a preparation stands, given to ``progress`` after each chunk (0.01 strain) of
    :meth:`asm_rs.Simulation.prepare` and :meth:`asm_rs.Simulation.prepare_from`."""

    #: "compression" (under shear at the capped rate towards the target), "equilibration"
    #: (sheared at the target) or "done"
    stage: Literal["compression", "equilibration", "done"]
    #: strain since the compression began
    strain: float
    #: pressure p and packing fraction φ now
    pressure: float
    packing_fraction: float
    #: ("pressure", p*) or ("phi", φ*)
    target: tuple[str, float]
    #: fraction of the equilibration strain done (0 while compressing)
    equilibrated: float
    #: seconds since the preparation began, and the estimated seconds left (NaN while
    #: compressing: the strain to the target is not known in advance)
    elapsed: float
    eta: float

    def text(self) -> str:
        kind, value = self.target
        now = f"p {max(self.pressure, 0.0):.4g} of {value:g}" if kind == "pressure" else f"phi {self.packing_fraction:.5f} of {value:g}"
        if kind == "pressure":
            now += f", phi {self.packing_fraction:.5f}"
        return (f"preparing: {self.stage}, {now}, strain {self.strain:.3f}, {mmss(self.elapsed)} "
                f"elapsed, {mmss(self.eta)} left")

    def fraction(self) -> float:
        """A rough fraction done for a bar: the compression fills the first half (in log p
        from 1, or in φ), the equilibration the second."""
        kind, value = self.target
        if self.stage == "compression":
            if kind == "pressure":
                c = math.log1p(max(self.pressure, 0.0)) / math.log1p(value)
            else:
                c = self.packing_fraction / value
            return 0.5 * max(0.0, min(1.0, c))
        return 0.5 + 0.5 * self.equilibrated


def print_progress(p: PrepareProgress) -> None:
    """The default ``progress=True`` of a preparation: a bar on stderr."""
    progress_line(p.fraction(), p.text(), p.stage == "done")
