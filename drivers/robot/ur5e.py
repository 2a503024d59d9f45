"""The UR5e over RTDE (`ur_rtde`): motion commands, safety state and the 500 Hz pose stream.

The robot's pose is the ground truth of every run, so this driver cares most about two things:
that nothing implausible is ever sent to the arm (every number is checked here, before the first
byte leaves the host), and that each pose sample carries the time the controller measured it,
moved onto the host clock, rather than the time Python happened to look at it.

`ur_rtde` keeps only the latest RTDE package, with no history, so the poller samples it at twice
the output rate and drops repeated controller timestamps: sampling at the output rate itself would
alias against the controller's cycle and lose packages whenever the thread is late.

When the controller drops the link (a reboot, a network hiccup) the poller reconnects the receive
interface by itself, with a backoff, and re-estimates the clock offset, since a rebooted
controller's clock restarts. The control interface is not reconnected: see `UR5eRobot`.
"""

from __future__ import annotations

import ctypes
import logging
import math
import numbers
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from drivers.interfaces import (
    Clock,
    DeviceError,
    DeviceTimeout,
    PathWaypoint,
    PoseSample,
    RobotFault,
    RobotState,
    SafetyCause,
    TcpPose,
)
from drivers.robot.rtde_probe import probe_rtde
from drivers.robot.ur_safety import decode_safety

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------
# Limits, checked before anything is sent.
# ---------------------------------------------------------------------------------------------

# UR5e datasheet: "typical TCP speed 1 m/s". The e-Series default safety configuration allows
# 1.5 m/s and ur_rtde itself accepts up to 3 m/s, so 1.0 m/s sits below every limit the arm would
# enforce on its own. A photoacoustic sweep runs at mm/s to a few cm/s: anything above this is a
# unit mistake (mm/s passed as m/s), and it should fail here rather than on the controller.
UR5E_MAX_TCP_SPEED_M_S = 1.0

# URScript's default for movel is 1.2 m/s²; 1.5 m/s² leaves that default usable with headroom while
# keeping a fibre-coupled tool near a probe in a water tank away from jerks. ur_rtde's own bound is
# orders of magnitude higher and says nothing about safe operation of this rig.
UR5E_MAX_TCP_ACCEL_M_S2 = 1.5

# e-Series controllers publish RTDE at up to 500 Hz; a higher request is refused by the controller.
UR5E_MAX_RTDE_FREQUENCY_HZ = 500.0

# Beyond any tool a UR5e (850 mm reach) can carry: a larger TCP offset is a mm-vs-m mistake.
UR5E_MAX_TCP_OFFSET_M = 1.0

_DEFAULT_STOP_DECEL_M_S2 = 2.0
_OFFSET_READS = 8                 # clock-offset estimate: reads, one receive period apart
_SEQLOCK_RETRIES = 3              # re-reads when a package landed between timestamp and pose
_ASYNC_START_GRACE_S = 1.0        # see motion_done()
_JOIN_TIMEOUT_S = 2.0

RTDE_PORT = 30004                 # fixed on every UR controller; ur_rtde offers no other
DEFAULT_CONNECT_TIMEOUT_S = 3.0   # connect + first reply of the controller, unless the rig file says otherwise
_RUNTIME_STATE_PLAYING = 2        # RTDE runtime_state: ur_rtde's isProgramRunning()
_RUNTIME_STATE_NAMES = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
_SCRIPT_POLL_S = 0.02
_MOVING_SPEED_M_S = 1e-4          # a tool slower than 0.1 mm/s counts as still (encoder noise)
_REMOTE_CONTROL_ACTION = ("on the pendant tap the Local/Remote icon at the top right and choose Remote Control "
                          "(if it is missing, enable it first under Settings > System > Remote Control)")
_PROBE_TIMEOUT_S = 0.2            # TCP probe of the RTDE port before each reconnect attempt
_RECONNECT_MIN_S = 0.05           # reconnect backoff: doubles from this after each failed attempt,
_RECONNECT_MAX_S = 1.0            # up to this

# ur_rtde receive interfaces whose destructor would abort the process (see UR5eRobot._release_receive).
_UNRELEASABLE: list[Any] = []


def _keep_forever(obj: Any) -> None:
    """Never let `obj` be destroyed, not even while the interpreter shuts down.

    A reference in a module global is not enough: finalisation clears module globals, and the
    destructor would then run (and abort) at exit. A reference nobody owns is never given back.
    """
    _UNRELEASABLE.append(obj)
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))


# ---------------------------------------------------------------------------------------------
# The subset of ur_rtde this driver uses, typed so that test fakes are checked against it.
# Positional-only, because the bindings' parameter names are not part of the contract.
# ---------------------------------------------------------------------------------------------


