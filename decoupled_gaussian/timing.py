"""Seconds per step of a stage, as the ``timings`` of its ``report.json`` entry."""
from __future__ import annotations

import time


class StepTimer:
    """Times consecutive steps: each :meth:`lap` closes the step that began at the previous lap (or at the start).

    Laps cover the stage without gaps, so a stage's steps add up to its total.
    """

    def __init__(self):
        self.start = self._last = time.time()
        self.timings: dict[str, float] = {}

    def lap(self, step: str) -> None:
        """Record ``{step}_s``: the seconds since the previous lap."""
        now = time.time()
        self.timings[f"{step}_s"] = now - self._last
        self._last = now

    def total(self) -> float:
        """Seconds since the timer started."""
        return time.time() - self.start
