"""The run's safety state machine: one owner for the transitions, one stop sequence for every exit.

idle -> connected -> armed -> emitting -> stopping -> safe. Emission is allowed only in
`emitting`, which is entered only from `armed` with a sweep about to run. Whatever ends the run
(success, fault, Ctrl-C, exception) goes through `safe_stop`: stop emission, stop the robot,
then the caller finishes the recording. Every transition is reported to a listener (the
recorder's `/events`).
"""

from __future__ import annotations

import enum
import logging
from collections.abc import Callable

from drivers.interfaces import Laser, Robot

log = logging.getLogger(__name__)


class SafetyState(enum.Enum):
    IDLE = "idle"
    CONNECTED = "connected"
    ARMED = "armed"
    EMITTING = "emitting"
    STOPPING = "stopping"
    SAFE = "safe"


_ALLOWED: dict[SafetyState, set[SafetyState]] = {
    SafetyState.IDLE: {SafetyState.CONNECTED, SafetyState.STOPPING},
    SafetyState.CONNECTED: {SafetyState.ARMED, SafetyState.STOPPING},
    SafetyState.ARMED: {SafetyState.EMITTING, SafetyState.CONNECTED, SafetyState.STOPPING},
    SafetyState.EMITTING: {SafetyState.ARMED, SafetyState.STOPPING},
    SafetyState.STOPPING: {SafetyState.SAFE},
    SafetyState.SAFE: set(),
}


class SafetyViolation(Exception):
    """A transition the state machine does not allow (a programming error, never a device fault)."""


class SafetyController:
    def __init__(self, laser: Laser, robot: Robot, on_transition: Callable[[SafetyState, SafetyState, str], None]):
        self.laser = laser
        self.robot = robot
        self.state = SafetyState.IDLE
        self._on_transition = on_transition
        self.stop_actions: list[str] = []

    def to(self, new: SafetyState, reason: str = "") -> None:
        if new not in _ALLOWED[self.state]:
            raise SafetyViolation(f"{self.state.value} -> {new.value} is not allowed")
        old, self.state = self.state, new
        self._on_transition(old, new, reason)

    def start_emission(self) -> None:
        if self.state is not SafetyState.ARMED:
            raise SafetyViolation(f"emission requested in state {self.state.value}")
        self.laser.start_emission()
        self.to(SafetyState.EMITTING, "sweep running")

    def stop_emission(self) -> None:
        self.laser.stop_emission()
        if self.state is SafetyState.EMITTING:
            self.to(SafetyState.ARMED, "sweep finished")

    def safe_stop(self, reason: str) -> None:
        """Emission off first (the laser is the hazard that outlives motion), then the robot."""
        if self.state is SafetyState.SAFE:
            return
        if self.state is not SafetyState.STOPPING:
            self.to(SafetyState.STOPPING, reason)
        for action, fn in (("stop_emission", self.laser.stop_emission), ("stop_robot", self.robot.stop),
                           ("disarm_laser", self.laser.disarm)):
            try:
                fn()
                self.stop_actions.append(action)
            except Exception as exc:  # the stop sequence must run to the end whatever fails
                log.error("safe stop: %s failed: %s", action, exc)
                self.stop_actions.append(f"{action} failed: {exc}")
        self.to(SafetyState.SAFE, reason)
