"""
The CPU time of one thread's work, charged to its stages (a node's /diagnostics).

A loop that must keep up with a camera is bounded by the CPU its thread uses per
frame; a sampling profiler attached from outside charges a thread with the time it
stood preempted inside a call (on a loaded host, the middleware's writes wake the
readers, which then take the core), and wall-clock stage times do the same. This
charges each stage with the thread's own CPU time (``time.thread_time_ns``) only.
"""

import time
from typing import Dict, List, Optional, Sequence, Tuple


class CpuByStage:
    """
    Charge the CPU time of the thread that marks to the stages of its work.

    ``mark(stage)`` charges the CPU time the thread used since its previous mark to
    ``stage``; ``unit_done()`` counts one unit of work (a frame set); ``means()``
    gives each stage's CPU per unit, ``stages`` first (in the order of the work), then
    any other in the order first marked. Disabled, both do nothing: reading the thread's
    clock costs a system call, about a microsecond per mark. ``restart()`` (from any
    thread) clears the counts; the marking thread's next mark only starts its clock.
    One thread marks; another may read ``means`` (a copy, which may be one mark
    behind).
    """

    def __init__(self, enabled: bool = False, stages: Sequence[str] = ()) -> None:
        self.enabled = bool(enabled)
        self.stages = tuple(stages)
        self._totals_ns: Dict[str, int] = dict.fromkeys(self.stages, 0)
        self._units = 0
        self._last_ns: Optional[int] = None

    def restart(self) -> None:
        """Clear the counts; the next mark starts the clock again."""
        self._totals_ns = dict.fromkeys(self.stages, 0)
        self._units = 0
        self._last_ns = None

    def set_enabled(self, enabled: bool) -> None:
        """Switch charging on (afresh: the counts are cleared) or off."""
        if enabled and not self.enabled:
            self.restart()
        self.enabled = bool(enabled)

    def mark(self, stage: str) -> None:
        """Charge the thread's CPU time since its previous mark to ``stage``."""
        if not self.enabled:
            return
        now = time.thread_time_ns()
        last, self._last_ns = self._last_ns, now
        if last is not None:
            totals = self._totals_ns
            totals[stage] = totals.get(stage, 0) + now - last

    def unit_done(self) -> None:
        """Count one unit of work (its stages marked)."""
        if self.enabled:
            self._units += 1

    def means(self) -> Tuple[int, Dict[str, float]]:
        """Return (units, stage -> CPU per unit in us), the stages in first-marked order."""
        units, totals = self._units, dict(self._totals_ns)
        if units == 0:
            return 0, {}
        return units, {k: v / units * 1e-3 for k, v in totals.items()}


def format_means(means: Dict[str, float]) -> str:
    """
    Return stage means as one /diagnostics value: 'stage: us, ...' (0.1 us).

    A stage name must not hold ', ' (ValueError): ``parse_means`` splits on it.
    """
    bad = [k for k in means if ', ' in k or not k]
    if bad:
        raise ValueError(f'stage names cannot be empty or hold ", ": {bad}')
    return ', '.join(f'{k}: {v:.1f}' for k, v in means.items())


def parse_means(text: str) -> Dict[str, float]:
    """Return the stage -> us of ``format_means``'s text (ValueError if it is not one)."""
    out: Dict[str, float] = {}
    if not text.strip():
        return out
    for item in text.split(', '):
        stage, sep, value = item.rpartition(': ')
        if not sep or not stage:
            raise ValueError(f'not a stage mean: {item!r}')
        out[stage] = float(value)
    return out


def window_means(before: Tuple[int, Dict[str, float]], after: Tuple[int, Dict[str, float]]
                 ) -> Tuple[int, Dict[str, float]]:
    """
    Return (units, stage -> us per unit) between two readings of the same count.

    Each reading is (units, means) as ``means()`` (or /diagnostics) gave it; the means
    are weighted back into totals, so the window's means are those of the units that
    came between the two. A count that went back (restarted) yields the later reading.
    """
    n0, m0 = before
    n1, m1 = after
    if n1 < n0 or n0 == 0:
        return n1, dict(m1)
    n = n1 - n0
    if n == 0:
        return 0, {}
    stages: List[str] = list(m1) + [k for k in m0 if k not in m1]
    return n, {k: (m1.get(k, 0.0) * n1 - m0.get(k, 0.0) * n0) / n for k in stages}
