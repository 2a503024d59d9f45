"""The device interfaces the orchestrator is written against, and the data they produce.

Each interface is a `typing.Protocol`, so a real driver and its simulated counterpart are
interchangeable without sharing a base class. Units are in the names; times are integer
nanoseconds on the host clock unless a name says otherwise.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt


class DeviceError(Exception):
    """A device refused, failed or broke its protocol; the message says which device and why."""


class DeviceTimeout(DeviceError):
    """A device did not answer or deliver within its deadline."""


class LaserFault(DeviceError):
    """The laser reports an error or an open interlock."""


class RobotFault(DeviceError):
    """The robot is in protective or emergency stop, or its controller dropped the program."""


class ScannerError(DeviceError):
    """The scanner stream broke (disconnect beyond the grace period, unrecoverable framing)."""


class ScannerMismatch(ScannerError):
    """The sender on the scanner's link is not the one this rig expects (wire version, frame shape):
    a set-up error to fix before a run, not a fault during one."""


# ---------------------------------------------------------------------------------------------
# Clock
# ---------------------------------------------------------------------------------------------


@runtime_checkable
class Clock(Protocol):
    """The host clock every stamp is expressed on.

    In simulation the clock is virtual and the thread that sleeps on it drives the simulated
    world forward; on a real rig it is the wall clock.
    """

    def now_ns(self) -> int: ...

    def sleep_until_ns(self, t_ns: int) -> None: ...


# ---------------------------------------------------------------------------------------------
# Robot
# ---------------------------------------------------------------------------------------------


class TcpPose(NamedTuple):
    """A UR pose: position of the TCP in `base` (m) and its orientation as a rotation vector (rad)."""

    x_m: float
    y_m: float
    z_m: float
    rx_rad: float
    ry_rad: float
    rz_rad: float

    @property
    def position_m(self) -> tuple[float, float, float]:
        return (self.x_m, self.y_m, self.z_m)


@dataclass(frozen=True)
class PathWaypoint:
    """One segment end of a `move_path`: linear motion to `pose` with its own speed and blend."""

    pose: TcpPose
    speed_m_s: float
    accel_m_s2: float
    blend_m: float = 0.0


@dataclass(frozen=True)
class PoseSample:
    """One sample of the robot's pose stream (500 Hz on a UR5e), stamped on the host clock."""

    t_ns: int
    pose: TcpPose
    controller_time_s: float = math.nan  # the controller's own timestamp, before offset correction


@dataclass(frozen=True)
class SafetyCause:
    """A named reason the arm cannot run: `code` for /events, `text`, and the operator's `action`."""

    code: str
    text: str
    action: str


@dataclass(frozen=True)
class RobotState:
    connected: bool
    program_running: bool
    protective_stop: bool
    emergency_stop: bool
    moving: bool
    causes: tuple[SafetyCause, ...] = ()  # what keeps the arm from running, as its controller says

    @property
    def healthy(self) -> bool:
        return (self.connected and self.program_running and not (self.protective_stop or self.emergency_stop)
                and not self.causes)

    @property
    def summary(self) -> str:
        """One line for a person: the named causes, else what is missing."""
        if self.causes:
            return "; ".join(c.text for c in self.causes)
        if not self.connected:
            return "connection to the controller lost"
        if self.protective_stop:
            return "protective stop"
        if self.emergency_stop:
            return "emergency stop"
        if not self.program_running:
            return "control script not running (stopped on the pendant or by the controller)"
        return "ready"


