"""Taking data from a rig: devices connected, each laser period's frame, pulse and poses, tracked
and recorded. Shared by every procedure that moves and emits (the sweep runner, calibration).

Time moves only through `clock.sleep_until_ns`: a real sleep on the lab's wall clock, and what
advances the simulated world on the sim clock. Everything else is read from the device streams,
so a procedure never knows which rig it has.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from drivers.geometry import RigidTransform
from drivers.interfaces import (
    ChannelFrame,
    DeviceError,
    DeviceTimeout,
    LaserFault,
    LaserPulse,
    LaserState,
    PoseSample,
    RobotState,
    ScannerMismatch,
    TcpPose,
)
from drivers.scanner.wire import SenderHello, hello_mismatch
from hil.config import Rig, WatchdogSpec
from hil.pairing import Pairing, PulsePairing
from hil.plan import check_approach
from hil.recording import messages as msg
from hil.recording.writer import Recorder
from hil.rig import RigDevices
from hil.safety import SafetyController, SafetyState
from hil.tracking.tracker import Tracker, TrackResult

log = logging.getLogger(__name__)

POLL_NS = 20_000_000  # how often motion is checked while no frames flow
WAKE_AFTER_PULSE_NS = 1_000_000  # how long after the expected pulse the next frame is asked for


class RunAborted(Exception):
    """The procedure stopped before it finished; the message is the one-line cause."""


class OperatorInterrupt(BaseException):
    """SIGINT or SIGTERM: a clean abort the operator asked for (a BaseException, like Ctrl-C)."""


@dataclass
class RunStats:
    frames: int = 0
    valid: int = 0
    poses: int = 0
    pulses: int = 0
    frames_without_pulse: int = 0
    pairing_mismatches: int = 0    # frames whose pulse disagreed in id, or that no pulse agreed with in time
    dropped_frames: int = 0
    experiment_s: float = 0.0   # clock time from the start of the procedure to the safe state
    detect_s: list[float] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)   # pulse to tracked tip, where the clock is real


@dataclass
class RunContext:
    """What the run is, for the recording's metadata."""

    name: str
    protocol_text: str
    rig_text: str
    mode: str
    seed: int | None
    software_version: str
    detector: str
    model_checksum: str
    calibration: dict[str, Any]
    detector_precision: str = ""      # the learned network's arithmetic (float32 / bfloat16); "" without one


@dataclass(frozen=True)
class FrameRecord:
    """One acquired frame as the procedures see it: the pulse stamp, tracking, and (sim) truth."""

    frame: ChannelFrame
    pulse: LaserPulse
    result: TrackResult
    truth_in_probe_m: tuple[float, float, float] | None


FrameListener = Callable[[FrameRecord], None]


