"""Wiring of a simulated rig: one world, one clock, the sim devices, and the real drivers on top.

The laser's flash lamp runs on the sim clock; each emitted pulse goes, in this order, to the
trigger box (which reports it on its serial line) and to the Vantage server (which renders the
frame from the world at the pulse instant and sends it). The orchestrator then talks to them
through `OpotekLaser`, `SerialTriggerBox` and `VantageScanner`, exactly as on the real rig.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.geometry import rotation_from_euler_xyz_deg, rotation_vector_from_rotation
from drivers.interfaces import ChannelFrame, DeviceTimeout, PulseTrigger, ScannerStats
from drivers.laser.opotek import OpotekLaser
from drivers.laser.trigger import SerialTriggerBox
from drivers.scanner.vantage import VantageScanner
from drivers.scanner.wire import SenderHello
from sim_backends.clock import SimClock
from sim_backends.faults import FaultInjector
from sim_backends.laser import SimOpotekLaser, SimTriggerBox
from sim_backends.robot import MotionErrors, SimRobot
from sim_backends.scanner import SimVantageServer
from sim_backends.settings import SimSettings, Vec3
from sim_backends.world import SimWorld


@dataclass
class SimDevices:
    clock: SimClock
    world: SimWorld
    robot: SimRobot
    laser: OpotekLaser
    trigger: PulseTrigger | None
    scanner: SimPacedScanner
    laser_device: SimOpotekLaser
    trigger_device: SimTriggerBox | None
    server: SimVantageServer
    faults: FaultInjector
    closers: list[Callable[[], None]] = field(default_factory=list)

    def truth_in_probe(self, t_ns: int) -> tuple[float, float, float]:
        return self.world.truth_in_probe(t_ns)


def build_sim_devices(settings: SimSettings, *, tool_rotation_deg: Vec3, nominal_probe_mm: Vec3, prf_hz: float,
                      scanner_grace_s: float, serial_trigger: bool = True, realtime: bool = False,
                      seed: int | None = None) -> SimDevices:
    """The simulated rig of a rig file's `sim` section, given what it needs of the rest of the rig and protocol.

    `nominal_probe_mm` is where the robot starts when the settings name no start;
    `serial_trigger` is whether the rig has a pulse-counter box (else frames are stamped by the scanner).
    """
    seed = settings.seed if seed is None else seed
    clock = SimClock(realtime=realtime)
    rotvec = rotation_vector_from_rotation(rotation_from_euler_xyz_deg(tool_rotation_deg))
    start_mm = settings.robot_start_mm or nominal_probe_mm
    e = settings.robot_errors
    errors = MotionErrors(e.repeatability_mm / 1000.0, e.path_error_mm / 1000.0, int(round(e.pose_lag_ms * 1e6)),
                          (e.tcp_offset_error_mm[0] / 1000.0, e.tcp_offset_error_mm[1] / 1000.0,
                           e.tcp_offset_error_mm[2] / 1000.0), seed)
    robot = SimRobot(clock, [v / 1000.0 for v in start_mm], rotvec, errors)
    world = SimWorld(settings, robot, seed)
    g, sender = world.geometry, settings.sender
    hello = SenderHello(sender.wire_version, sender.sender_version, g.n_samples, g.n_elements, g.fs_hz,
                        settings.assumed_sound_speed_m_s, g.pitch_m, 0.0, sender.pulse_id_offset, 0)
    server = SimVantageServer(world.render_frame, hello=hello, now_ns=lambda: clock.now_ns() - world.scanner_lag_ns,
                              pulse_id_offset=sender.pulse_id_offset)
    server.start()
    laser_device = SimOpotekLaser(clock, prf_hz=prf_hz, seed=seed, energy_factor=(
        world.energy_factor if settings.laser_energy_sd > 0 else None))
    laser_device.start()
    closers: list[Callable[[], None]] = [server.stop, laser_device.stop]
    trigger_device: SimTriggerBox | None = None
    trigger: PulseTrigger | None = None
    if serial_trigger:
        trigger_device = SimTriggerBox(clock, report_energy=settings.laser_energy_sd > 0)
        trigger_device.start()
        closers.append(trigger_device.stop)
        laser_device.add_pulse_listener(trigger_device.on_pulse)
        trigger = SerialTriggerBox(trigger_device.port, clock.now_ns)
    laser_device.add_pulse_listener(lambda pulse: server.on_pulse(pulse.pulse_id, pulse.t_ns))
    laser = OpotekLaser(laser_device.port)
    host, port = server.address
    client = VantageScanner(host, port, reconnect_grace_s=scanner_grace_s, now_ns=clock.now_ns)
    scanner = SimPacedScanner(client, server)
    clock.add_settle_hook(server.settle)
    injector = FaultInjector(settings.faults, clock, laser_device, robot, server, prf_hz)
    return SimDevices(clock, world, robot, laser, trigger, scanner, laser_device, trigger_device, server, injector,
                      closers)


class SimPacedScanner:
    """The real Vantage client, with the one thing a virtual clock needs from it.

    On the lab's wall clock, waiting for a frame that never comes takes the wait's full timeout.
    On the sim clock nothing can arrive while the waiting thread holds time still, so when the
    simulated Vantage sent nothing decodable for this pulse the wait ends at once, and the
    orchestrator's watchdog (in clock time) decides, exactly as it would on the real rig.
    """

    def __init__(self, inner: VantageScanner, server: SimVantageServer, in_flight_timeout_s: float = 10.0):
        self.inner, self.server = inner, server
        self.in_flight_timeout_s = in_flight_timeout_s
        self._delivered = 0

    def connect(self) -> None:
        self.inner.connect()

    def close(self) -> None:
        self.inner.close()

    def stats(self) -> ScannerStats:
        return self.inner.stats()

    @property
    def hello(self) -> SenderHello | None:
        return self.inner.hello

    @property
    def hello_clock_offset_ns(self) -> int | None:
        return self.inner.hello_clock_offset_ns

    def next_frame(self, timeout_s: float) -> ChannelFrame:
        if self.server.frames_sent_intact <= self._delivered:
            raise DeviceTimeout("simulated Vantage: no frame for this pulse")
        frame = self.inner.next_frame(timeout_s=max(timeout_s, self.in_flight_timeout_s))
        self._delivered += 1
        return frame