class RtdeControl(Protocol):
    def moveL(self, pose: list[float], speed: float, acceleration: float, asynchronous: bool, /) -> bool: ...

    def movePath(self, path: Any, asynchronous: bool, /) -> bool: ...

    def stopL(self, deceleration: float, /) -> None: ...

    def setTcp(self, tcp_offset: list[float], /) -> bool: ...

    def getAsyncOperationProgress(self) -> int: ...

    def isSteady(self) -> bool: ...

    def isProgramRunning(self) -> bool: ...

    def isConnected(self) -> bool: ...

    def reuploadScript(self) -> bool: ...

    def disconnect(self) -> None: ...


class RtdeReceive(Protocol):
    def getTimestamp(self) -> float: ...

    def getActualTCPPose(self) -> list[float]: ...

    def getActualTCPSpeed(self) -> list[float]: ...

    def isProtectiveStopped(self) -> bool: ...

    def isEmergencyStopped(self) -> bool: ...

    def getRobotMode(self) -> int: ...

    def getSafetyMode(self) -> int: ...

    def getSafetyStatusBits(self) -> int: ...

    def getRuntimeState(self) -> int: ...

    def isConnected(self) -> bool: ...

    def reconnect(self) -> bool: ...

    def disconnect(self) -> None: ...


ControlFactory = Callable[[str], RtdeControl]
ReceiveFactory = Callable[[str, float], RtdeReceive]
PortProbe = Callable[[str], None]  # raises OSError unless the controller's RTDE port accepts a connection
# (host, timeout_s): returns once the controller answers RTDE, else raises DeviceTimeout / DeviceError
HandshakeProbe = Callable[[str, float], None]


# ---------------------------------------------------------------------------------------------
# Conversions and checks (pure, so they are tested without a robot)
# ---------------------------------------------------------------------------------------------


def tcp_offset_from_mm_deg(
    x_mm: float, y_mm: float, z_mm: float, rx_deg: float, ry_deg: float, rz_deg: float
) -> TcpPose:
    """The lab measures the tip in mm and the pendant shows rotation vectors in deg; RTDE wants m and rad."""
    return TcpPose(
        x_mm / 1000.0, y_mm / 1000.0, z_mm / 1000.0,
        math.radians(rx_deg), math.radians(ry_deg), math.radians(rz_deg),
    )


def _check_finite(name: str, value: float) -> None:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise ValueError(f"{name} = {value!r}: must be a finite number")


def _check_pose(name: str, pose: TcpPose) -> None:
    if len(pose) != 6:
        raise ValueError(f"{name}: a pose has 6 components, got {len(pose)}")
    for field_name, value in zip(TcpPose._fields, pose, strict=True):
        _check_finite(f"{name}.{field_name}", value)


def _check_range(name: str, value: float, high: float, unit: str) -> None:
    """Reject `value` outside (0, high]; zero is refused too, since the controller would never arrive."""
    _check_finite(name, value)
    if not 0.0 < value <= high:
        raise ValueError(f"{name} = {value} {unit}: allowed range is (0, {high}] {unit}")


def path_rows(
    waypoints: Sequence[PathWaypoint],
    max_speed_m_s: float = UR5E_MAX_TCP_SPEED_M_S,
    max_accel_m_s2: float = UR5E_MAX_TCP_ACCEL_M_S2,
) -> list[list[float]]:
    """Check a path and lay it out as ur_rtde's rows [x, y, z, rx, ry, rz, speed, accel, blend].

    Blend zones of neighbouring waypoints must not overlap, or the controller aborts the program
    mid-path ("blend radius overlap"); catching it here refuses the path before the arm moves.
    """
    if len(waypoints) == 0:
        raise ValueError("waypoints: a path needs at least one waypoint")
    rows: list[list[float]] = []
    for i, wp in enumerate(waypoints):
        name = f"waypoints[{i}]"
        _check_pose(f"{name}.pose", wp.pose)
        _check_range(f"{name}.speed_m_s", wp.speed_m_s, max_speed_m_s, "m/s")
        _check_range(f"{name}.accel_m_s2", wp.accel_m_s2, max_accel_m_s2, "m/s^2")
        _check_finite(f"{name}.blend_m", wp.blend_m)
        if wp.blend_m < 0.0:
            raise ValueError(f"{name}.blend_m = {wp.blend_m} m: allowed range is [0, inf) m")
        rows.append([*map(float, wp.pose), float(wp.speed_m_s), float(wp.accel_m_s2), float(wp.blend_m)])
    for i in range(len(waypoints) - 1):
        a, b = waypoints[i], waypoints[i + 1]
        distance_m = math.dist(a.pose.position_m, b.pose.position_m)
        if a.blend_m + b.blend_m > distance_m:
            raise ValueError(
                f"waypoints[{i}].blend_m + waypoints[{i + 1}].blend_m = {a.blend_m + b.blend_m} m: "
                f"allowed range is [0, {distance_m:.6g}] m (the distance between them), or the blends overlap"
            )
    return rows