class Acquisition:
    def __init__(self, rig: Rig, devices: RigDevices, tracker: Tracker, recorder: Recorder,
                 watchdog: WatchdogSpec, prf_hz: float) -> None:
        self.rig, self.devices, self.tracker, self.recorder = rig, devices, tracker, recorder
        self.watchdog = watchdog
        self.clock = devices.clock
        self.stats = RunStats()
        self.safety = SafetyController(devices.laser, devices.robot, self._on_transition)
        self.listeners: list[FrameListener] = []
        self.period_ns = int(round(1e9 / prf_hz))
        self.prf_hz = prf_hz
        self._next_wake_ns = 0
        self._last_frame_ns = 0
        self._last_laser_check_ns = 0
        self._last_pose_ns: int | None = None
        self._seen_reconnects = 0
        self._seen_corrupt = 0
        self._last_frame_counter: int | None = None
        self._robot_causes_reported: set[str] = set()
        self.interrupted = False  # the operator stopped the run (SIGINT, SIGTERM): they want the prompt back
        self._last_clock_sync_ns = 0
        self._box_offset_ns: int | None = None
        self.refused = False    # the run stopped at a set-up mismatch (bad input, exit 2), not a fault
        self.pairing: PulsePairing | None = None
        if devices.trigger is not None:
            self.pairing = PulsePairing(devices.trigger.next_pulse, int(round(watchdog.pairing_tolerance_ms * 1e6)),
                                        watchdog.pulse_timeout_s, devices.scanner_lag_ns)

    # -- set-up ----------------------------------------------------------------------------------
    def write_header(self, context: RunContext, probe_in_base: RigidTransform) -> None:
        t = self.clock.now_ns()
        self.recorder.add_metadata("hil.run", {
            "name": context.name, "protocol": context.protocol_text, "rig": context.rig_text,
            "mode": context.mode, "seed": "" if context.seed is None else str(context.seed),
            "software_version": context.software_version, "detector": context.detector,
            "model_checksum": context.model_checksum, "detector_precision": context.detector_precision,
            "start_time_ns": str(t), "rig_name": self.rig.name,
        })
        self.recorder.add_metadata("hil.calibration", {k: json.dumps(v) for k, v in context.calibration.items()})
        self.recorder.write("/tf_static", msg.tf_static_probe(t, probe_in_base), t)
        self.event("info", "run_start", f"{context.name} on rig {self.rig.name} ({context.mode})")

    def connect(self) -> None:
        """Connect every device and check it is ready; nothing moves or emits.

        The robot first (an unreachable arm is the cause to name: nothing can run without it), then
        the scanner: a sender this rig is not set up for is refused before the laser and the trigger
        box are touched and before anything moves."""
        d = self.devices
        d.robot.connect()
        d.scanner.connect()
        self._check_hello()
        d.laser.connect()
        if d.trigger is not None:
            d.trigger.connect()
            self._record_clock_sync("at connect")
        self.safety.to(SafetyState.CONNECTED, "all devices connected")
        if self.rig.robot is not None:
            offset = self.rig.robot.tcp_offset.transform()
            (x, y, z), (rx, ry, rz) = offset.translation_m.tolist(), offset.rotation_vector()
            d.robot.set_tcp(TcpPose(x, y, z, rx, ry, rz))
        state = d.robot.state()
        if not state.healthy:
            self.report_robot_safety(state)
            raise RunAborted(f"robot not ready: {state.summary}")
        self.drain_poses()
        self._last_pose_ns = self.clock.now_ns()
        status = d.laser.status()
        self.event("info", "laser_status", f"laser {status.state.value}, {status.wavelength_nm} nm, "
                   f"{status.prf_hz} Hz, firmware {status.firmware!r}")
        if abs(status.prf_hz - self.prf_hz) > 1e-6:
            raise RunAborted(f"laser runs at {status.prf_hz} Hz, the protocol needs {self.prf_hz} Hz")
        check_approach(self.rig, d.robot.tcp_pose())

    def _check_hello(self) -> None:
        """Record the scanner's hello and refuse a sender other than the rig file expects."""
        hello: SenderHello | None = getattr(self.devices.scanner, "hello", None)
        if hello is None:
            return
        offset_ns: int | None = getattr(self.devices.scanner, "hello_clock_offset_ns", None)
        clock = "" if offset_ns is None else f"; its clock - hil's = {offset_ns / 1e6:+.3f} ms by the hello"
        self.event("info", "scanner_hello", hello.describe() + clock)
        self.recorder.add_metadata("hil.scanner", {
            "wire_version": str(hello.wire_version), "sender_version": hello.sender_version,
            "n_samples": str(hello.n_samples), "n_channels": str(hello.n_channels), "fs_hz": repr(hello.fs_hz),
            "sound_speed_m_s": repr(hello.sound_speed_m_s), "element_pitch_m": repr(hello.element_pitch_m),
            "t0_s": repr(hello.t0_s), "pulse_id_offset": str(hello.pulse_id_offset),
            "hello_clock_offset_ns": "" if offset_ns is None else str(offset_ns),
        })
        expect = self.rig.scanner_expect
        if expect is None:
            return
        problems = hello_mismatch(hello, expect.model_dump())
        if problems:
            raise ScannerMismatch(f"the scanner's sender is not what rig {self.rig.name!r} expects "
                                  f"(scanner_expect): {'; '.join(problems)}")

    def _record_clock_sync(self, when: str) -> None:
        """The trigger box's clock offset, measured again (`sync_clock`) except at connect, on /events."""
        trigger = self.devices.trigger
        sync = getattr(trigger, "sync_clock", None)
        if sync is None:
            return
        offset_ns = getattr(trigger, "offset_ns", None) if when == "at connect" else sync()
        if not isinstance(offset_ns, int):
            return
        rtt_ns = getattr(trigger, "sync_rtt_ns", None) or 0
        drift = ("" if self._box_offset_ns is None
                 else f", {(offset_ns - self._box_offset_ns) / 1e3:+.1f} us since the last")
        self.event("info", "clock_sync", f"trigger box clock - host = {offset_ns / 1e6:.3f} ms {when} (round trip "
                   f"{rtt_ns / 1e6:.3f} ms{drift})")
        self._box_offset_ns = offset_ns
        self._last_clock_sync_ns = self.clock.now_ns()

    def arm(self, wavelength_nm: float) -> None:
        self.devices.laser.set_wavelength_nm(wavelength_nm)
        self.devices.laser.arm()
        self.safety.to(SafetyState.ARMED, "laser armed, emission off")

    # -- motion without emission -----------------------------------------------------------------
    def move_and_wait(self, pose: TcpPose, speed_m_s: float, accel_m_s2: float) -> None:
        """A linear move, asynchronous so that a stop can interrupt it, recording poses meanwhile."""
        robot = self.devices.robot
        robot.move_linear(pose, speed_m_s, accel_m_s2, asynchronous=True)
        while not robot.motion_done():
            self.clock.sleep_until_ns(self.clock.now_ns() + POLL_NS)
            self.drain_poses()
            self.check_robot("moving")
        self.drain_poses()

    def check_robot(self, during: str) -> None:
        state = self.devices.robot.state()
        if not state.healthy:
            self.report_robot_safety(state)
            raise RunAborted(f"robot fault while {during}: {state.summary}")

    def report_robot_safety(self, state: RobotState | None = None) -> None:
        """Each named cause the robot's controller reports goes to /events once, as `robot_<cause>`,
        with what the operator does on the pendant."""
        if state is None:
            try:
                state = self.devices.robot.state()
            except Exception as exc:  # the robot's own failure is already the run's cause
                log.debug("robot state after a fault unreadable: %s", exc)
                return
        for cause in state.causes:
            if cause.code not in self._robot_causes_reported:
                self._robot_causes_reported.add(cause.code)
                self.event("error", f"robot_{cause.code}", f"{cause.text}. To do: {cause.action}")

    # -- emission --------------------------------------------------------------------------------
    def start_emission(self, reason: str) -> None:
        self.safety.start_emission()
        self.event("info", "emission_on", reason)
        now = self.clock.now_ns()
        self._next_wake_ns = now + self.period_ns
        self._last_frame_ns = self._last_laser_check_ns = now

    def stop_emission(self, reason: str) -> None:
        self.safety.stop_emission()
        self.event("info", "emission_off", reason)

    def acquire_one(self) -> FrameRecord:
        """Let time reach the next pulse and take its frame, pulse and poses; a pulse without a
        frame (a scanner reconnecting) is waited out, up to the watchdog's time without frames."""
        wd = self.watchdog
        while True:
            self.clock.sleep_until_ns(self._next_wake_ns)
            self._next_wake_ns += self.period_ns
            try:
                frame = self.devices.scanner.next_frame(timeout_s=self.period_ns / 1e9 + 0.05)
                break
            except DeviceTimeout:
                self.drain_poses()
                self._check_laser()
                silent_s = (self.clock.now_ns() - self._last_frame_ns) / 1e9
                if silent_s > wd.frame_timeout_s:
                    raise RunAborted(f"no frame from the scanner for {silent_s:.1f} s "
                                     f"(frame_timeout_s {wd.frame_timeout_s} s)") from None
        received_ns = self.clock.now_ns()
        self._last_frame_ns = received_ns
        pulse, paired = self._pulse_for(frame)
        # wake just after the next pulse is due, so a frame waits for the tracker as little as possible
        self._next_wake_ns = max(pulse.t_ns + self.period_ns + WAKE_AFTER_PULSE_NS, self._next_wake_ns - self.period_ns)
        self.drain_poses()
        self._check_laser()
        record = self._process(frame, pulse, paired, received_ns)
        if self.pairing is not None and received_ns - self._last_clock_sync_ns >= self.watchdog.clock_resync_s * 1e9:
            self._record_clock_sync("while emitting")  # drift: the box's crystal and the host's differ
        return record

    def _check_laser(self) -> None:
        """Read the laser's status every `laser_check_s`: a latched fault or an open interlock ends the run."""
        now = self.clock.now_ns()
        if now - self._last_laser_check_ns < self.watchdog.laser_check_s * 1e9:
            return
        self._last_laser_check_ns = now
        status = self.devices.laser.status()
        if status.state is LaserState.FAULT or not status.interlock_closed:
            raise LaserFault(f"laser reports {status.fault or 'a fault'}"
                             + ("" if status.interlock_closed else " (interlock open)"))

    def acquire_for(self, duration_s: float) -> list[FrameRecord]:
        t_end = self.clock.now_ns() + int(duration_s * 1e9)
        records = []
        while self.clock.now_ns() < t_end:
            records.append(self.acquire_one())
        return records

    # -- a whole procedure ------------------------------------------------------------------------
    def run(self, body: Callable[[], None], context: RunContext, probe_in_base: RigidTransform,
            done_text: str) -> str | None:
        """Header, connect, `body`, then the one stop sequence whatever happened.

        Returns None when `body` finished, else the one-line cause (device fault, watchdog,
        operator interrupt); the recording has the cause on /events either way.
        """
        t_start_ns = self.clock.now_ns()
        self.write_header(context, probe_in_base)
        cause: str | None = None
        try:
            self.connect()
            body()
        except KeyboardInterrupt:
            cause = "interrupted by the operator (Ctrl-C)"
            self.interrupted = True
        except OperatorInterrupt as exc:
            cause = f"interrupted by the operator ({exc})"
            self.interrupted = True
        except (DeviceError, RunAborted, ValueError) as exc:
            cause = f"{type(exc).__name__}: {exc}"
            self.refused = isinstance(exc, ScannerMismatch)
            if not self.refused:  # a refusal is the set-up's, not the robot's
                self.report_robot_safety()  # a refused command names no cause; the controller does
        finally:
            self.finish(t_start_ns, cause, done_text)
        return cause

    # -- the safe end ----------------------------------------------------------------------------
    def finish(self, t_start_ns: int, cause: str | None, done_text: str) -> None:
        """The one stop sequence, whatever happened; then the devices are released."""
        try:
            self.safety.safe_stop(cause or done_text)
            for step in self.safety.stop_actions:
                self.event("info" if " failed" not in step else "error", "safe_stop", step)
            with contextlib.suppress(RunAborted):  # the poses are recorded; a stall now changes nothing
                self.drain_poses()
            self.stats.experiment_s = (self.clock.now_ns() - t_start_ns) / 1e9
            self.event("error" if cause else "info", "abort" if cause else "run_complete",
                       cause or f"{done_text}; emission off, robot stopped")
        finally:
            self.devices.close()

    # -- internals -------------------------------------------------------------------------------
    def _pulse_for(self, frame: ChannelFrame) -> tuple[LaserPulse, bool]:
        """The laser pulse a frame recorded, and whether the trigger box vouches for it.

        With a trigger box, the pulse whose time agrees with the frame's stamp (`hil.pairing`);
        without one, or when none agrees, the scanner's own stamp (not paired)."""
        scanner_stamp = LaserPulse(frame.pulse_id, frame.t_ns + self.devices.scanner_lag_ns)
        if self.pairing is None:
            return scanner_stamp, False
        outcome: Pairing = self.pairing.pair(frame)
        if outcome.kind == "aligned":
            self.event("info", "pulse_ids_aligned", outcome.detail)
        elif outcome.kind == "realigned":
            self.event("warning", "pairing_mismatch", outcome.detail)
        elif outcome.kind == "missing":
            self.stats.frames_without_pulse += 1
            self.event("warning", "pulse_missing", outcome.detail + ": stamped from the scanner, not paired")
        if outcome.is_mismatch:
            self.stats.pairing_mismatches += 1
            limit = self.watchdog.max_pairing_mismatches
            if self.stats.pairing_mismatches > limit:
                raise RunAborted(f"{self.stats.pairing_mismatches} frames did not pair with their trigger pulse, "
                                 f"over the protocol's limit ({limit}): check the Vantage host's clock and the "
                                 "sequence (hil doctor, docs/real_rig_scanner.md)")
        if outcome.pulse is None:
            offset = self.pairing.id_offset
            return LaserPulse(frame.pulse_id + (offset or 0), scanner_stamp.t_ns), False
        return outcome.pulse, True

    def _process(self, frame: ChannelFrame, pulse: LaserPulse, paired: bool, received_ns: int) -> FrameRecord:
        if self._last_frame_counter is not None and frame.frame_counter != self._last_frame_counter + 1:
            gap = frame.frame_counter - self._last_frame_counter - 1
            self.stats.dropped_frames += max(gap, 0)
            self.tracker.reset()
            self.event("warning", "frames_dropped", f"{gap} frame(s) missing before frame {frame.frame_counter}")
            if self.stats.dropped_frames > self.watchdog.max_dropped_frames:
                raise RunAborted(f"{self.stats.dropped_frames} frames dropped, over the protocol's limit "
                                 f"({self.watchdog.max_dropped_frames})")
        self._last_frame_counter = frame.frame_counter
        self._report_scanner_stats()
        t = pulse.t_ns
        wall0 = time.perf_counter()
        result = self.tracker.track(frame)
        self.stats.detect_s.append(time.perf_counter() - wall0)
        wall_now = getattr(self.clock, "wall_now_ns", lambda: None)()
        if wall_now is not None:  # pulse to tracked tip, on the wall clock (not meaningful in fast sim)
            self.stats.latency_ms.append((wall_now - t) / 1e6)
        tip = result.tip
        if result.warning:            # the frame is recorded, not tracked; the run goes on
            self.event("warning", "frame_not_tracked", result.warning)
        log_ns = self.clock.now_ns()
        w = self.recorder.write
        if paired or self.pairing is None:  # a pulse the box did not report is not recorded as one
            w("/laser/pulse", msg.laser_pulse(pulse), received_ns)
        w("/scanner/channel_data", msg.channel_image(frame, t), received_ns)
        w("/scanner/frame_info", msg.frame_info(frame, t, pulse.pulse_id, paired), received_ns)
        w("/detection/detections", msg.detections(t, frame.frame_counter, tip.detector, result.detections,
                                                     result.chosen), log_ns)
        w("/tracking/tip", msg.tip_estimate(t, tip), log_ns)
        truth = self.devices.truth_in_probe(t) if self.devices.truth_in_probe is not None else None
        if truth is not None:
            w("/sim/truth", msg.point_stamped(t, msg.PROBE_FRAME, truth), log_ns)
        self.stats.frames += 1
        self.stats.pulses += 1
        self.stats.valid += int(tip.valid)
        record = FrameRecord(frame, pulse, result, truth)
        for listener in self.listeners:
            listener(record)
        return record

    def _report_scanner_stats(self) -> None:
        stats = self.devices.scanner.stats()
        if stats.reconnects > self._seen_reconnects:
            self.event("warning", "scanner_reconnect", f"scanner reconnected ({stats.reconnects} so far)")
        if stats.frames_corrupt > self._seen_corrupt:
            self.event("warning", "scanner_corrupt_frame",
                       f"{stats.frames_corrupt - self._seen_corrupt} corrupt frame(s) rejected, stream resynchronised")
        self._seen_reconnects, self._seen_corrupt = stats.reconnects, stats.frames_corrupt

    def drain_poses(self) -> list[PoseSample]:
        """Record the pose samples that arrived; a gap over `pose_stall_ms` is a fault."""
        samples: list[PoseSample] = self.devices.robot.drain_poses()
        log_ns = self.clock.now_ns()
        for s, tf in zip(samples, msg.tf_tool_tips(samples), strict=True):
            self.recorder.write("/tf", tf, max(log_ns, s.t_ns))
        self.stats.poses += len(samples)
        if self._last_pose_ns is not None:
            stall_ns = self.watchdog.pose_stall_ms * 1e6
            previous = self._last_pose_ns
            for s in samples:
                if s.t_ns - previous > stall_ns:
                    raise RunAborted(f"robot pose stream stalled for {(s.t_ns - previous) / 1e6:.0f} ms "
                                     f"(pose_stall_ms {self.watchdog.pose_stall_ms:g})")
                previous = s.t_ns
            if log_ns - previous > stall_ns + self.period_ns:  # nothing new for longer than a stall allows
                raise RunAborted(f"robot pose stream stalled: no pose for {(log_ns - previous) / 1e6:.0f} ms")
        if samples:
            self._last_pose_ns = samples[-1].t_ns
        return samples

    def event(self, level: str, code: str, text: str) -> None:
        t = self.clock.now_ns()
        log.log(logging.ERROR if level == "error" else logging.WARNING if level == "warning" else logging.INFO,
                "%s: %s", code, text)
        self.recorder.write("/events", msg.event(t, level, code, text), t)

    def _on_transition(self, old: SafetyState, new: SafetyState, reason: str) -> None:
        self.event("info", "state", f"{old.value} -> {new.value}" + (f": {reason}" if reason else ""))
