"""What every detector returns, and the interface a detector implements."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

from drivers.interfaces import ChannelFrame

DetectionLabel = Literal["source", "artifact"]


@dataclass(frozen=True)
class Detection:
    """One waveform found in a frame, positioned in the `probe` frame's image plane.

    `amplitude` is the normalised signal at the detection's peak (0..1; 0 when the peak lies
    outside the recorded aperture); the selection rule weighs it against `score`.
    `sound_speed_m_s` is the medium's speed this detection's own arrival times gave, fitted jointly
    with its position (`sound_speed.fit_speed`); NaN where they did not determine one, and then the
    position is the one placed with the frame's assumed speed.
    """

    label: DetectionLabel
    lateral_m: float
    axial_m: float
    score: float
    amplitude: float
    sound_speed_m_s: float = math.nan


@runtime_checkable
class Detector(Protocol):
    name: str

    def detect(self, frame: ChannelFrame) -> list[Detection]:
        """Every detection in the frame (sources and artifacts), in no particular order."""
        ...
