"""Detector -> selection -> placement at the run's speed of sound -> validity, frame by frame."""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.interfaces import ChannelFrame
from hil.config import TrackingSpec
from hil.tracking.coherent import element_lateral_m
from hil.tracking.detection import Detection, Detector
from hil.tracking.selection import select_tip
from hil.tracking.sound_speed import SPEED_RANGE_M_S, place_at_speed, speed_in_range
from hil.tracking.validity import ValidityWindow

__all__ = ["SpeedPool", "TipEstimate", "TrackResult", "Tracker"]


@dataclass(frozen=True)
class TipEstimate:
    frame_sequence: int
    detected: bool
    valid: bool
    lateral_m: float
    axial_m: float
    score: float
    amplitude: float
    detector: str
    sound_speed_m_s: float = math.nan     # the speed this tip was placed with


@dataclass(frozen=True)
class TrackResult:
    detections: list[Detection]
    tip: TipEstimate
    chosen: int = -1                       # index into `detections` of the tip's detection; -1 for none
    warning: str = ""                      # why the frame was not tracked, for the run's events


class SpeedPool:
    """The run's estimate of the medium's speed: the median of the tips' own speeds over valid frames.

    Why pooled: the medium does not change during a run, and one frame's fit scatters by a few m/s
    (more for a source far outside the aperture, whose arrival curve shows little curvature); the
    median over the valid frames also ignores the odd frame whose fit locked onto a neighbour.
    """

    def __init__(self, min_frames: int = 5) -> None:
        self.min_frames = min_frames
        self.values: list[float] = []

    def add(self, speed_m_s: float) -> None:
        if math.isfinite(speed_m_s):
            self.values.append(speed_m_s)

    def estimate(self) -> float | None:
        if len(self.values) < self.min_frames:
            return None
        return float(statistics.median(self.values))

    def reset(self) -> None:
        self.values.clear()


class Tracker:
    def __init__(self, detector: Detector, spec: TrackingSpec) -> None:
        self.detector = detector
        self.spec = spec
        self.validity = ValidityWindow(spec.validity)
        self.speeds = SpeedPool()

    def reset(self) -> None:
        """Forget the window (after a gap in the frame stream, the last frames are not consecutive).

        The speed pool stays: the medium is the same after a gap.
        """
        self.validity.reset()

    def placement_speed(self, assumed_m_s: float, own_m_s: float) -> float:
        """The speed a tip is placed with: the protocol's choice, the run's estimate once it has one."""
        mode = self.spec.sound_speed
        if mode == "assumed":
            return assumed_m_s
        if not isinstance(mode, str):
            return float(mode)
        pooled = self.speeds.estimate()
        if pooled is not None:
            return pooled
        return own_m_s if math.isfinite(own_m_s) else assumed_m_s

    def track(self, frame: ChannelFrame) -> TrackResult:
        if not speed_in_range(frame.sound_speed_m_s):
            self.validity.update(False)
            lo, hi = SPEED_RANGE_M_S
            tip = TipEstimate(frame.frame_counter, False, False, 0.0, 0.0, 0.0, 0.0, self.detector.name)
            return TrackResult([], tip, warning=f"frame {frame.frame_counter}: header sound speed "
                               f"{frame.sound_speed_m_s} m/s is not in {lo:.0f}-{hi:.0f}: not tracked")
        found = self.detector.detect(frame)
        xe = element_lateral_m(frame).astype(np.float64)
        return self.track_detections(frame.frame_counter, found, frame.sound_speed_m_s, xe)

    def track_detections(self, frame_sequence: int, found: list[Detection], assumed_m_s: float = math.nan,
                         element_lateral_m: npt.NDArray[np.float64] | None = None) -> TrackResult:
        chosen = select_tip(found, self.spec.selection)
        if chosen is None:
            self.validity.update(False)
            tip = TipEstimate(frame_sequence, False, False, 0.0, 0.0, 0.0, 0.0, self.detector.name)
            return TrackResult(found, tip)
        own = chosen.sound_speed_m_s
        speed = self.placement_speed(assumed_m_s, own)
        placed_at = own if math.isfinite(own) else assumed_m_s   # the speed the detection's position assumes
        x, z = chosen.lateral_m, chosen.axial_m
        if element_lateral_m is not None and speed != placed_at:
            x, z = place_at_speed(x, z, placed_at, speed, element_lateral_m)
        valid = self.validity.update(True, chosen.score, x, z)
        if valid:
            self.speeds.add(own)
        tip = TipEstimate(frame_sequence, True, valid, x, z, chosen.score, chosen.amplitude, self.detector.name,
                          speed)
        return TrackResult(found, tip, next(k for k, d in enumerate(found) if d is chosen))
