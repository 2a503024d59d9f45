"""The trapezoidal velocity profile of a linear move, as a UR controller executes `moveL`.

Used by the simulated robot to integrate motion and by the planner to predict durations, so
that the two can never disagree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TrapezoidProfile:
    """Accelerate at `accel_m_s2` to `speed_m_s`, cruise, decelerate; triangular when too short."""

    length_m: float
    speed_m_s: float
    accel_m_s2: float

    def __post_init__(self) -> None:
        if not (self.length_m >= 0 and self.speed_m_s > 0 and self.accel_m_s2 > 0):
            raise ValueError("a profile needs length >= 0, speed > 0 and acceleration > 0")

    @property
    def peak_speed_m_s(self) -> float:
        return min(self.speed_m_s, math.sqrt(self.length_m * self.accel_m_s2))

    @property
    def ramp_s(self) -> float:
        return self.peak_speed_m_s / self.accel_m_s2

    @property
    def duration_s(self) -> float:
        v = self.peak_speed_m_s
        if v == 0:
            return 0.0
        ramp_m = v * v / self.accel_m_s2  # both ramps together
        return 2 * self.ramp_s + (self.length_m - ramp_m) / v

    def distance_m(self, t_s: float) -> float:
        """Distance travelled `t_s` after the start (clamped to the move)."""
        v, a, ramp = self.peak_speed_m_s, self.accel_m_s2, self.ramp_s
        total = self.duration_s
        if t_s <= 0:
            return 0.0
        if t_s >= total:
            return self.length_m
        if t_s < ramp:
            return 0.5 * a * t_s * t_s
        if t_s <= total - ramp:
            return 0.5 * a * ramp * ramp + v * (t_s - ramp)
        remaining = total - t_s
        return self.length_m - 0.5 * a * remaining * remaining

    def speed_at(self, t_s: float) -> float:
        v, a, ramp, total = self.peak_speed_m_s, self.accel_m_s2, self.ramp_s, self.duration_s
        if t_s <= 0 or t_s >= total:
            return 0.0
        if t_s < ramp:
            return a * t_s
        if t_s <= total - ramp:
            return v
        return a * (total - t_s)
