"""Which trigger-box pulse a scanner frame recorded: by time first, ids second.

The Vantage's pulse id is its own count of callbacks (plus an offset) and the trigger box's is its
own count of sync edges; nothing ties the two. Matching ids alone would let one skipped callback
shift every later frame onto the pulse 100 ms before it, silently. So a frame pairs only with a
pulse whose time agrees with the frame's own stamp within the protocol's tolerance (less than half
a laser period, so at most one pulse can agree). The id difference is learnt from the first pair
(the counts are aligned at start) and then checked on every frame: a pulse that agrees in time but
not in id means the counts slipped; the pairing realigns and reports it, and the caller counts it
toward the watchdog's limit. A frame no pulse agrees with is left unpaired, never given a
neighbour's pulse.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from drivers.interfaces import ChannelFrame, DeviceTimeout, LaserPulse

PairingKind = Literal["paired", "aligned", "realigned", "missing"]


@dataclass(frozen=True)
class Pairing:
    """The outcome for one frame: the pulse it recorded (None: no pulse agrees in time)."""

    kind: PairingKind
    pulse: LaserPulse | None
    detail: str = ""

    @property
    def is_mismatch(self) -> bool:
        return self.kind in ("realigned", "missing")


class PulsePairing:
    """Pairs each frame with the trigger box's pulse of the same instant."""

    def __init__(self, next_pulse: Callable[[float], LaserPulse], tolerance_ns: int, pulse_timeout_s: float,
                 scanner_lag_ns: int = 0) -> None:
        if tolerance_ns <= 0:
            raise ValueError("tolerance_ns must be positive")
        self._next_pulse = next_pulse
        self.tolerance_ns = tolerance_ns
        self.pulse_timeout_s = pulse_timeout_s
        self.scanner_lag_ns = scanner_lag_ns
        self.id_offset: int | None = None   # box pulse id minus the scanner's, once aligned
        self.pulses_without_frame = 0       # box pulses no frame agreed with (their frames were lost)
        self._pending: list[LaserPulse] = []

    def pair(self, frame: ChannelFrame) -> Pairing:
        t_ns = frame.t_ns + self.scanner_lag_ns   # the frame's pulse time by the scanner's own stamp
        earliest_ns = t_ns - self.tolerance_ns
        # Read pulses until one reaches this frame's window; later ones stay for later frames.
        while not any(p.t_ns >= earliest_ns for p in self._pending):
            try:
                self._pending.append(self._next_pulse(self.pulse_timeout_s))
            except DeviceTimeout:
                break
        stale = [p for p in self._pending if p.t_ns < earliest_ns]
        self.pulses_without_frame += len(stale)
        self._pending = [p for p in self._pending if p.t_ns >= earliest_ns]
        candidates = [p for p in self._pending if abs(p.t_ns - t_ns) <= self.tolerance_ns]
        expected = None if self.id_offset is None else frame.pulse_id + self.id_offset
        if not candidates:
            nearest = min(self._pending + stale, key=lambda p: abs(p.t_ns - t_ns), default=None)
            seen = (f"; the nearest box pulse, {nearest.pulse_id}, is {(nearest.t_ns - t_ns) / 1e6:+.1f} ms away"
                    if nearest is not None else "; no box pulse arrived")
            return Pairing("missing", None, f"no trigger-box pulse within {self.tolerance_ns / 1e6:g} ms of frame "
                           f"{frame.frame_counter} (scanner pulse id {frame.pulse_id}){seen}")
        pulse = min(candidates, key=lambda p: abs(p.t_ns - t_ns))
        self._pending.remove(pulse)
        dt_ms = (pulse.t_ns - t_ns) / 1e6
        offset = pulse.pulse_id - frame.pulse_id
        if self.id_offset is None:
            self.id_offset = offset
            return Pairing("aligned", pulse, f"box pulse id = scanner pulse id {offset:+d} (first pair: frame "
                           f"{frame.frame_counter}, box pulse {pulse.pulse_id}, {dt_ms:+.3f} ms apart)")
        if pulse.pulse_id == expected:
            return Pairing("paired", pulse)
        self.id_offset = offset
        return Pairing("realigned", pulse, f"frame {frame.frame_counter} says scanner pulse {frame.pulse_id}, "
                       f"i.e. box pulse {expected}, but box pulse {pulse.pulse_id} is the one {dt_ms:+.3f} ms from "
                       f"its stamp: the counts slipped by {pulse.pulse_id - (expected or 0):+d}; paired by time "
                       f"and realigned")