def _ur_path(rows: list[list[float]]) -> Any:
    """ur_rtde's movePath takes its own Path object, not a list; built here so the rows stay testable."""
    from rtde_control import Path

    path = Path()
    path.appendMovelPath(rows)
    return path


def _default_control_factory(host: str) -> RtdeControl:
    from rtde_control import RTDEControlInterface

    control: RtdeControl = RTDEControlInterface(host)
    return control


def _probe_rtde_port(host: str) -> None:
    """Open and close a TCP connection to the RTDE port; OSError if nothing answers within 0.2 s.

    ur_rtde's reconnect() holds the GIL and its TCP connect has no timeout: called on an
    unreachable controller it would freeze the whole process, Ctrl-C included. This probe runs in
    Python, with a timeout and the GIL released, so reconnect() is only called on a port that answers.
    """
    with socket.create_connection((host, RTDE_PORT), timeout=_PROBE_TIMEOUT_S):
        pass


def _default_receive_factory(host: str, frequency_hz: float) -> RtdeReceive:
    from rtde_receive import RTDEReceiveInterface

    receive: RtdeReceive = RTDEReceiveInterface(host, frequency_hz)
    return receive


# ---------------------------------------------------------------------------------------------
# The driver
# ---------------------------------------------------------------------------------------------


