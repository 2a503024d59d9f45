"""The rig factory: from a rig file to connected-ready devices behind the `drivers` interfaces.

A real rig gets the real drivers. A simulated rig gets one `SimWorld` and simulated devices that
speak the real wire protocols (the laser and trigger box on pseudo-terminals, the Vantage over
loopback TCP), driven by the same real drivers; only the robot is simulated at the interface.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from drivers.clock import WallClock
from drivers.interfaces import Clock, Laser, PulseTrigger, Robot, Scanner
from hil.config import Protocol, Rig

TruthFn = Callable[[int], tuple[float, float, float]]


@dataclass
class RigDevices:
    clock: Clock
    robot: Robot
    laser: Laser
    trigger: PulseTrigger | None
    scanner: Scanner
    scanner_lag_ns: int = 0                       # applied to scanner stamps (calibrated lag)
    truth_in_probe: TruthFn | None = None         # simulation only: the true tip in `probe`
    world: object | None = None                   # simulation only: the SimWorld, for fault injection
    _closers: list[Callable[[], None]] = field(default_factory=list)
    _closed: bool = False

    def close(self, skip: Sequence[object] = ()) -> None:
        """Release every device and stop the simulated servers; never raises, safe to repeat.

        `skip`: devices not to touch, such as one whose connect never returned (`hil doctor`
        abandons it: its close could wait on the same stuck call).
        """
        if self._closed:
            return
        self._closed = True
        devices: list[Scanner | PulseTrigger | Laser | Robot] = [
            self.scanner, *([self.trigger] if self.trigger else []), self.laser, self.robot]
        closers = [d.close for d in devices if not any(d is s for s in skip)]
        for closer in [*closers, *self._closers]:
            with contextlib.suppress(Exception):  # closing must reach every device
                closer()


def build_devices(rig: Rig, protocol: Protocol, realtime: bool = False, seed: int | None = None,
                  scanner_lag_ns: int = 0) -> RigDevices:
    if rig.kind == "sim":
        from sim_backends.rig import build_sim_devices

        assert rig.sim is not None  # guaranteed by the rig model
        sim = build_sim_devices(
            rig.sim, tool_rotation_deg=rig.tool_rotation_deg,
            nominal_probe_mm=rig.nominal_probe_pose_in_base.translation_mm, prf_hz=protocol.laser.prf_hz,
            scanner_grace_s=protocol.watchdog.scanner_grace_s,
            serial_trigger=rig.trigger is None or rig.trigger.kind == "serial_box", realtime=realtime, seed=seed)
        return RigDevices(sim.clock, sim.robot, sim.laser, sim.trigger, sim.scanner, scanner_lag_ns,
                          sim.truth_in_probe, sim.world, sim.closers)
    return _build_real(rig, protocol, scanner_lag_ns)


def _build_real(rig: Rig, protocol: Protocol, scanner_lag_ns: int) -> RigDevices:
    from pathlib import Path

    from drivers.laser.dialect import load_dialect
    from drivers.laser.opotek import OpotekLaser
    from drivers.laser.trigger import SerialTriggerBox
    from drivers.robot.ur5e import UR5E_MAX_TCP_ACCEL_M_S2, UR5E_MAX_TCP_SPEED_M_S, UR5eRobot
    from drivers.scanner.vantage import VantageScanner

    assert rig.robot and rig.laser and rig.scanner  # guaranteed by the rig model
    clock = WallClock()
    deadlines = rig.deadlines
    robot = UR5eRobot(rig.robot.host, clock, frequency_hz=rig.robot.frequency_hz,
                      max_speed_m_s=min(UR5E_MAX_TCP_SPEED_M_S, rig.robot_limits.max_speed_mm_s / 1000.0),
                      max_accel_m_s2=min(UR5E_MAX_TCP_ACCEL_M_S2, rig.robot_limits.max_accel_mm_s2 / 1000.0),
                      connect_timeout_s=deadlines.robot_s)
    dialect = load_dialect(Path(rig.laser.dialect)) if rig.laser.dialect else None
    laser = OpotekLaser(rig.laser.port, dialect=dialect, baud=rig.laser.baud)
    trigger: PulseTrigger | None = None
    if rig.trigger is not None and rig.trigger.kind == "serial_box":
        if not rig.trigger.port:
            raise ValueError("trigger.port is required for a serial_box trigger")
        trigger = SerialTriggerBox(rig.trigger.port, clock.now_ns, baud=rig.trigger.baud,
                                   sync_timeout_s=deadlines.trigger_s)
    scanner = VantageScanner(rig.scanner.host, rig.scanner.port,
                             reconnect_grace_s=protocol.watchdog.scanner_grace_s, connect_timeout_s=deadlines.scanner_s,
                             hello_timeout_s=rig.scanner.hello_timeout_s, now_ns=clock.now_ns)
    return RigDevices(clock, robot, laser, trigger, scanner, scanner_lag_ns)
