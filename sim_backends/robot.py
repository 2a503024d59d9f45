"""A simulated UR5e: commanded linear moves integrated on the sim clock with trapezoidal profiles.

The path is a known function of time once commanded, which is what keeps a simulated run
deterministic: the world asks `true_position_at(t)` for the tip at each pulse, and the 500 Hz pose
stream is sampled from the same path on the controller's 2 ms grid.

With `MotionErrors` the real tip is not where the controller says: a slow wander within the
arm's repeatability, a path-following error that grows with speed, a tool-centre-point offset the
configured TCP does not know, and a reported pose that lags the real motion by a few ms. Each is a
smooth function of time drawn once from the seed, so a run stays deterministic; none of it is
visible to the orchestrator except through what the pose stream reports.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.geometry import rotation_from_rotation_vector
from drivers.interfaces import PathWaypoint, PoseSample, RobotFault, RobotState, TcpPose
from drivers.motion import TrapezoidProfile
from drivers.robot.ur_safety import RobotMode, SafetyMode, SafetyStatusBit, bits, decode_safety
from sim_backends.clock import SimClock
from sim_backends.rtde_controller import RUNTIME_STATE_PLAYING, STOPS

CONTROLLER_PERIOD_NS = 2_000_000  # the UR5e's 500 Hz control and RTDE period

# The UR5e's tool limits as the controller enforces them (speed 1 m/s under the default safety
# configuration is generous; this keeps the sim honest about accelerations too).
MAX_TOOL_SPEED_M_S = 1.0
MAX_TOOL_ACCEL_M_S2 = 5.0


@dataclass(frozen=True)
class MotionErrors:
    """How the real tool tip differs from the commanded and the reported one; zeros: not at all."""

    repeatability_m: float = 0.0          # ISO 9283 repeatability, taken as 3 sigma of a slow wander
    path_error_m: float = 0.0             # rms path-following error at PATH_ERROR_REFERENCE_M_S
    pose_lag_ns: int = 0                  # the reported pose is the real one this long ago
    tcp_offset_error_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # real tip - configured TCP, tool frame
    seed: int = 0


PATH_ERROR_REFERENCE_M_S = 0.010
_WANDER_HZ = (0.02, 0.2)                  # the repeatability wander: slower than a sweep leg
_PATH_ERROR_HZ = (0.5, 3.0)               # the path error: within the arm's servo bandwidth


class _SmoothNoise:
    """A smooth random 3-vector of time: three sinusoids per axis, total rms `rms_m`."""

    def __init__(self, rng: np.random.Generator, rms_m: float, band_hz: tuple[float, float]):
        self.freq_hz = rng.uniform(*band_hz, size=(3, 3))
        self.phase = rng.uniform(0, 2 * math.pi, size=(3, 3))
        # nine sinusoids of amplitude a: rms per axis sqrt(3 a^2 / 2), over three axes rms_m
        self.amplitude_m = rms_m * math.sqrt(2.0 / 9.0)

    def at(self, t_s: float) -> np.ndarray:
        if self.amplitude_m == 0:
            return np.zeros(3)
        waves = np.sin(2 * math.pi * self.freq_hz * t_s + self.phase)
        return np.asarray(self.amplitude_m * waves.sum(axis=1), dtype=np.float64)


@dataclass(frozen=True)
class _Segment:
    t_start_ns: int
    start_m: np.ndarray
    end_m: np.ndarray
    profile: TrapezoidProfile

    @property
    def t_end_ns(self) -> int:
        return self.t_start_ns + int(round(self.profile.duration_s * 1e9))

    def position_m(self, t_ns: int) -> np.ndarray:
        if self.profile.length_m == 0:
            return self.end_m
        s = self.profile.distance_m((t_ns - self.t_start_ns) / 1e9) / self.profile.length_m
        return np.asarray(self.start_m + s * (self.end_m - self.start_m), dtype=np.float64)


class SimRobot:
    """Implements `drivers.interfaces.Robot` on the virtual clock."""

    def __init__(self, clock: SimClock, start_position_m: Sequence[float], rotvec: Sequence[float] = (math.pi, 0, 0),
                 errors: MotionErrors | None = None):
        self._clock = clock
        self.errors = errors or MotionErrors()
        rng = np.random.default_rng([self.errors.seed, 7])
        self._wander = _SmoothNoise(rng, self.errors.repeatability_m / 3.0, _WANDER_HZ)
        self._path_noise = _SmoothNoise(rng, self.errors.path_error_m, _PATH_ERROR_HZ)
        self._rest_m = np.asarray(start_position_m, dtype=np.float64)
        self._rotvec = tuple(float(v) for v in rotvec)
        self._rotation_of: tuple[tuple[float, ...], np.ndarray] | None = None   # (rotvec, its matrix)
        self._segments: list[_Segment] = []
        self._connected = False
        # the controller's view, as a UR reports it (drivers/robot/ur_safety.py decodes it)
        self._robot_mode = int(RobotMode.RUNNING)
        self._safety_mode = int(SafetyMode.NORMAL)
        self._safety_bits = bits(SafetyStatusBit.NORMAL)
        self._runtime_state = RUNTIME_STATE_PLAYING
        self._tcp_offset = TcpPose(0, 0, 0, 0, 0, 0)
        self._last_sample_ns = (clock.now_ns() // CONTROLLER_PERIOD_NS) * CONTROLLER_PERIOD_NS
        self._stall_until_ns = 0
        self._lock = threading.Lock()

    # -- Robot -----------------------------------------------------------------------------------
    def connect(self) -> None:
        self._connected = True
        self._last_sample_ns = (self._clock.now_ns() // CONTROLLER_PERIOD_NS) * CONTROLLER_PERIOD_NS

    def close(self) -> None:
        if self._connected:
            self.stop()
        self._connected = False

    def set_tcp(self, tcp_offset: TcpPose) -> None:
        self._tcp_offset = tcp_offset

    def tcp_pose(self) -> TcpPose:
        return self._pose(self.reported_position_at(self._clock.now_ns()))

    def move_linear(self, pose: TcpPose, speed_m_s: float, accel_m_s2: float, asynchronous: bool = False) -> None:
        self.move_path([PathWaypoint(pose, speed_m_s, accel_m_s2, 0.0)], asynchronous)

    def move_path(self, waypoints: Sequence[PathWaypoint], asynchronous: bool = False) -> None:
        self._require_ready()
        for i, w in enumerate(waypoints):
            if not (0 < w.speed_m_s <= MAX_TOOL_SPEED_M_S and 0 < w.accel_m_s2 <= MAX_TOOL_ACCEL_M_S2):
                raise ValueError(
                    f"waypoint {i}: speed {w.speed_m_s} m/s / accel {w.accel_m_s2} m/s^2 outside "
                    f"(0, {MAX_TOOL_SPEED_M_S}] / (0, {MAX_TOOL_ACCEL_M_S2}]"
                )
        with self._lock:
            t_ns = self._clock.now_ns()
            here = self._position_locked(t_ns)
            self._segments = []
            for w in waypoints:
                target = np.asarray(w.pose.position_m, dtype=np.float64)
                length = float(np.linalg.norm(target - here))
                seg = _Segment(t_ns, here, target, TrapezoidProfile(length, w.speed_m_s, w.accel_m_s2))
                self._segments.append(seg)
                t_ns, here = seg.t_end_ns, target
                self._rotvec = tuple(w.pose[3:6])
            self._rest_m = here
        if not asynchronous:
            self._clock.sleep_until_ns(self.motion_end_ns())

    def motion_done(self) -> bool:
        return self._clock.now_ns() >= self.motion_end_ns()

    def stop(self, decel_m_s2: float = 2.0) -> None:
        """Decelerate along the current segment at `decel_m_s2` from wherever the tool is now."""
        with self._lock:
            t_ns = self._clock.now_ns()
            current = next((s for s in self._segments if s.t_start_ns <= t_ns < s.t_end_ns), None)
            if current is None:
                self._rest_m = self._position_locked(t_ns)
                self._segments = []
                return
            speed = current.profile.speed_at((t_ns - current.t_start_ns) / 1e9)
            here = current.position_m(t_ns)
            direction = current.end_m - current.start_m
            norm = float(np.linalg.norm(direction))
            stop_m = speed * speed / (2 * decel_m_s2)
            if speed <= 0 or norm == 0:
                self._segments, self._rest_m = [], here
                return
            end = here + direction / norm * stop_m
            # a pure deceleration: half a triangle whose peak is the current speed
            profile = TrapezoidProfile(2 * stop_m, speed, decel_m_s2)
            ramp_ns = int(round(profile.ramp_s * 1e9))
            self._segments = [_Segment(t_ns - ramp_ns, here - direction / norm * stop_m, end, profile)]
            self._rest_m = end

    def state(self) -> RobotState:
        return RobotState(
            connected=self._connected,
            program_running=self._connected and self._runtime_state == RUNTIME_STATE_PLAYING,
            protective_stop=bool(self._safety_bits >> SafetyStatusBit.PROTECTIVE_STOPPED & 1),
            emergency_stop=bool(self._safety_bits >> SafetyStatusBit.EMERGENCY_STOPPED & 1),
            moving=not self.motion_done(),
            causes=decode_safety(self._robot_mode, self._safety_mode, self._safety_bits),
        )

    def drain_poses(self) -> list[PoseSample]:
        now = self._clock.now_ns()
        out: list[PoseSample] = []
        t = self._last_sample_ns + CONTROLLER_PERIOD_NS
        while t <= now:
            if t >= self._stall_until_ns:  # samples inside a stall never leave the controller
                out.append(PoseSample(t, self._pose(self.reported_position_at(t)), controller_time_s=t / 1e9))
            t += CONTROLLER_PERIOD_NS
        self._last_sample_ns = t - CONTROLLER_PERIOD_NS
        return out

    # -- the world's view ------------------------------------------------------------------------
    def position_at(self, t_ns: int) -> np.ndarray:
        """The tool tip in `base` (m) at any instant of the commanded path."""
        with self._lock:
            return self._position_locked(t_ns)

    def reported_position_at(self, t_ns: int) -> np.ndarray:
        """What the controller reports at `t_ns`: the commanded path, `pose_lag_ns` ago."""
        return self.position_at(t_ns - self.errors.pose_lag_ns)

    def true_position_at(self, t_ns: int) -> np.ndarray:
        """Where the real tool tip is at `t_ns` (m, `base`): the commanded path plus the arm's errors.

        The world renders this; nothing the orchestrator reads is derived from it.
        """
        e = self.errors
        here = self.position_at(t_ns)
        if e == MotionErrors(seed=e.seed):
            return here
        t_s = t_ns / 1e9
        offset = self._wander.at(t_s)
        if e.path_error_m > 0:
            step_ns = 1_000_000
            speed = float(np.linalg.norm(self.position_at(t_ns + step_ns) - self.position_at(t_ns - step_ns))) / 2e-3
            offset = offset + self._path_noise.at(t_s) * (speed / PATH_ERROR_REFERENCE_M_S)
        if any(e.tcp_offset_error_m):
            offset = offset + self._rotation() @ np.asarray(e.tcp_offset_error_m)
        return np.asarray(here + offset, dtype=np.float64)

    @property
    def tool_rotation(self) -> np.ndarray:
        """The tool's orientation in `base` (3 x 3), as last commanded."""
        return self._rotation().copy()

    def _rotation(self) -> np.ndarray:
        """The matrix of the commanded rotation vector, kept until a move commands another one:
        the world asks for it on every pulse, and a sweep holds one orientation."""
        rotvec, cached = self._rotvec, self._rotation_of
        if cached is None or cached[0] != rotvec:
            cached = (rotvec, rotation_from_rotation_vector(rotvec))
            self._rotation_of = cached
        return cached[1]

    def motion_end_ns(self) -> int:
        with self._lock:
            return self._segments[-1].t_end_ns if self._segments else self._clock.now_ns()

    def stall_poses(self, duration_s: float) -> None:
        """Fault injection: the pose stream stops for `duration_s` (the arm keeps moving)."""
        self._stall_until_ns = self._clock.now_ns() + int(duration_s * 1e9)

    def trip_protective_stop(self) -> None:
        """Fault injection: the controller stops the arm where it is."""
        self.trip("protective_stop")

    def trip(self, stop: str) -> None:
        """Fault injection: one of a UR's stops (`sim_backends.rtde_controller.STOPS`), as its controller
        reports it; the arm stops where it is and the control script ends (a release does not restart it)."""
        safety_mode, status_bits, robot_mode, program_after = STOPS[stop]
        self.stop(decel_m_s2=MAX_TOOL_ACCEL_M_S2)
        self._safety_mode, self._safety_bits = int(safety_mode), status_bits
        if robot_mode is not None:
            self._robot_mode = robot_mode
        if self._runtime_state == RUNTIME_STATE_PLAYING:
            self._runtime_state = program_after

    # -- internals -------------------------------------------------------------------------------
    def _position_locked(self, t_ns: int) -> np.ndarray:
        for seg in self._segments:
            if t_ns < seg.t_start_ns:
                return seg.start_m
            if t_ns < seg.t_end_ns:
                return seg.position_m(t_ns)
        return self._rest_m

    def _pose(self, position_m: np.ndarray) -> TcpPose:
        return TcpPose(float(position_m[0]), float(position_m[1]), float(position_m[2]), *self._rotvec)

    def _require_ready(self) -> None:
        if not self._connected:
            raise RobotFault("sim robot: not connected")
        causes = self.state().causes
        if causes:
            raise RobotFault("sim robot: " + "; ".join(c.text for c in causes))
        if self._runtime_state != RUNTIME_STATE_PLAYING:
            raise RobotFault("sim robot: control script not running")