class UR5eRobot:
    """A UR5e e-Series behind `Robot`.

    Thread use: the poller thread only touches the receive interface. Control calls are not
    serialised here, because `stop()` must be able to cut in from the safety thread; ur_rtde can
    only interrupt a motion that was started with `asynchronous=True`, so the orchestrator should
    command moves asynchronously and poll `motion_done()` whenever a stop may be needed.

    Link loss: when the receive interface reports the link down, the poller counts it
    (`link_losses`), then probes the RTDE port and calls ur_rtde's `reconnect()` with a backoff
    doubling from 0.05 s to 1 s until the controller answers; once the first package is in it
    re-estimates the clock offset and the stream resumes (`reconnects`). While it is down
    `state().connected` is False, so a sweep in progress is aborted by the robot-health check
    (the intended outcome: no pose ground truth, no sweep).

    Two ur_rtde hazards shape this. Its reconnect() holds the GIL and connects without a timeout,
    hence the Python probe first; the probe cannot help if the port accepts but the controller
    never answers the handshake (ur_rtde's reads have no timeout either): the process would hang
    there. And a reconnect() that fails half-way leaves the interface claiming to be connected
    over a dead socket, whose disconnect (also run by its destructor) aborts the process: the
    poller keeps reconnecting regardless, and `close()` keeps such an interface alive for good.

    The control interface is deliberately not reconnected: ur_rtde's own reconnect for it
    re-uploads the control script over and over. After a link loss every command keeps failing
    with `RobotFault` ("connection to the controller lost") and `state().connected` stays False;
    to recover control, call `close()` and then `connect()`.
    """

    def __init__(
        self,
        host: str,
        clock: Clock,
        frequency_hz: float = 500.0,
        control_factory: ControlFactory | None = None,
        receive_factory: ReceiveFactory | None = None,
        pose_buffer: int = 30000,
        *,
        max_speed_m_s: float = UR5E_MAX_TCP_SPEED_M_S,
        max_accel_m_s2: float = UR5E_MAX_TCP_ACCEL_M_S2,
        port_probe: PortProbe | None = None,
        connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
        handshake_probe: HandshakeProbe | None = None,
    ) -> None:
        if not host:
            raise ValueError("host: must name the controller (IP address or hostname)")
        _check_range("frequency_hz", frequency_hz, UR5E_MAX_RTDE_FREQUENCY_HZ, "Hz")
        if pose_buffer < 1:
            raise ValueError(f"pose_buffer = {pose_buffer}: allowed range is [1, inf) samples")
        # The lab may tighten the driver's ceilings, never loosen them.
        _check_range("max_speed_m_s", max_speed_m_s, UR5E_MAX_TCP_SPEED_M_S, "m/s")
        _check_range("max_accel_m_s2", max_accel_m_s2, UR5E_MAX_TCP_ACCEL_M_S2, "m/s^2")
        _check_range("connect_timeout_s", connect_timeout_s, 60.0, "s")
        self.host = host
        self.connect_timeout_s = float(connect_timeout_s)
        self._handshake_probe: HandshakeProbe = handshake_probe or probe_rtde
        self.script_note = ""       # what connect() found of the control script, for `hil doctor`
        self.script_uploads = 0     # control scripts this driver had to upload anew (after a stop)
        self._clock = clock
        self._frequency_hz = float(frequency_hz)
        self._control_factory: ControlFactory = control_factory or _default_control_factory
        self._receive_factory: ReceiveFactory = receive_factory or _default_receive_factory
        self._port_probe: PortProbe = port_probe or _probe_rtde_port
        self.max_speed_m_s = float(max_speed_m_s)
        self.max_accel_m_s2 = float(max_accel_m_s2)

        self._control: RtdeControl | None = None
        self._receive: RtdeReceive | None = None
        self._offset_ns = 0
        self._poses: deque[PoseSample] = deque(maxlen=pose_buffer)
        self._poses_lock = threading.Lock()
        self._stop_poller = threading.Event()
        self._poller: threading.Thread | None = None
        self._missed = 0
        self._overflowed = 0
        self._link_up = False      # the pose stream is live: connected, and the offset is current
        self._link_losses = 0
        self._reconnects = 0
        self._receive_unsafe = False  # see _try_reconnect
        # motion_done() bookkeeping for the last asynchronous command
        self._async_pending = False
        self._async_progress_before = 0
        self._async_seen_running = False
        self._async_started_s = 0.0

    # -- lifecycle ---------------------------------------------------------------------------

    def connect(self) -> None:
        """Connect both interfaces, within `connect_timeout_s` for the controller's first answers.

        Order matters. The Python probe first: ur_rtde's constructors wait without a timeout and
        hold the GIL, so only a controller that answered RTDE in time is handed to them. Then the
        read-only receive interface, whose safety state decides whether the control interface is
        opened at all: an arm in a stop, powered off or with its brakes on cannot start a program,
        and the operator is told what to do on the pendant instead. The control interface then
        uploads ur_rtde's control script; one that does not start is uploaded once more.
        """
        if self._control is not None:
            return
        self._handshake_probe(self.host, self.connect_timeout_s)
        # Receive first: it is read-only, so a refused connection leaves no script on the controller.
        try:
            receive = self._receive_factory(self.host, self._frequency_hz)
        except Exception as exc:
            raise DeviceError(
                f"UR5e at {self.host}: cannot open the RTDE receive interface "
                f"at {self._frequency_hz} Hz: {exc}"
            ) from exc
        try:
            self._wait_first_package(receive)
            causes = self._causes(receive)
            if causes:
                raise RobotFault(self._not_ready_message(causes))
            runtime_state = _ask(receive.getRuntimeState, None)
        except Exception:
            self._release_receive(receive)
            raise
        try:
            control = self._control_factory(self.host)
        except Exception as exc:
            self._release_receive(receive)
            if "remote control" in str(exc).lower():
                raise DeviceError(f"UR5e at {self.host}: the arm is in Local mode and refuses hil's control "
                                  f"script. To do: {_REMOTE_CONTROL_ACTION} ({exc})") from exc
            raise DeviceError(
                f"UR5e at {self.host}: cannot open the RTDE control interface "
                f"(is the pendant in Remote Control mode?): {exc}"
            ) from exc
        try:
            if isinstance(runtime_state, int) and runtime_state != _RUNTIME_STATE_PLAYING:
                # ur_rtde's constructor uploads its script when none plays, as after a stop or a reboot
                self.script_uploads += 1
                self.script_note = (f"the control script was not running (runtime state "
                                    f"{_RUNTIME_STATE_NAMES.get(runtime_state, runtime_state)}, as a stop or a "
                                    "restart leaves it): uploaded anew")
            else:
                self.script_note = "control script uploaded"
            if not _ask(control.isProgramRunning, False):
                self._reupload(control, receive)
            offset_ns = self._estimate_offset_ns(receive)
        except Exception:
            _quietly(control.disconnect, f"UR5e at {self.host}: disconnect control")
            self._release_receive(receive)
            raise
        self._receive, self._control, self._offset_ns = receive, control, offset_ns
        self._async_pending = False
        self._link_up = True
        self._stop_poller.clear()
        self._poller = threading.Thread(target=self._poll, name=f"ur5e-poses-{self.host}", daemon=True)
        self._poller.start()
        log.info("UR5e at %s: connected, controller-to-host offset %d ns", self.host, offset_ns)

    def recover_control(self) -> str:
        """Bring back the control script that a stop ended; returns what was done.

        On a UR a protective stop or an e-stop ends ur_rtde's control script, and releasing the
        stop does not restart it: every command would fail with "script not running". While a
        cause remains (the stop not yet released, the arm powered off) nothing is sent and the
        `RobotFault` says what to do on the pendant; once none does, the script is uploaded again.
        """
        control, receive = self._require_control(), self._require_receive()
        causes = self._causes(receive)
        if causes:
            raise RobotFault(self._not_ready_message(causes))
        if _ask(control.isProgramRunning, False):
            return "control script running"
        self._reupload(control, receive)
        return "the stop was released but the control script had ended: re-uploaded, running"

    def _reupload(self, control: RtdeControl, receive: RtdeReceive) -> None:
        """ur_rtde's reuploadScript() returns once the script is sent, not when it runs: poll for it."""
        try:
            sent = bool(control.reuploadScript())
        except Exception as exc:
            raise RobotFault(f"UR5e at {self.host}: re-uploading the control script failed: {exc}") from exc
        self.script_uploads += 1
        deadline = time.monotonic() + self.connect_timeout_s
        while sent and time.monotonic() < deadline:
            if _ask(control.isProgramRunning, False):
                self.script_note = "the control script had ended: re-uploaded, running"
                return
            time.sleep(_SCRIPT_POLL_S)
        causes = self._causes(receive)
        if causes:
            raise RobotFault(self._not_ready_message(causes))
        state = _ask(receive.getRuntimeState, None)
        raise RobotFault(
            f"UR5e at {self.host}: the control script does not start (runtime state "
            f"{_RUNTIME_STATE_NAMES.get(state, state)} {self.connect_timeout_s:g} s after the upload). To do: on the "
            f"pendant stop any program that is loaded or paused (the Run tab's stop button), close its pop-ups, "
            f"check that the arm is in Remote Control, then run `hil doctor` again")

    def _wait_first_package(self, receive: RtdeReceive) -> None:
        """The receive interface is up once its first data package is in; within the deadline."""
        deadline = time.monotonic() + self.connect_timeout_s
        while not _ask(receive.getTimestamp, 0.0) > 0.0:
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"UR5e at {self.host}: not answering: no RTDE data package within "
                                    f"{self.connect_timeout_s:g} s of the connection")
            time.sleep(1.0 / self._frequency_hz)

    def _causes(self, receive: RtdeReceive) -> tuple[SafetyCause, ...]:
        """The controller's own view of what keeps the arm from running; () where it cannot be read."""
        robot_mode = _ask(receive.getRobotMode, None)
        safety_mode = _ask(receive.getSafetyMode, None)
        status_bits = _ask(receive.getSafetyStatusBits, None)
        if not all(isinstance(v, int) for v in (robot_mode, safety_mode, status_bits)):
            return ()
        return decode_safety(int(robot_mode), int(safety_mode), int(status_bits))

    def _not_ready_message(self, causes: Sequence[SafetyCause]) -> str:
        return f"UR5e at {self.host}: not ready: " + "; ".join(f"{c.text}. To do: {c.action}" for c in causes)

    def close(self) -> None:
        if self._control is None and self._receive is None and self._poller is None:
            return
        self.stop()
        self._stop_poller.set()
        if self._poller is not None:
            self._poller.join(_JOIN_TIMEOUT_S)
            if self._poller.is_alive():
                log.warning("UR5e at %s: pose poller did not stop within %.1f s", self.host, _JOIN_TIMEOUT_S)
            self._poller = None
        if self._control is not None:
            _quietly(self._control.disconnect, f"UR5e at {self.host}: disconnect control")
            self._control = None
        if self._receive is not None:
            self._release_receive(self._receive)
            self._receive = None
        self._link_up = False

    def _release_receive(self, receive: RtdeReceive) -> None:
        """Disconnect; a receive interface that cannot be disconnected is kept, never destroyed.

        ur_rtde's destructor disconnects again, and a disconnect that raises there (a link left
        half-open by a failed reconnect) aborts the whole process with std::terminate.
        """
        if self._receive_unsafe:
            log.error("UR5e at %s: the RTDE receive interface was left half-connected by a failed "
                      "reconnect; not disconnecting it (ur_rtde would abort the process)", self.host)
            _keep_forever(receive)
            self._receive_unsafe = False
            return
        try:
            receive.disconnect()
        except Exception as exc:
            log.error("UR5e at %s: disconnecting the RTDE receive interface failed (%s); keeping it "
                      "alive so that ur_rtde's destructor cannot abort the process", self.host, exc)
            _keep_forever(receive)

    # -- clock and pose stream ---------------------------------------------------------------

    @property
    def clock_offset_ns(self) -> int:
        """Host minus controller time, estimated at connect and again after each reconnect:
        the controller's clock is not synchronised."""
        return self._offset_ns

    @property
    def link_losses(self) -> int:
        """Times the receive interface reported the link to the controller down."""
        return self._link_losses

    @property
    def reconnects(self) -> int:
        """Times the pose stream came back after a link loss (reconnected, offset re-estimated)."""
        return self._reconnects

    @property
    def samples_missed(self) -> int:
        """Controller packages skipped between two polls (gaps in the controller's timestamps)."""
        return self._missed

    @property
    def samples_overflowed(self) -> int:
        """Samples dropped because nobody drained the buffer in time."""
        return self._overflowed

    def _estimate_offset_ns(self, receive: RtdeReceive) -> int:
        """Host minus controller time; the smallest over a few reads, since latency only ever adds.

        The controller stamp is read before the host clock, so each difference is the offset plus
        a non-negative transport and scheduling delay.
        """
        period_s = 1.0 / self._frequency_hz
        best: int | None = None
        for i in range(_OFFSET_READS):
            if i:
                time.sleep(period_s)
            controller_s = receive.getTimestamp()
            host_ns = self._clock.now_ns()
            if not math.isfinite(controller_s) or controller_s <= 0.0:
                continue  # no package received yet
            diff_ns = host_ns - round(controller_s * 1e9)
            best = diff_ns if best is None else min(best, diff_ns)
        if best is None:
            raise DeviceError(f"UR5e at {self.host}: the controller sent no timestamp; is RTDE enabled?")
        return best

    def _read_consistent(self, receive: RtdeReceive) -> tuple[float, list[float]] | None:
        """Timestamp and pose from the same package: ur_rtde may swap packages between two getters."""
        for _ in range(_SEQLOCK_RETRIES):
            before_s = receive.getTimestamp()
            pose = receive.getActualTCPPose()
            after_s = receive.getTimestamp()
            if before_s == after_s:
                return before_s, list(pose)
        return None

    def _try_reconnect(self, receive: RtdeReceive) -> bool:
        """One reconnect attempt: probe the port from Python first, then let ur_rtde reconnect."""
        try:
            self._port_probe(self.host)
        except Exception as exc:  # OSError from the default probe; nothing may end the poller
            log.debug("UR5e at %s: RTDE port %d not answering: %s", self.host, RTDE_PORT, exc)
            return False
        try:
            ok = bool(receive.reconnect())
        except Exception as exc:  # ur_rtde raises RuntimeError("Could not connect ...", "read: ...")
            # A reconnect that fails after its TCP connect (the controller closed the link during the
            # handshake, as one that is shutting down does) leaves ur_rtde believing it is connected,
            # over a dead socket; its disconnect() then raises, and its destructor aborts the process.
            # Only a later successful reconnect() repairs that.
            self._receive_unsafe = bool(_ask(receive.isConnected, False))
            log.debug("UR5e at %s: RTDE reconnect failed: %s", self.host, exc)
            return False
        self._receive_unsafe = False
        return ok

    def _resync(self, receive: RtdeReceive) -> bool:
        """Re-estimate the clock offset on a reconnected link; False until its first package is in."""
        try:
            if not receive.getTimestamp() > 0.0:
                return False
            self._offset_ns = self._estimate_offset_ns(receive)
        except Exception as exc:
            log.debug("UR5e at %s: clock offset after reconnect not yet available: %s", self.host, exc)
            return False
        return True

    def _poll(self) -> None:
        receive = self._receive
        assert receive is not None
        poll_s = 0.5 / self._frequency_hz
        expected_dt_s = 1.0 / self._frequency_hz
        last_s = -math.inf
        failing = False
        # Link states: up (sampling), down (reconnecting; ur_rtde's isConnected() is not trusted,
        # see _try_reconnect) and resync (reconnected; the offset must be renewed before sampling).
        down = resync = False
        backoff_s = _RECONNECT_MIN_S
        while not self._stop_poller.is_set():
            if down:
                # Wait first: a controller that is shutting down closes its connections a moment
                # before its port, and a reconnect caught in between fails half-way.
                if self._stop_poller.wait(backoff_s):
                    break
                if self._try_reconnect(receive):
                    down, resync = False, True
                else:
                    backoff_s = min(2.0 * backoff_s, _RECONNECT_MAX_S)
                continue
            try:
                connected = receive.isConnected()
                read = None if resync or not connected else self._read_consistent(receive)
            except Exception as exc:
                if not failing:
                    log.warning("UR5e at %s: reading the pose stream failed: %s", self.host, exc)
                failing = True
                self._stop_poller.wait(10 * poll_s)
                continue
            if failing:
                log.info("UR5e at %s: pose stream readable again", self.host)
                failing = False
            if not connected:
                if self._link_up:
                    self._link_up = False
                    self._link_losses += 1
                    log.warning("UR5e at %s: RTDE link lost; reconnecting the pose stream "
                                "(control stays down until close() and connect())", self.host)
                down, resync = True, False
                continue
            if resync:
                if not self._resync(receive):
                    self._stop_poller.wait(poll_s)
                    continue
                # A rebooted controller's clock restarts: its stamps are not comparable to the old ones.
                resync, last_s, backoff_s = False, -math.inf, _RECONNECT_MIN_S
                self._reconnects += 1
                self._link_up = True
                log.info("UR5e at %s: RTDE link back, controller-to-host offset %d ns",
                         self.host, self._offset_ns)
                continue
            if read is not None:
                controller_s, pose = read
                # A zero stamp is an empty package: ur_rtde's state right after a (re)connect.
                if controller_s > last_s and controller_s > 0.0 and len(pose) == 6 and math.isfinite(controller_s):
                    if math.isfinite(last_s):
                        gap = round((controller_s - last_s) / expected_dt_s) - 1
                        self._missed += max(gap, 0)
                    last_s = controller_s
                    sample = PoseSample(
                        t_ns=round(controller_s * 1e9) + self._offset_ns,
                        pose=TcpPose(*(float(v) for v in pose)),
                        controller_time_s=controller_s,
                    )
                    with self._poses_lock:
                        if len(self._poses) == self._poses.maxlen:
                            self._overflowed += 1
                        self._poses.append(sample)
            self._stop_poller.wait(poll_s)

    def drain_poses(self) -> list[PoseSample]:
        with self._poses_lock:
            samples = list(self._poses)
            self._poses.clear()
        return samples

    # -- commands ----------------------------------------------------------------------------

    def set_tcp(self, tcp_offset: TcpPose) -> None:
        _check_pose("tcp_offset", tcp_offset)
        length_m = math.dist(tcp_offset.position_m, (0.0, 0.0, 0.0))
        if length_m > UR5E_MAX_TCP_OFFSET_M:
            raise ValueError(
                f"tcp_offset: |position| = {length_m:.4g} m: allowed range is [0, {UR5E_MAX_TCP_OFFSET_M}] m"
            )
        control = self._require_control()
        if not self._call(control.setTcp, [float(v) for v in tcp_offset], what="setTcp"):
            raise RobotFault(f"UR5e at {self.host}: setTcp refused: {self._fault_cause()}")

    def tcp_pose(self) -> TcpPose:
        receive = self._require_receive()
        try:
            pose = receive.getActualTCPPose()
        except Exception as exc:
            raise DeviceError(f"UR5e at {self.host}: cannot read the TCP pose: {exc}") from exc
        if len(pose) != 6:
            raise DeviceError(f"UR5e at {self.host}: TCP pose has {len(pose)} components, expected 6")
        return TcpPose(*(float(v) for v in pose))

    def move_linear(
        self, pose: TcpPose, speed_m_s: float, accel_m_s2: float, asynchronous: bool = False
    ) -> None:
        _check_pose("pose", pose)
        _check_range("speed_m_s", speed_m_s, self.max_speed_m_s, "m/s")
        _check_range("accel_m_s2", accel_m_s2, self.max_accel_m_s2, "m/s^2")
        control = self._require_control()
        self._refuse_if_stopped("moveL")
        before = self._mark_async_start(control) if asynchronous else None
        ok = self._call(
            control.moveL, [float(v) for v in pose], float(speed_m_s), float(accel_m_s2), bool(asynchronous),
            what="moveL",
        )
        self._finish_command("moveL", ok, before)

    def move_path(self, waypoints: Sequence[PathWaypoint], asynchronous: bool = False) -> None:
        rows = path_rows(waypoints, self.max_speed_m_s, self.max_accel_m_s2)
        control = self._require_control()
        self._refuse_if_stopped("movePath")
        before = self._mark_async_start(control) if asynchronous else None
        ok = self._call(control.movePath, _ur_path(rows), bool(asynchronous), what="movePath")
        self._finish_command("movePath", ok, before)

    def motion_done(self) -> bool:
        """True once the last motion finished or was stopped; raises `RobotFault` if a fault ended it.

        ur_rtde's async progress register is >= 0 while a motion runs and toggles between -1 and -2
        when one ends, so a finished motion is seen even if it was too short to be caught running.
        A controller script that never toggles would leave that undecidable; after a grace period a
        steady arm counts as done, so a caller never waits forever.
        """
        if not self._async_pending:
            return True
        control = self._require_control()
        self._refuse_if_stopped("the last motion", clear_pending=True)
        progress = self._call(control.getAsyncOperationProgress, what="getAsyncOperationProgress")
        if progress >= 0:
            self._async_seen_running = True
            return False
        if progress != self._async_progress_before or self._async_seen_running:
            self._async_pending = False
            return True
        if time.monotonic() - self._async_started_s > _ASYNC_START_GRACE_S and self._call(
            control.isSteady, what="isSteady"
        ):
            self._async_pending = False
            return True
        return False

    def stop(self, decel_m_s2: float = _DEFAULT_STOP_DECEL_M_S2) -> None:
        # A bad deceleration must not keep the arm moving: fall back to the default rather than raise.
        valid = isinstance(decel_m_s2, numbers.Real) and not isinstance(decel_m_s2, bool)
        if not (valid and math.isfinite(decel_m_s2) and decel_m_s2 > 0.0):
            log.warning("UR5e at %s: stop(decel_m_s2=%r) invalid, using %.1f m/s^2",
                        self.host, decel_m_s2, _DEFAULT_STOP_DECEL_M_S2)
            decel_m_s2 = _DEFAULT_STOP_DECEL_M_S2
        control = self._control
        self._async_pending = False
        if control is None:
            return
        try:
            control.stopL(float(decel_m_s2))
        except Exception as exc:
            log.error("UR5e at %s: stopL(%.2f) failed (controller gone?): %s", self.host, decel_m_s2, exc)

    def state(self) -> RobotState:
        control, receive = self._control, self._receive
        if control is None or receive is None:
            return RobotState(connected=False, program_running=False, protective_stop=False,
                              emergency_stop=False, moving=False)
        # The poller's view comes first: between a reconnect and the new clock offset the link is up
        # but the stream is not yet usable.
        connected = (self._link_up and bool(_ask(receive.isConnected, False))
                     and bool(_ask(control.isConnected, False)))
        causes = self._causes(receive)
        program_running = bool(_ask(control.isProgramRunning, False))
        # From the measured tool speed, not isSteady(): that is a command to the control script, and
        # one sent just as a stop ends the script waits for ur_rtde's own timeout (seconds) for its reply.
        speed = _ask(receive.getActualTCPSpeed, None)
        moving = (isinstance(speed, Sequence) and len(speed) >= 3
                  and math.dist(speed[:3], (0.0, 0.0, 0.0)) > _MOVING_SPEED_M_S)
        return RobotState(
            connected=connected,
            program_running=program_running,
            protective_stop=bool(_ask(receive.isProtectiveStopped, False)),
            emergency_stop=bool(_ask(receive.isEmergencyStopped, False)),
            moving=moving,
            causes=causes,
        )

    # -- helpers -----------------------------------------------------------------------------

    def _require_control(self) -> RtdeControl:
        if self._control is None:
            raise DeviceError(f"UR5e at {self.host}: not connected")
        return self._control

    def _require_receive(self) -> RtdeReceive:
        if self._receive is None:
            raise DeviceError(f"UR5e at {self.host}: not connected")
        return self._receive

    def _call(self, fn: Callable[..., Any], *args: Any, what: str) -> Any:
        """ur_rtde reports a dead script or link by raising RuntimeError; name the cause instead."""
        try:
            return fn(*args)
        except Exception as exc:
            raise RobotFault(f"UR5e at {self.host}: {what} failed: {self._fault_cause()} ({exc})") from exc

    def _fault_cause(self) -> str:
        receive, control = self._receive, self._control
        causes = self._causes(receive) if receive is not None else ()
        if causes:
            return "; ".join(c.text for c in causes)
        if receive is not None and _ask(receive.isEmergencyStopped, False):
            return "emergency stop"
        if receive is not None and _ask(receive.isProtectiveStopped, False):
            return "protective stop"
        if receive is None or not _ask(receive.isConnected, False) or control is None or not _ask(
            control.isConnected, False
        ):
            return "connection to the controller lost"
        if not _ask(control.isProgramRunning, False):
            return "control script not running (stopped on the pendant or by the controller)"
        return "the controller rejected the command"

    def _refuse_if_stopped(self, what: str, clear_pending: bool = False) -> None:
        receive = self._require_receive()
        causes = self._causes(receive)
        if causes:
            if clear_pending:
                self._async_pending = False
            raise RobotFault(f"UR5e at {self.host}: {what}: robot is in " + "; ".join(c.text for c in causes))
        for check, cause in ((receive.isEmergencyStopped, "emergency stop"),
                             (receive.isProtectiveStopped, "protective stop")):
            if _ask(check, False):
                if clear_pending:
                    self._async_pending = False
                raise RobotFault(f"UR5e at {self.host}: {what}: robot is in {cause}")

    def _mark_async_start(self, control: RtdeControl) -> int:
        return int(self._call(control.getAsyncOperationProgress, what="getAsyncOperationProgress"))

    def _finish_command(self, what: str, ok: Any, progress_before: int | None) -> None:
        if not ok:
            self._async_pending = False
            raise RobotFault(f"UR5e at {self.host}: {what} failed: {self._fault_cause()}")
        if progress_before is None:
            self._async_pending = False
        else:
            self._async_pending = True
            self._async_progress_before = progress_before
            self._async_seen_running = False
            self._async_started_s = time.monotonic()


def _ask(fn: Callable[[], Any], default: Any) -> Any:
    """A status getter that must not raise: a dead link reads as the given default."""
    try:
        return fn()
    except Exception:
        return default


def _quietly(fn: Callable[[], Any], what: str) -> None:
    try:
        fn()
    except Exception as exc:
        log.warning("%s failed: %s", what, exc)
