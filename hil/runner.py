"""The protocol runner: preflight, connect, approach, sweeps with tracking and recording, safe stop.

The same code drives the real rig and the simulated one. Time moves through `clock.sleep_until_ns`
(a real sleep on the lab's wall clock; on the sim clock it is what advances the simulated world),
and everything else is read from the device streams, so the runner never knows which rig it has.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from drivers.geometry import RigidTransform
from drivers.interfaces import ChannelFrame, DeviceError, DeviceTimeout, LaserPulse, PoseSample, TcpPose
from hil.config import Protocol, Rig
from hil.plan import SweepPlan, check_approach, plan_sweep, preflight
from hil.recording import messages as msg
from hil.recording.writer import Recorder
from hil.rig import RigDevices
from hil.safety import SafetyController, SafetyState
from hil.tracking.tracker import Tracker

log = logging.getLogger(__name__)

_POLL_NS = 20_000_000  # how often motion is checked while no frames flow (approach)


class RunAborted(Exception):
    """The run stopped before the protocol finished; the message is the one-line cause."""


@dataclass
class RunStats:
    frames: int = 0
    valid: int = 0
    poses: int = 0
    pulses: int = 0
    frames_without_pulse: int = 0
    experiment_s: float = 0.0   # clock time from the start of the run to the safe state
    dropped_frames: int = 0
    detect_s: list[float] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)


@dataclass
class RunContext:
    """What the run is, for the recording's metadata and the report."""

    protocol_text: str
    rig_text: str
    mode: str
    seed: int | None
    software_version: str
    detector: str
    model_checksum: str
    calibration: dict[str, Any]


