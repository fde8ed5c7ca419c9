"""Progress of a long stage as log lines, at most one every ``every`` seconds: done of total, the
rate and the time left.

The tqdm bars (``progress=true``) are for a terminal and are off in batch jobs; these lines go to
the log (a job's Hydra log, a SLURM job's output) whatever ``progress`` says, so that a DDPG
episode of several minutes, a GA or a network's epochs show that they move and when they end.
One :class:`RateLog` per stage; call it with the work done so far as often as is convenient (it
only reads a clock until a line is due).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable

#: Seconds between two progress lines of one stage (the first comes after as long).
EVERY_S = 30.0


def duration(seconds: float) -> str:
    """``45 s``, ``3 min 05 s``, ``2 h 07 min``; ``?`` when not finite."""
    if not math.isfinite(seconds):
        return "?"
    s = max(0, round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class RateLog:
    """Logs ``<what>: <done>/<total> <unit> (<pct> %), <rate> <unit>/s, <time> elapsed, ETA <left>[, <note>]``
    when called at least ``every`` seconds (default :data:`EVERY_S`) after the stage started or
    after its last line.

    ``total`` may be changed as the stage learns more (a GA run that stalls early needs fewer
    generations); ``upper_bound`` says the total is a most, not an exact count (early stopping),
    and the line then gives the time left as "at most". ``note`` (a string, or a callable only
    evaluated when a line is written) adds what the stage knows (best fitness, epoch)."""

    def __init__(self, log: logging.Logger, what: str, total: float, unit: str, every: float | None = None,
                 upper_bound: bool = False, clock: Callable[[], float] = time.monotonic):
        self.log, self.what, self.total, self.unit = log, what, total, unit
        self.every = float(EVERY_S if every is None else every)
        self.upper_bound, self.clock = upper_bound, clock
        self.start = self.last = clock()
        self.lines = 0

    def __call__(self, done: float, note: str | Callable[[], str] = "") -> bool:
        """Write a line if one is due; True when it did."""
        now = self.clock()
        if now - self.last < self.every:
            return False
        self.last = now
        elapsed = now - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        left = (self.total - done) / rate if rate > 0 else math.inf
        pct = f" ({100 * done / self.total:.0f} %)" if self.total else ""
        note = note() if callable(note) else note
        self.log.info("%s: %s/%s %s%s, %s %s/s, %s elapsed, ETA %s%s%s", self.what, _count(done), _count(self.total),
                      self.unit, pct, _count(rate), self.unit, duration(elapsed), "at most " if self.upper_bound else "",
                      duration(left), f", {note}" if note else "")
        self.lines += 1
        return True


def _count(x: float) -> str:
    return f"{x:.0f}" if abs(x) >= 10 or float(x).is_integer() else f"{x:.2g}"
