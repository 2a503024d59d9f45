"""Scheduled faults of a simulated rig (the rig file's `sim.faults`).

Each fault fires on the sim clock at `at_s` after the run's first laser pulse, and acts on the
simulated device the way the real failure would look from the orchestrator's side: a dropped
TCP connection, damaged bytes, a callback the Vantage skips, a silent serial port, a latched
laser error, a protective stop, a pose stream that stops. The orchestrator is never told; it has to notice.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

from drivers.interfaces import LaserPulse
from sim_backends.clock import SimClock
from sim_backends.laser import SimOpotekLaser
from sim_backends.robot import SimRobot
from sim_backends.scanner import SimVantageServer
from sim_backends.settings import (
    FrameDropFault,
    LaserFaultFault,
    LaserSerialTimeoutFault,
    RobotPoseStallFault,
    RobotProtectiveStopFault,
    RobotSafetyStopFault,
    ScannerBadHeaderFault,
    ScannerCorruptFrameFault,
    ScannerDisconnectFault,
    ScannerSkipCallbackFault,
    SimFault,
)


class FaultInjector:
    def __init__(self, faults: Sequence[SimFault], clock: SimClock, laser: SimOpotekLaser, robot: SimRobot,
                 server: SimVantageServer, prf_hz: float) -> None:
        self.faults = list(faults)
        self.clock, self.laser, self.robot, self.server = clock, laser, robot, server
        self.prf_hz = prf_hz
        self.fired: list[tuple[int, str]] = []
        self._first_pulse_ns: int | None = None
        if self.faults:
            laser.add_pulse_listener(self._on_pulse)

    def _on_pulse(self, pulse: LaserPulse) -> None:
        if self._first_pulse_ns is not None:
            return
        self._first_pulse_ns = pulse.t_ns
        for fault in self.faults:
            # just before the pulse at that instant, so a fault at a whole number of periods hits that pulse
            self.clock.call_at(pulse.t_ns + int(round(fault.at_s * 1e9)) - 1, self._firing(fault))

    def _firing(self, fault: SimFault) -> Callable[[int], None]:
        return lambda _t_ns: self._fire(fault)

    def _fire(self, fault: SimFault) -> None:
        self.fired.append((self.clock.now_ns(), fault.kind))
        if isinstance(fault, ScannerDisconnectFault):
            self.server.refuse_connections_for(max(1, math.ceil(fault.duration_s * self.prf_hz)))
        elif isinstance(fault, ScannerCorruptFrameFault):
            self.server.corrupt_next(fault.corruption)
        elif isinstance(fault, ScannerBadHeaderFault):
            self.server.bad_header_speed(fault.count, fault.sound_speed_m_s)
        elif isinstance(fault, ScannerSkipCallbackFault):
            self.server.skip_callbacks(fault.count)
        elif isinstance(fault, FrameDropFault):
            self.server.skip_next(fault.count)
        elif isinstance(fault, LaserSerialTimeoutFault):
            self.laser.set_unresponsive(True)
        elif isinstance(fault, LaserFaultFault):
            if fault.interlock:
                self.laser.open_interlock()
            else:
                self.laser.report_error(fault.code, fault.text)
        elif isinstance(fault, RobotProtectiveStopFault):
            self.robot.trip_protective_stop()
        elif isinstance(fault, RobotSafetyStopFault):
            self.robot.trip(fault.stop)
        elif isinstance(fault, RobotPoseStallFault):
            self.robot.stall_poses(fault.duration_s)