class Runner:
    def __init__(
        self,
        protocol: Protocol,
        rig: Rig,
        devices: RigDevices,
        tracker: Tracker,
        recorder: Recorder,
        probe_in_base: RigidTransform,
        context: RunContext,
        progress: Callable[[RunStats, float], None] | None = None,
    ) -> None:
        self.protocol, self.rig, self.devices = protocol, rig, devices
        self.tracker, self.recorder = tracker, recorder
        self.probe_in_base = probe_in_base
        self.context = context
        self.clock = devices.clock
        self.stats = RunStats()
        self.plan: SweepPlan = plan_sweep(protocol, rig, probe_in_base)
        self.safety = SafetyController(devices.laser, devices.robot, self._on_transition)
        self._progress = progress
        self._period_ns = int(round(1e9 / protocol.laser.prf_hz))
        self._last_frame_counter: int | None = None
        self._pending_pulses: list[LaserPulse] = []

    # ------------------------------------------------------------------------------------------
    def run(self) -> str | None:
        """Run the protocol; returns None on success, or the one-line cause of an abort."""
        preflight(self.protocol, self.rig, self.plan)  # refuses before anything connects
        t_start_ns = self.clock.now_ns()
        self._write_header()
        cause: str | None = None
        try:
            self._connect()
            self._sweep()
        except KeyboardInterrupt:
            cause = "interrupted by the operator (Ctrl-C)"
        except (DeviceError, RunAborted, ValueError) as exc:
            cause = f"{type(exc).__name__}: {exc}"
        finally:
            self.safety.safe_stop(cause or "protocol complete")
            self._drain_poses()
            self.stats.experiment_s = (self.clock.now_ns() - t_start_ns) / 1e9
            self.event("error" if cause else "info", "abort" if cause else "run_complete",
                        cause or "protocol complete; emission off, robot stopped")
            self.devices.close()
        return cause

    # ------------------------------------------------------------------------------------------
    def _connect(self) -> None:
        d = self.devices
        d.robot.connect()
        d.laser.connect()
        if d.trigger is not None:
            d.trigger.connect()
        d.scanner.connect()
        self.safety.to(SafetyState.CONNECTED, "all devices connected")
        if self.rig.robot is not None:
            offset = self.rig.robot.tcp_offset.transform()
            (x, y, z), (rx, ry, rz) = offset.translation_m.tolist(), offset.rotation_vector()
            d.robot.set_tcp(TcpPose(x, y, z, rx, ry, rz))
        state = d.robot.state()
        if not state.healthy:
            raise RunAborted(f"robot not ready: {state}")
        status = d.laser.status()
        self.event("info", "laser_status", f"laser {status.state.value}, {status.wavelength_nm} nm, "
                    f"{status.prf_hz} Hz, firmware {status.firmware!r}")
        if abs(status.prf_hz - self.protocol.laser.prf_hz) > 1e-6:
            raise RunAborted(f"laser runs at {status.prf_hz} Hz, the protocol needs {self.protocol.laser.prf_hz} Hz")
        check_approach(self.rig, d.robot.tcp_pose())

    def _sweep(self) -> None:
        d, p = self.devices, self.protocol
        d.laser.set_wavelength_nm(p.laser.wavelength_nm)
        d.laser.arm()
        self.safety.to(SafetyState.ARMED, "laser armed, emission off")
        self.event("info", "approach", "moving to the sweep start")
        d.robot.move_linear(self.plan.start, p.approach.speed_mm_s / 1000.0, p.approach.accel_mm_s2 / 1000.0,
                            asynchronous=True)
        while not d.robot.motion_done():  # asynchronous, so that a stop can interrupt the move
            self.clock.sleep_until_ns(self.clock.now_ns() + _POLL_NS)
            self._drain_poses()
            if not d.robot.state().healthy:
                raise RunAborted(f"robot fault during the approach: {d.robot.state()}")
        self._drain_poses()
        self.safety.start_emission()
        self.event("info", "emission_on", f"emission on, {p.laser.wavelength_nm} nm at {p.laser.prf_hz} Hz")
        t_lead_end = self.clock.now_ns() + int(p.sweep.lead_in_s * 1e9)
        self._next_wake_ns = self.clock.now_ns() + self._period_ns
        while self.clock.now_ns() < t_lead_end:
            self._acquire_one()
        self.event("info", "sweep_start", f"{p.sweep.n_legs} legs of {p.sweep.length_mm} mm at "
                    f"{p.sweep.speed_mm_s} mm/s")
        d.robot.move_path(list(self.plan.waypoints), asynchronous=True)
        t_start = self.clock.now_ns()
        while not d.robot.motion_done():
            self._acquire_one()
            robot_state = d.robot.state()
            if not robot_state.healthy:
                raise RunAborted(f"robot fault during the sweep: {robot_state}")
            if self._progress is not None:
                done = (self.clock.now_ns() - t_start) / 1e9 / max(self.plan.sweep_duration_s, 1e-9)
                self._progress(self.stats, min(done, 1.0))
        self.safety.stop_emission()
        self.event("info", "sweep_end", "sweeps done, emission off")

    def _acquire_one(self) -> None:
        """One laser period: let time reach the next pulse, then take its frame, pulse and poses."""
        wd = self.protocol.watchdog
        self.clock.sleep_until_ns(self._next_wake_ns)
        self._next_wake_ns += self._period_ns
        try:
            frame = self.devices.scanner.next_frame(timeout_s=wd.frame_timeout_s)
        except DeviceTimeout as exc:
            raise RunAborted(f"no frame from the scanner for {wd.frame_timeout_s} s") from exc
        received_ns = self.clock.now_ns()
        pulse = self._pulse_for(frame)
        self._drain_poses()
        self._process(frame, pulse, received_ns)

    def _pulse_for(self, frame: ChannelFrame) -> LaserPulse:
        """The laser pulse a frame recorded: from the trigger box by id, else from the scanner's stamp."""
        trigger = self.devices.trigger
        if trigger is None:
            return LaserPulse(frame.pulse_id, frame.t_ns + self.devices.scanner_lag_ns)
        while True:
            pending = [p for p in self._pending_pulses if p.pulse_id >= frame.pulse_id]
            self._pending_pulses = pending
            match = next((p for p in pending if p.pulse_id == frame.pulse_id), None)
            if match is not None:
                self._pending_pulses.remove(match)
                return match
            if pending:  # the trigger is already past this frame's pulse
                break
            try:
                self._pending_pulses.append(trigger.next_pulse(timeout_s=self.protocol.watchdog.pulse_timeout_s))
            except DeviceTimeout:
                break
        self.stats.frames_without_pulse += 1
        return LaserPulse(frame.pulse_id, frame.t_ns + self.devices.scanner_lag_ns)

    def _process(self, frame: ChannelFrame, pulse: LaserPulse, received_ns: int) -> None:
        if self._last_frame_counter is not None and frame.frame_counter != self._last_frame_counter + 1:
            gap = frame.frame_counter - self._last_frame_counter - 1
            self.stats.dropped_frames += max(gap, 0)
            self.tracker.reset()
            self.event("warning", "frames_dropped", f"{gap} frame(s) missing before frame {frame.frame_counter}")
            if self.stats.dropped_frames > self.protocol.watchdog.max_dropped_frames:
                raise RunAborted(f"{self.stats.dropped_frames} frames dropped, over the protocol's limit")
        self._last_frame_counter = frame.frame_counter
        t = pulse.t_ns
        wall0 = time.perf_counter()
        result = self.tracker.track(frame)
        self.stats.detect_s.append(time.perf_counter() - wall0)
        tip = result.tip
        log_ns = self.clock.now_ns()
        w = self.recorder.write
        w("/laser/pulse", msg.laser_pulse(pulse), received_ns)
        w("/scanner/channel_data", msg.channel_image(frame, t), received_ns)
        w("/scanner/frame_info", msg.frame_info(frame, t), received_ns)
        w("/detection/detections", msg.detections(t, frame.frame_counter, tip.detector, result.detections), log_ns)
        w("/tracking/tip", {
            "header": msg.header(t, msg.PROBE_FRAME), "frame_sequence": tip.frame_sequence,
            "detected": tip.detected, "valid": tip.valid, "lateral_m": tip.lateral_m, "axial_m": tip.axial_m,
            "score": tip.score, "amplitude": tip.amplitude, "detector": tip.detector,
        }, log_ns)
        if self.devices.truth_in_probe is not None:
            w("/sim/truth", msg.point_stamped(t, msg.PROBE_FRAME, self.devices.truth_in_probe(t)), log_ns)
        self.stats.frames += 1
        self.stats.pulses += 1
        self.stats.valid += int(tip.valid)

    def _drain_poses(self) -> None:
        samples: list[PoseSample] = self.devices.robot.drain_poses()
        log_ns = self.clock.now_ns()
        for s in samples:
            self.recorder.write("/tf", msg.tf_tool_tip(s), max(log_ns, s.t_ns))
        self.stats.poses += len(samples)

    # ------------------------------------------------------------------------------------------
    def _write_header(self) -> None:
        c = self.context
        t = self.clock.now_ns()
        self.recorder.add_metadata("hil.run", {
            "protocol": c.protocol_text, "rig": c.rig_text, "mode": c.mode,
            "seed": "" if c.seed is None else str(c.seed), "software_version": c.software_version,
            "detector": c.detector, "model_checksum": c.model_checksum, "start_time_ns": str(t),
            "protocol_name": self.protocol.name, "rig_name": self.rig.name,
        })
        self.recorder.add_metadata("hil.calibration", {k: json.dumps(v) for k, v in c.calibration.items()})
        self.recorder.write("/tf_static", msg.tf_static_probe(t, self.probe_in_base), t)
        self.event("info", "run_start", f"protocol {self.protocol.name} on rig {self.rig.name} ({c.mode})")

    def event(self, level: str, code: str, text: str) -> None:
        t = self.clock.now_ns()
        getattr(log, "warning" if level == "warning" else ("error" if level == "error" else "info"))(
            "%s: %s", code, text)
        self.recorder.write("/events", msg.event(t, level, code, text), t)

    def _on_transition(self, old: SafetyState, new: SafetyState, reason: str) -> None:
        self.event("info", "state", f"{old.value} -> {new.value}" + (f": {reason}" if reason else ""))

