"""The validity rule: a tip is tracked only when it was seen steadily over the last frames.

From the study: detected with score > 0.7 in each of the last 5 frames and moved less than 10 mm
across them (both numbers from the protocol file). It trades a few rejected frames at the start
and after a dropout for never reporting a one-frame jump to an artifact.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from hil.config import ValiditySpec


@dataclass(frozen=True)
class _Seen:
    detected: bool
    score: float
    lateral_m: float
    axial_m: float


class ValidityWindow:
    def __init__(self, spec: ValiditySpec) -> None:
        self.spec = spec
        self._window: deque[_Seen] = deque(maxlen=spec.window_frames)

    def reset(self) -> None:
        self._window.clear()

    def update(self, detected: bool, score: float = 0.0, lateral_m: float = 0.0, axial_m: float = 0.0) -> bool:
        """Add this frame's chosen tip (or its absence); True when the current tip is valid."""
        self._window.append(_Seen(detected, score, lateral_m, axial_m))
        if len(self._window) < self.spec.window_frames:
            return False
        if not all(s.detected and s.score > self.spec.min_score for s in self._window):
            return False
        limit_m = self.spec.max_motion_mm / 1000.0
        points = list(self._window)
        return all(
            math.hypot(a.lateral_m - b.lateral_m, a.axial_m - b.axial_m) < limit_m
            for i, a in enumerate(points) for b in points[i + 1:]
        )