@runtime_checkable
class Robot(Protocol):
    """A position-controlled arm that moves the tool tip (the TCP is set to the tip)."""

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def set_tcp(self, tcp_offset: TcpPose) -> None:
        """Set the TCP to the tool tip, relative to the flange."""
        ...

    def tcp_pose(self) -> TcpPose: ...

    def move_linear(self, pose: TcpPose, speed_m_s: float, accel_m_s2: float, asynchronous: bool = False) -> None:
        ...

    def move_path(self, waypoints: Sequence[PathWaypoint], asynchronous: bool = False) -> None: ...

    def motion_done(self) -> bool:
        """True once the last commanded motion has finished (or was stopped)."""
        ...

    def stop(self, decel_m_s2: float = 2.0) -> None:
        """Decelerate to standstill now (`stopL`); safe to call in any state, more than once."""
        ...

    def state(self) -> RobotState: ...

    def drain_poses(self) -> list[PoseSample]:
        """Every pose sample since the previous call, oldest first."""
        ...


# ---------------------------------------------------------------------------------------------
# Laser and trigger
# ---------------------------------------------------------------------------------------------


class LaserState(enum.Enum):
    OFF = "off"              # connected, flash lamp idle or warming
    STANDBY = "standby"      # ready to arm
    ARMED = "armed"          # flash lamp running, Q-switch closed: no emission
    EMITTING = "emitting"    # Q-switch open: pulses leave the fibre
    FAULT = "fault"


@dataclass(frozen=True)
class LaserStatus:
    state: LaserState
    wavelength_nm: float
    prf_hz: float
    interlock_closed: bool
    fault: str | None = None
    energy_mj: float = math.nan
    firmware: str = ""


@dataclass(frozen=True)
class LaserPulse:
    """One laser pulse: its running id and when it left the laser, on the host clock."""

    pulse_id: int
    t_ns: int
    energy_mj: float = math.nan


@runtime_checkable
class Laser(Protocol):
    """A pulsed laser whose emission the orchestrator gates (class 4: emission off is the safe state)."""

    def connect(self) -> None: ...

    def close(self) -> None:
        """Stop emission (best effort) and release the port."""
        ...

    def status(self) -> LaserStatus: ...

    def set_wavelength_nm(self, wavelength_nm: float) -> None: ...

    def arm(self) -> None: ...

    def disarm(self) -> None: ...

    def start_emission(self) -> None: ...

    def stop_emission(self) -> None:
        """Close the Q-switch; safe to call in any state, more than once."""
        ...


@runtime_checkable
class PulseTrigger(Protocol):
    """Reports every pulse with its id and time (a trigger box, or the laser's own sync counter)."""

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def next_pulse(self, timeout_s: float) -> LaserPulse:
        """The next pulse, oldest first; raises `DeviceTimeout` when none arrives in time."""
        ...


# ---------------------------------------------------------------------------------------------
# Scanner
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ChannelFrame:
    """One acquisition of raw channel data, as the scanner recorded it after one laser pulse.

    `samples` is int16, shape (n_samples, n_channels): row = time sample, column = element.
    Element i sits at lateral (i - (n_channels - 1) / 2) * element_pitch_m, depth 0.
    """

    samples: npt.NDArray[np.int16]
    fs_hz: float
    sound_speed_m_s: float
    element_pitch_m: float
    t0_s: float                 # time of sample 0 after the pulse
    frame_counter: int          # the scanner's own running frame number
    pulse_id: int               # trigger count the scanner saw for this acquisition
    t_ns: int                   # trigger time on the scanner's clock

    @property
    def n_samples(self) -> int:
        return int(self.samples.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.samples.shape[1])


@dataclass
class ScannerStats:
    frames_received: int = 0
    frames_dropped: int = 0      # gaps in the scanner's frame counter
    frames_corrupt: int = 0      # rejected for bad magic, length or checksum
    reconnects: int = 0
    notes: list[str] = field(default_factory=list)


@runtime_checkable
class Scanner(Protocol):
    """A scanner that streams one `ChannelFrame` per trigger."""

    def connect(self) -> None: ...

    def close(self) -> None: ...

    def next_frame(self, timeout_s: float) -> ChannelFrame:
        """The next frame, oldest first; raises `DeviceTimeout` when none arrives in time."""
        ...

    def stats(self) -> ScannerStats: ...
