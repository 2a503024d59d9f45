"""Detector -> selection -> validity, frame by frame."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.interfaces import ChannelFrame
from hil.config import TrackingSpec
from hil.tracking.detection import Detection, Detector
from hil.tracking.selection import select_tip
from hil.tracking.validity import ValidityWindow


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


@dataclass(frozen=True)
class TrackResult:
    detections: list[Detection]
    tip: TipEstimate


class Tracker:
    def __init__(self, detector: Detector, spec: TrackingSpec) -> None:
        self.detector = detector
        self.spec = spec
        self.validity = ValidityWindow(spec.validity)

    def reset(self) -> None:
        """Forget the window (after a gap in the frame stream, the last frames are not consecutive)."""
        self.validity.reset()

    def track(self, frame: ChannelFrame) -> TrackResult:
        found = self.detector.detect(frame)
        return self.track_detections(frame.frame_counter, found)

    def track_detections(self, frame_sequence: int, found: list[Detection]) -> TrackResult:
        chosen = select_tip(found, self.spec.selection)
        if chosen is None:
            self.validity.update(False)
            tip = TipEstimate(frame_sequence, False, False, 0.0, 0.0, 0.0, 0.0, self.detector.name)
        else:
            valid = self.validity.update(True, chosen.score, chosen.lateral_m, chosen.axial_m)
            tip = TipEstimate(
                frame_sequence, True, valid, chosen.lateral_m, chosen.axial_m, chosen.score, chosen.amplitude,
                self.detector.name,
            )
        return TrackResult(found, tip)
