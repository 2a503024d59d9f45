"""A simulated UR controller speaking RTDE (protocol v2), so that `ur_rtde` itself runs in CI.

The RTDE port (30004) alone is enough for `rtde_receive.RTDEReceiveInterface` to connect,
negotiate, set up its output recipe and stream data packages at 500 Hz. For
`rtde_control.RTDEControlInterface` the sim also serves the dashboard (29999) and the script ports
(30001-30003) and plays the part of ur_rtde's control script in the RTDE registers: ready in
output_int_register_0, a command in input_int_register_0, done, cleared, ready again. `ur_rtde`
always uses these fixed ports, so each controller takes its own loopback address (127.0.0.x);
Linux routes the whole 127/8 block to `lo`, so any of them can be bound without setup.

Wire format (Universal Robots' RTDE guide): every package is a big-endian header, uint16 size
(header included) and uint8 type, then the payload. The client asks for the protocol version
(`V`), the controller version (`v`), an output recipe (`O`: double frequency, then the
comma-separated variable names; ur_rtde's list ends with an empty name after the last comma),
optionally input recipes (`I`), then start (`S`); the controller then sends data packages (`U`:
uint8 recipe id, then each variable in recipe order) until pause (`P`) or disconnect.

Safety as a real controller has it (`trip(stop)`, `STOPS`): each stop sets the safety mode, the
safety status bits and, where the arm loses power (an e-stop, a violation, a fault), the robot
mode; a protective stop or an e-stop ends the control script (runtime state PAUSED) and releasing
the stop does not resume it, only a new upload does; a safeguard stop holds the program and resumes
it on reset. The dashboard answers `robotmode`, `safetystatus`, `unlock protective stop` (refused
within 5 s of the stop, as on a UR), `restart safety`, `power on` and `brake release`, and in Local
mode (`remote_control=False`) refuses every command but queries, and no uploaded program starts:
ur_rtde's control interface then refuses the arm on a PolyScope >= 5.6 address other than 127.0.0.1.

The server runs in a child process, not a thread. `ur_rtde`'s Python bindings hold the GIL while
the constructor (and `reconnect()`) wait for the handshake, so a server thread in the test's own
process could never answer and the test would deadlock. The child is forked, so `pose_fn` may be
any callable (a lambda, a closure); it is evaluated in the child with the controller timestamp
in seconds, which means it must be a function of time alone, fixed when `start()` is called:
later changes to objects it closes over are not seen (a `SimRobot`'s path must be commanded
before `start()`).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import re
import selectors
import socket
import struct
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any, Final

from drivers.robot.ur_safety import RobotMode, SafetyMode, SafetyStatusBit, bits

RTDE_PORT: Final = 30004

# Package types (ASCII letters, as in the RTDE guide)
RTDE_REQUEST_PROTOCOL_VERSION: Final = 86  # 'V'
RTDE_GET_URCONTROL_VERSION: Final = 118  # 'v'
RTDE_TEXT_MESSAGE: Final = 77  # 'M'
RTDE_DATA_PACKAGE: Final = 85  # 'U'
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS: Final = 79  # 'O'
RTDE_CONTROL_PACKAGE_SETUP_INPUTS: Final = 73  # 'I'
RTDE_CONTROL_PACKAGE_START: Final = 83  # 'S'
RTDE_CONTROL_PACKAGE_PAUSE: Final = 80  # 'P'

_HEADER: Final = struct.Struct(">HB")

# RTDE data types and their big-endian layout.
TYPE_FORMATS: Final[dict[str, str]] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}

# Controller outputs (and the inputs a client may also read back), with their RTDE types.
_VARIABLE_TYPES: Final[dict[str, str]] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D",
    "target_qd": "VECTOR6D",
    "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D",
    "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D",
    "actual_qd": "VECTOR6D",
    "actual_current": "VECTOR6D",
    "actual_current_window": "VECTOR6D",
    "actual_current_as_torque": "VECTOR6D",
    "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64",
    "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D",
    "actual_digital_output_bits": "UINT64",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE",
    "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "ft_raw_wrench": "VECTOR6D",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "payload_inertia": "VECTOR6D",
    "script_control_line": "UINT32",
    "joint_position_deviation_ratio": "DOUBLE",
    "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "UINT32",
}

# Inputs a client may write (setup with 'I'); the controller also lets a recipe read them back.
_INPUT_TYPES: Final[dict[str, str]] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
}

_REGISTER = re.compile(r"(input|output)_(int|double|bit)_register_(\d+)")
_REGISTER_TYPES: Final = {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}

# Enumerations and bits the receive interface reads (RTDE guide / ur_rtde).
ROBOT_MODE_POWER_OFF: Final = int(RobotMode.POWER_OFF)
ROBOT_MODE_IDLE: Final = int(RobotMode.IDLE)
ROBOT_MODE_RUNNING: Final = int(RobotMode.RUNNING)
SAFETY_MODE_NORMAL: Final = int(SafetyMode.NORMAL)
SAFETY_MODE_PROTECTIVE_STOP: Final = int(SafetyMode.PROTECTIVE_STOP)
SAFETY_MODE_ROBOT_EMERGENCY_STOP: Final = int(SafetyMode.ROBOT_EMERGENCY_STOP)
RUNTIME_STATE_STOPPED: Final = 1
RUNTIME_STATE_PLAYING: Final = 2
RUNTIME_STATE_PAUSED: Final = 4
JOINT_MODE_RUNNING: Final = 253
ROBOT_STATUS_POWER_ON: Final = 1 << 0
ROBOT_STATUS_PROGRAM_RUNNING: Final = 1 << 1
SAFETY_STATUS_NORMAL_MODE: Final = 1 << 0
SAFETY_STATUS_PROTECTIVE_STOPPED: Final = 1 << 2
SAFETY_STATUS_ROBOT_EMERGENCY_STOPPED: Final = 1 << 6
SAFETY_STATUS_EMERGENCY_STOPPED: Final = 1 << 7
_B = SafetyStatusBit

# The stops a controller can be put in, as (safety mode, status bits, robot mode after it or None for
# unchanged, what becomes of a playing program). An e-stop cuts the arm's power; a violation or a fault
# does too once safety restarts. A safeguard stop holds the program and resumes it on reset; the others
# end ur_rtde's control script (its runtime state shows PAUSED, and nothing resumes it).
STOPS: Final[dict[str, tuple[int, int, int | None, int]]] = {
    "protective_stop": (SafetyMode.PROTECTIVE_STOP, bits(_B.PROTECTIVE_STOPPED, _B.STOPPED_DUE_TO_SAFETY), None,
                        RUNTIME_STATE_PAUSED),
    "safeguard_stop": (SafetyMode.SAFEGUARD_STOP, bits(_B.SAFEGUARD_STOPPED, _B.STOPPED_DUE_TO_SAFETY), None,
                       RUNTIME_STATE_PAUSED),
    "emergency_stop_robot": (SafetyMode.ROBOT_EMERGENCY_STOP, bits(_B.ROBOT_EMERGENCY_STOPPED,
                             _B.EMERGENCY_STOPPED, _B.STOPPED_DUE_TO_SAFETY), ROBOT_MODE_POWER_OFF,
                             RUNTIME_STATE_PAUSED),
    "emergency_stop_system": (SafetyMode.SYSTEM_EMERGENCY_STOP, bits(_B.SYSTEM_EMERGENCY_STOPPED,
                              _B.EMERGENCY_STOPPED, _B.STOPPED_DUE_TO_SAFETY), ROBOT_MODE_POWER_OFF,
                              RUNTIME_STATE_PAUSED),
    "safety_violation": (SafetyMode.VIOLATION, bits(_B.VIOLATION, _B.STOPPED_DUE_TO_SAFETY), ROBOT_MODE_POWER_OFF,
                         RUNTIME_STATE_STOPPED),
    "safety_fault": (SafetyMode.FAULT, bits(_B.FAULT, _B.STOPPED_DUE_TO_SAFETY), ROBOT_MODE_POWER_OFF,
                     RUNTIME_STATE_STOPPED),
    "powered_off": (SafetyMode.NORMAL, bits(_B.NORMAL), ROBOT_MODE_POWER_OFF, RUNTIME_STATE_STOPPED),
}
PROTECTIVE_STOP_UNLOCK_DELAY_S: Final = 5.0  # a UR refuses to unlock a protective stop sooner
_LOCAL_MODE_REPLY: Final = ("Command is not allowed due to safety reasons, please switch robot to Remote Control "
                            "mode and reconnect to port 29999")
# dashboard commands a controller in Local mode still answers (queries)
_LOCAL_MODE_ALLOWED: Final = frozenset({
    "PolyscopeVersion", "version", "get serial number", "get robot model", "is in remote control", "robotmode",
    "safetymode", "safetystatus", "programState", "running", "get loaded program", "isProgramSaved", "quit",
})

# ur_rtde's control-script handshake (output_int_register_0) and the commands the sim tells apart
SCRIPT_READY: Final = 1
SCRIPT_DONE_WITH_CMD: Final = 2
SCRIPT_NO_CMD: Final = 0
SCRIPT_CMD_STOP_SCRIPT: Final = 255
SCRIPT_CMD_WATCHDOG: Final = 99
# Commands ur_rtde sends without waiting for "done" (so the script stays ready). Only the watchdog
# is told apart: servoJ/servoL/speedJ/speedL/forceMode would be acknowledged like a motion, and
# the next command would then time out waiting for "ready". The UR5e driver uses none of them.
_SCRIPT_STREAMING_COMMANDS: Final = frozenset({SCRIPT_CMD_WATCHDOG})

DASHBOARD_PORT: Final = 29999
SCRIPT_PORTS: Final = (30001, 30002, 30003)  # primary, secondary, real-time: each takes a program

PoseFn = Callable[[float], Sequence[float]]
DEFAULT_POSE: Final = (0.4, -0.1, 0.3, 0.0, math.pi, 0.0)
_DEFAULT_JOINTS: Final = (0.0, -1.57, 1.57, -1.57, -1.57, 0.0)

_POLL_S: Final = 0.01           # how often the child looks at the parent's flags and its sockets
_SEND_TIMEOUT_S: Final = 1.0   # a client that cannot take a package for this long is dropped
# When the sim process was descheduled, it sends the packages it owes back to back (a real
# controller never skips one); beyond this backlog it skips ahead instead.
_MAX_CATCH_UP_TICKS: Final = 50
_SCRIPT_IDLE_S: Final = 0.02   # a script port takes what arrived before this pause as one program
_RECIPE_BUFFER: Final = 8192    # bytes of the last requested output recipe, shared with the parent
_TRACE: Final = bool(os.environ.get("HIL_SIM_RTDE_TRACE"))  # print every request the controller gets
_STOP_TIMEOUT_S: Final = 2.0


def rtde_type(name: str) -> str | None:
    """The RTDE type of a variable an output recipe may name, or None when the controller does not know it."""
    known = _VARIABLE_TYPES.get(name) or _INPUT_TYPES.get(name)
    return known if known is not None else _register_type(name, ("input", "output"))


def rtde_input_type(name: str) -> str | None:
    """The RTDE type of a variable an input recipe may name (one the client writes), or None."""
    known = _INPUT_TYPES.get(name)
    return known if known is not None else _register_type(name, ("input",))


def _register_type(name: str, directions: tuple[str, ...]) -> str | None:
    m = _REGISTER.fullmatch(name)
    if m is None:
        return None
    direction, kind, index_text = m.groups()
    if direction not in directions:
        return None
    index = int(index_text)
    if kind == "bit":
        return "BOOL" if 64 <= index <= 127 else None
    return _REGISTER_TYPES[kind] if 0 <= index <= 47 else None


def _pack(msg_type: int, payload: bytes = b"") -> bytes:
    return _HEADER.pack(_HEADER.size + len(payload), msg_type) + payload


def _text_message(text: str, level: int = 1, source: str = "SimRTDEController") -> bytes:
    """A v2 text message: uint8 length + message, uint8 length + source, uint8 warning level."""
    msg, src = text.encode()[:255], source.encode()[:255]
    return _pack(RTDE_TEXT_MESSAGE, bytes([len(msg)]) + msg + bytes([len(src)]) + src + bytes([level]))


def _recv_exact(conn: socket.socket, n: int, alive: Callable[[], bool]) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        if not alive():
            raise ConnectionError("session closed")
        try:
            chunk = conn.recv(n - len(buf))
        except TimeoutError:
            continue
        if not chunk:
            raise ConnectionError("peer closed")
        buf += chunk
    return bytes(buf)


# ---------------------------------------------------------------------------------------------
# The controller process
# ---------------------------------------------------------------------------------------------


class _Shared:
    """State the parent writes and the child reads (or the other way round), in shared memory."""

    def __init__(self, ctx: Any) -> None:
        self.stop = ctx.Event()
        self.ready = ctx.Event()
        # the controller's safety and program state; `safety` guards a transition (parent or dashboard)
        self.safety = ctx.Lock()
        self.safety_mode = ctx.Value("i", SAFETY_MODE_NORMAL, lock=False)
        self.safety_bits = ctx.Value("I", SAFETY_STATUS_NORMAL_MODE, lock=False)
        self.robot_mode = ctx.Value("i", ROBOT_MODE_RUNNING, lock=False)
        self.runtime_state = ctx.Value("i", RUNTIME_STATE_PLAYING, lock=False)
        self.stopped_at = ctx.Value("d", 0.0, lock=False)    # time.monotonic() of the last stop
        self.unlock_delay_s = ctx.Value("d", PROTECTIVE_STOP_UNLOCK_DELAY_S, lock=False)
        self.remote_control = ctx.Value("b", 1, lock=False)
        self.drop_generation = ctx.Value("i", 0)
        self.drop_done = ctx.Value("i", 0)  # the last generation whose connections the child closed
        self.connections = ctx.Value("i", 0)
        self.clients = ctx.Value("i", 0)
        self.packages_sent = ctx.Value("q", 0)
        self.recipe = ctx.Array("c", _RECIPE_BUFFER)
        self.scripts_received = ctx.Value("i", 0)

    # -- transitions, from the parent (the test) or the child (the dashboard) --------------------

    def trip(self, stop: str) -> None:
        safety_mode, status_bits, robot_mode, program_after = STOPS[stop]
        with self.safety:
            self.safety_mode.value, self.safety_bits.value = int(safety_mode), status_bits
            if robot_mode is not None:
                self.robot_mode.value = robot_mode
            if self.runtime_state.value == RUNTIME_STATE_PLAYING:
                self.runtime_state.value = program_after
            self.stopped_at.value = time.monotonic()

    def clear_safety(self, *, resume: bool = False) -> None:
        with self.safety:
            self.safety_mode.value, self.safety_bits.value = SAFETY_MODE_NORMAL, SAFETY_STATUS_NORMAL_MODE
            if resume and self.runtime_state.value == RUNTIME_STATE_PAUSED:
                self.runtime_state.value = RUNTIME_STATE_PLAYING

    def can_start_program(self) -> bool:
        return bool(self.remote_control.value) and int(self.robot_mode.value) == ROBOT_MODE_RUNNING and int(
            self.safety_mode.value) in (SafetyMode.NORMAL, SafetyMode.REDUCED)

    @property
    def playing(self) -> bool:
        return int(self.runtime_state.value) == RUNTIME_STATE_PLAYING


class _Recipe:
    def __init__(self, recipe_id: int, names: list[str], types: list[str], frequency_hz: float) -> None:
        self.recipe_id = recipe_id
        self.names = names
        self.types = types
        self.frequency_hz = frequency_hz
        self.struct = struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in types))


class _Controller:
    """Runs in the child: accepts clients on the inherited listeners, a thread or two per session."""

    def __init__(
        self, listeners: dict[int, socket.socket], shared: _Shared, pose_fn: PoseFn, frequency_hz: float,
        t0_monotonic: float, version: tuple[int, int, int, int],
    ) -> None:
        self.listeners = listeners
        host = listeners[RTDE_PORT].getsockname()[0]
        self.listener_name = f"{host}:{RTDE_PORT}"
        self.shared = shared
        self.pose_fn = pose_fn
        self.period_s = 1.0 / frequency_hz
        self.frequency_hz = frequency_hz
        self.t0 = t0_monotonic
        self.version = version
        self.sessions: set[Any] = set()
        self.lock = threading.Lock()
        self.frozen_pose: tuple[float, ...] | None = None  # the pose where a stop caught the arm
        self.inputs: dict[str, Any] = {}
        # ur_rtde's control script, emulated: its handshake lives in output_int_register_0
        self.script_lock = threading.Lock()
        self.script_state = SCRIPT_READY if shared.playing else 0
        self.reg_offset = 0
        self.async_operation_id = 0  # ur_rtde reads it from output_int_register_2, bits 24-30

    def run(self) -> None:
        parent = os.getppid()
        selector = selectors.DefaultSelector()
        for port, listener in self.listeners.items():
            listener.setblocking(False)
            selector.register(listener, selectors.EVENT_READ, port)
        self.shared.ready.set()
        generation = self.shared.drop_generation.value
        self.shared.drop_done.value = generation
        while not self.shared.stop.is_set() and os.getppid() == parent:  # an orphan stops itself
            current = self.shared.drop_generation.value
            if current != generation:
                generation = current
                self.close_sessions()
                self.shared.drop_done.value = generation
            for key, _events in selector.select(_POLL_S):
                listener, port = self.listeners[key.data], key.data
                try:
                    conn, _addr = listener.accept()
                except (BlockingIOError, InterruptedError):
                    continue
                self.serve(conn, port)
        self.close_sessions()
        selector.close()
        for listener in self.listeners.values():
            with contextlib.suppress(OSError):
                listener.close()

    def serve(self, conn: socket.socket, port: int) -> None:
        conn.setblocking(True)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # close() shuts the socket down, which wakes a blocked recv at once
        conn.settimeout(_SEND_TIMEOUT_S)
        session: _Session | _DashboardSession | _ScriptSession
        if port == RTDE_PORT:
            session = _Session(self, conn)
            with self.shared.connections.get_lock():
                self.shared.connections.value += 1
        elif port == DASHBOARD_PORT:
            session = _DashboardSession(self, conn)
        else:
            session = _ScriptSession(self, conn)
        with self.lock:
            self.sessions.add(session)
        session.start()

    def close_sessions(self) -> None:
        with self.lock:
            sessions = list(self.sessions)
        for s in sessions:
            s.close()

    def forget(self, session: Any) -> None:
        with self.lock:
            self.sessions.discard(session)

    # -- the control script (ur_rtde's rtde_control.script, emulated) ------------------------

    def script_uploaded(self, script: str) -> None:
        """A program arrived on a script port; a `def` program replaces the running one."""
        with self.shared.scripts_received.get_lock():
            self.shared.scripts_received.value += 1
        if not script.lstrip().startswith("def "):
            return  # `sec` programs run beside the main program
        if not self.shared.can_start_program():
            return  # in Local mode, in a stop, powered off or with brakes on a UR starts no program
        with self.script_lock:
            self.shared.runtime_state.value = RUNTIME_STATE_PLAYING
            self.script_state = SCRIPT_READY if self._command() == 0 else SCRIPT_DONE_WITH_CMD

    def program_stopped(self) -> None:
        with self.script_lock:
            self.shared.runtime_state.value = RUNTIME_STATE_STOPPED
            self.script_state = 0

    def inputs_changed(self) -> None:
        """A client wrote its inputs: the script sees them at once rather than a cycle later."""
        self.script_cycle()

    def script_cycle(self) -> None:
        """One pass of the script's main loop: take a command when ready, signal done, get ready again
        on NO_CMD.

        The real script reads its command register on every controller cycle (it calls sync()), so
        this also runs each cycle, not only when inputs arrive: a program held by a safeguard stop
        ignores the registers, and a NO_CMD written meanwhile (the clear that follows a finished
        motion, when the stop lands just after it) must still make it ready once it resumes.
        """
        with self.script_lock:
            if not self.shared.playing:
                return
            command = self._command()
            if command == SCRIPT_NO_CMD:
                self.script_state = SCRIPT_READY
            elif self.script_state == SCRIPT_READY:
                if command == SCRIPT_CMD_STOP_SCRIPT:
                    self.shared.runtime_state.value = RUNTIME_STATE_STOPPED
                    self.script_state = 0
                elif command not in _SCRIPT_STREAMING_COMMANDS:
                    # motions complete at once: the sim does not move the arm for the control interface
                    self.script_state = SCRIPT_DONE_WITH_CMD
                    if self.inputs.get(f"input_int_register_{self.reg_offset + 1}", 0) == 1:
                        # an asynchronous motion: a new operation id, already finished (not running)
                        self.async_operation_id = (self.async_operation_id + 1) % 128

    def _command(self) -> int:
        return int(self.inputs.get(f"input_int_register_{self.reg_offset}", 0))

    # -- the robot's state -------------------------------------------------------------------

    def tick(self, now: float | None = None) -> int:
        """The controller's cycle count now: the timestamp is tick * period."""
        return int(((time.monotonic() if now is None else now) - self.t0) / self.period_s)

    def values(self, names: list[str], timestamp_s: float) -> list[Any]:
        self.script_cycle()  # this cycle's registers are what the script wrote in it
        shared = self.shared
        safety_mode, safety_bits = int(shared.safety_mode.value), int(shared.safety_bits.value)
        robot_mode = int(shared.robot_mode.value)
        runtime_state = int(shared.runtime_state.value)
        stopped = safety_mode != SAFETY_MODE_NORMAL or robot_mode != ROBOT_MODE_RUNNING
        if stopped:
            if self.frozen_pose is None:
                self.frozen_pose = tuple(float(v) for v in self.pose_fn(timestamp_s))
            pose = self.frozen_pose
        else:
            self.frozen_pose = None
            pose = tuple(float(v) for v in self.pose_fn(timestamp_s))
        playing = runtime_state == RUNTIME_STATE_PLAYING
        powered = robot_mode in (ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING, int(RobotMode.POWER_ON))
        special: dict[str, Any] = {
            "timestamp": timestamp_s,
            "actual_TCP_pose": pose,
            "target_TCP_pose": pose,
            "actual_q": _DEFAULT_JOINTS,
            "target_q": _DEFAULT_JOINTS,
            "robot_mode": robot_mode,
            "joint_mode": (JOINT_MODE_RUNNING,) * 6,
            "safety_mode": safety_mode,
            "safety_status": safety_mode,
            "runtime_state": runtime_state,
            "robot_status_bits": (ROBOT_STATUS_POWER_ON if powered else 0)
            | (ROBOT_STATUS_PROGRAM_RUNNING if playing else 0),
            # an ended script no longer answers its register handshake
            f"output_int_register_{self.reg_offset}": self.script_state if playing else 0,
            f"output_int_register_{self.reg_offset + 1}": 1,  # the script's "is steady": the arm never moves
            f"output_int_register_{self.reg_offset + 2}": self.async_operation_id << 24,
            "safety_status_bits": safety_bits,
            "speed_scaling": 1.0,
            "target_speed_fraction": 1.0,
            "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0,
            "actual_joint_voltage": (48.0,) * 6,
            "joint_temperatures": (30.0,) * 6,
            "actual_tool_accelerometer": (0.0, 0.0, 9.81),
            "actual_execution_time": 0.1,
        }
        out: list[Any] = []
        for name in names:
            if name in special:
                out.append(special[name])
            elif name in self.inputs:
                out.append(self.inputs[name])
            else:
                out.append(_zero(rtde_type(name) or "DOUBLE"))
        return out


def _count(rtde_t: str) -> int:
    """How many scalars a value of this type has (6 for VECTOR6D)."""
    fmt = TYPE_FORMATS[rtde_t]
    return int(fmt[:-1]) if len(fmt) > 1 else 1


def _zero(rtde_t: str) -> Any:
    fmt = TYPE_FORMATS[rtde_t]
    n = _count(rtde_t)
    value: Any = False if fmt == "?" else (0.0 if fmt[-1] == "d" else 0)
    return (value,) * n if n > 1 else value


class _Session:
    def __init__(self, controller: _Controller, conn: socket.socket) -> None:
        self.controller = controller
        self.conn = conn
        self.send_lock = threading.Lock()
        self.closed = threading.Event()
        self.close_lock = threading.Lock()
        self.streaming = threading.Event()
        self.protocol_version = 0
        self.outputs: _Recipe | None = None
        self.inputs: dict[int, _Recipe] = {}
        self.next_output_id = 1
        self.next_input_id = 1  # ur_rtde numbers its input recipes 1, 2, ... on its own
        self.reader = threading.Thread(target=self._read, daemon=True, name="rtde-sim-read")
        self.streamer = threading.Thread(target=self._stream, daemon=True, name="rtde-sim-stream")

    def start(self) -> None:
        with self.controller.shared.clients.get_lock():
            self.controller.shared.clients.value += 1
        self.reader.start()
        self.streamer.start()

    def close(self) -> None:
        with self.close_lock:
            if self.closed.is_set():
                return
            self.closed.set()
        with contextlib.suppress(OSError):
            self.conn.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.conn.close()
        with self.controller.shared.clients.get_lock():
            self.controller.shared.clients.value -= 1
        self.controller.forget(self)

    def _alive(self) -> bool:
        return not self.closed.is_set() and not self.controller.shared.stop.is_set()

    def _send(self, data: bytes) -> None:
        with self.send_lock:
            self.conn.sendall(data)

    # -- requests ----------------------------------------------------------------------------

    def _read(self) -> None:
        try:
            while self._alive():
                size, msg_type = _HEADER.unpack(_recv_exact(self.conn, _HEADER.size, self._alive))
                if size < _HEADER.size:
                    raise ConnectionError(f"bad package size {size}")
                payload = _recv_exact(self.conn, size - _HEADER.size, self._alive)
                self._handle(msg_type, payload)
        except (OSError, ConnectionError, struct.error):
            pass
        finally:
            self.close()

    def _handle(self, msg_type: int, payload: bytes) -> None:
        if _TRACE and msg_type != RTDE_DATA_PACKAGE:
            print(f"sim RTDE {self.controller.listener_name} <- {chr(msg_type)} {payload[:300]!r}", file=sys.stderr)
        if msg_type == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            accepted = version == 2
            if accepted:
                self.protocol_version = version
            self._send(_pack(msg_type, bytes([int(accepted)])))
        elif msg_type == RTDE_GET_URCONTROL_VERSION:
            self._send(_pack(msg_type, struct.pack(">IIII", *self.controller.version)))
        elif msg_type == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            (frequency_hz,) = struct.unpack(">d", payload[:8])
            names = _names(payload[8:])
            types = [rtde_type(n) or "NOT_FOUND" for n in names]
            shared_recipe = ",".join(names).encode()[: _RECIPE_BUFFER - 1]
            self.controller.shared.recipe.value = shared_recipe
            ok = all(t != "NOT_FOUND" for t in types) and bool(names)
            recipe_id = self.next_output_id if ok else 0
            if ok:
                self.next_output_id += 1
                rate = min(max(frequency_hz, 1.0), self.controller.frequency_hz)
                self.outputs = _Recipe(recipe_id, names, types, rate)
            self._send(_pack(msg_type, bytes([recipe_id]) + ",".join(types).encode()))
        elif msg_type == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = _names(payload)
            types = [rtde_input_type(n) or "NOT_FOUND" for n in names]
            ok = all(t != "NOT_FOUND" for t in types) and bool(names)
            recipe_id = self.next_input_id if ok else 0
            if ok:
                self.next_input_id += 1
                self.inputs[recipe_id] = _Recipe(recipe_id, names, types, 0.0)
                if names[0] == "input_int_register_24":  # ur_rtde's upper register range
                    self.controller.reg_offset = 24
            self._send(_pack(msg_type, bytes([recipe_id]) + ",".join(types).encode()))
        elif msg_type == RTDE_CONTROL_PACKAGE_START:
            ok = self.outputs is not None or bool(self.inputs)
            if ok:
                self.streaming.set()
            self._send(_pack(msg_type, bytes([int(ok)])))
        elif msg_type == RTDE_CONTROL_PACKAGE_PAUSE:
            self.streaming.clear()
            self._send(_pack(msg_type, b"\x01"))
        elif msg_type == RTDE_DATA_PACKAGE:
            recipe = self.inputs.get(payload[0]) if payload else None
            if recipe is not None and len(payload) == recipe.struct.size:
                flat = list(recipe.struct.unpack(payload)[1:])
                for name, t in zip(recipe.names, recipe.types, strict=True):
                    n = _count(t)
                    self.controller.inputs[name] = tuple(flat[:n]) if n > 1 else flat[0]
                    flat = flat[n:]
                self.controller.inputs_changed()
        else:
            self._send(_text_message(f"unknown package type {msg_type}", level=2))

    # -- data packages -----------------------------------------------------------------------

    def _stream(self) -> None:
        ctl = self.controller
        try:
            last_tick = -1
            while self._alive():
                if not self.streaming.wait(_POLL_S):
                    continue
                recipe = self.outputs
                if recipe is None:
                    time.sleep(_POLL_S)
                    continue
                every = max(1, round(ctl.frequency_hz / recipe.frequency_hz))
                tick = ctl.tick()
                target = last_tick + every
                if last_tick < 0 or tick - target > _MAX_CATCH_UP_TICKS:
                    # first package, or so late that the backlog is dropped: resume on the grid now
                    target = tick + (-tick) % every
                delay = ctl.t0 + target * ctl.period_s - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                if not (self._alive() and self.streaming.is_set()):
                    continue
                last_tick = target
                timestamp_s = target * ctl.period_s
                flat: list[Any] = [recipe.recipe_id]
                for v in ctl.values(recipe.names, timestamp_s):
                    if isinstance(v, tuple):
                        flat.extend(v)
                    else:
                        flat.append(v)
                self._send(_pack(RTDE_DATA_PACKAGE, recipe.struct.pack(*flat)))
                with ctl.shared.packages_sent.get_lock():
                    ctl.shared.packages_sent.value += 1
        except OSError:
            pass
        except Exception:  # a pose_fn that raised, or a value that does not fit its type
            traceback.print_exc()
        finally:
            self.close()


class _LineSession:
    """A TCP session served by one reader thread; closed by the peer, a drop or the controller."""

    name = "session"

    def __init__(self, controller: _Controller, conn: socket.socket) -> None:
        self.controller = controller
        self.conn = conn
        self.closed = threading.Event()
        self.close_lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, daemon=True, name=f"rtde-sim-{self.name}")

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        with self.close_lock:
            if self.closed.is_set():
                return
            self.closed.set()
        with contextlib.suppress(OSError):
            self.conn.shutdown(socket.SHUT_RDWR)
        with contextlib.suppress(OSError):
            self.conn.close()
        self.controller.forget(self)

    def _alive(self) -> bool:
        return not self.closed.is_set() and not self.controller.shared.stop.is_set()

    def _run(self) -> None:
        try:
            self._serve()
        except (OSError, ConnectionError):
            pass
        finally:
            self.close()

    def _serve(self) -> None:
        raise NotImplementedError


class _DashboardSession(_LineSession):
    """The dashboard server (29999): one command a line, one reply a line."""

    name = "dashboard"

    def _serve(self) -> None:
        self.conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        while self._alive():
            try:
                chunk = self.conn.recv(4096)
            except TimeoutError:
                continue
            if not chunk:
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                command = line.decode(errors="replace").strip()
                if _TRACE:
                    print(f"sim dashboard {self.controller.listener_name} <- {command!r}", file=sys.stderr)
                reply = self._reply(command)
                self.conn.sendall(reply.encode() + b"\n")
                if command == "quit":
                    return

    def _reply(self, command: str) -> str:
        ctl = self.controller
        shared = ctl.shared
        running = shared.playing
        major, minor, bugfix, build = ctl.version
        safety = SafetyMode(shared.safety_mode.value).name
        if safety == "UNDEFINED_SAFETY_MODE":
            safety = "UNDEFINED"
        remote = bool(shared.remote_control.value)
        if not remote and command not in _LOCAL_MODE_ALLOWED:
            return _LOCAL_MODE_REPLY
        if command == "stop":
            ctl.program_stopped()
            return "Stopped"
        if command == "unlock protective stop":
            if shared.safety_mode.value != SAFETY_MODE_PROTECTIVE_STOP:
                return "Cannot unlock protective stop, robot is not in protective stop"
            if time.monotonic() - shared.stopped_at.value < shared.unlock_delay_s.value:
                return ("Cannot unlock protective stop until 5s after occurrence. Always inspect cause of protective "
                        "stop before unlocking")
            shared.clear_safety()
            return "Protective stop releasing"
        if command == "restart safety":
            if shared.safety_mode.value in (SafetyMode.VIOLATION, SafetyMode.FAULT):
                shared.clear_safety()
                shared.robot_mode.value = ROBOT_MODE_POWER_OFF
            return "Restarting safety"
        if command == "power on":
            if shared.safety_mode.value == SAFETY_MODE_NORMAL and shared.robot_mode.value == ROBOT_MODE_POWER_OFF:
                shared.robot_mode.value = ROBOT_MODE_IDLE
            return "Powering on"
        if command == "brake release":
            if shared.safety_mode.value == SAFETY_MODE_NORMAL and shared.robot_mode.value == ROBOT_MODE_IDLE:
                shared.robot_mode.value = ROBOT_MODE_RUNNING
            return "Brake releasing"
        if command == "power off":
            shared.trip("powered_off")
            return "Powering off"
        fixed = {
            "PolyscopeVersion": f"URSoftware {major}.{minor}.{bugfix}.{build} (Jan 01 2024)",
            "version": f"Version: {major}.{minor}.{bugfix}.{build}",
            "get serial number": "20235500001",
            "get robot model": "UR5",
            "is in remote control": str(remote).lower(),
            "robotmode": f"Robotmode: {RobotMode(shared.robot_mode.value).name}",
            "safetymode": f"Safetymode: {safety}",
            "safetystatus": f"Safetystatus: {safety}",
            "programState": "PLAYING rtde_control" if running else "STOPPED <unnamed>",
            "running": f"Program running: {str(running).lower()}",
            "get loaded program": "Loaded program: <unnamed>",
            "isProgramSaved": "true <unnamed>",
            "play": "Starting program",
            "pause": "Pausing program",
            "close popup": "closing popup",
            "close safety popup": "closing safety popup",
            "quit": "Disconnected",
        }
        return fixed.get(command, f"could not understand: '{command}'")


class _ScriptSession(_LineSession):
    """A script port (30001-30003): a program is whatever arrived before the sender paused."""

    name = "script"

    def _serve(self) -> None:
        buf = b""
        self.conn.settimeout(_SCRIPT_IDLE_S)
        while self._alive():
            try:
                chunk = self.conn.recv(65536)
            except TimeoutError:
                chunk = None
            if chunk:
                buf += chunk
                continue
            if buf:
                if _TRACE:
                    print(f"sim script {self.controller.listener_name} <- {len(buf)} bytes", file=sys.stderr)
                self.controller.script_uploaded(buf.decode(errors="replace"))
                buf = b""
            if chunk == b"":
                return


def _names(raw: bytes) -> list[str]:
    """The recipe's variable names; ur_rtde ends its list with a comma, i.e. an empty last name."""
    names = raw.decode(errors="replace").split(",")
    while names and names[-1] == "":
        names.pop()
    return names


def _close_inherited_sockets(keep: set[int]) -> None:
    """Close TCP sockets the fork copied from the parent (other controllers, ur_rtde's own links).

    Otherwise this process would keep another controller's port listening after it stopped, and
    hold client connections half-open after the client closed them.
    """
    try:
        fds = [int(fd) for fd in os.listdir("/proc/self/fd")]
    except OSError:
        return
    for fd in fds:
        if fd in keep or fd < 3:
            continue
        try:
            s = socket.socket(fileno=fd)
        except OSError:
            continue  # not a socket
        try:
            if s.family in (socket.AF_INET, socket.AF_INET6) and s.type == socket.SOCK_STREAM:
                s.close()
            else:
                s.detach()
        except OSError:
            with contextlib.suppress(OSError):
                s.detach()


def _child_main(
    listeners: dict[int, socket.socket], shared: _Shared, pose_fn: PoseFn, frequency_hz: float,
    t0: float, version: tuple[int, int, int, int],
) -> None:
    _close_inherited_sockets({listener.fileno() for listener in listeners.values()})
    _Controller(listeners, shared, pose_fn, frequency_hz, t0, version).run()


# ---------------------------------------------------------------------------------------------
# The parent's handle
# ---------------------------------------------------------------------------------------------


class SimRTDEController:
    """A UR e-Series controller's RTDE server on `(host, 30004)`, with fault hooks.

    Timestamps count from this object's creation (like a controller's uptime) on a grid of
    `1 / frequency_hz`, and carry on across `stop()`/`start()` and dropped connections, so that
    `pose_fn(t)` describes one continuous path.

    With `control_ports` (the default) it also serves the dashboard (29999) and the script ports
    (30001-30003) and emulates the handshake of ur_rtde's control script, far enough for
    `rtde_control.RTDEControlInterface` to connect, upload its script and have commands
    acknowledged. Commands do not move the arm: the pose always comes from `pose_fn`.
    `program_running` is the state at power-up (a program playing, as the receive interface's
    `runtime_state` expects); ur_rtde's control interface stops it and uploads its own.
    """

    def __init__(
        self,
        host: str = "127.0.0.2",
        pose_fn: PoseFn | None = None,
        frequency_hz: float = 500.0,
        *,
        controller_version: tuple[int, int, int, int] = (5, 15, 0, 0),
        control_ports: bool = True,
        program_running: bool = True,
        remote_control: bool = True,
        unlock_delay_s: float = PROTECTIVE_STOP_UNLOCK_DELAY_S,
    ) -> None:
        if not (0.0 < frequency_hz <= 500.0):
            raise ValueError(f"frequency_hz = {frequency_hz}: allowed range is (0, 500] Hz")
        self.host = host
        self.port = RTDE_PORT
        self.frequency_hz = float(frequency_hz)
        self.controller_version = controller_version
        self._pose_fn: PoseFn = pose_fn or (lambda _t: DEFAULT_POSE)
        self._ctx = multiprocessing.get_context("fork")
        self._shared = _Shared(self._ctx)
        self._shared.runtime_state.value = RUNTIME_STATE_PLAYING if program_running else RUNTIME_STATE_STOPPED
        self._shared.remote_control.value = int(remote_control)
        self._shared.unlock_delay_s.value = float(unlock_delay_s)
        self.ports: tuple[int, ...] = (RTDE_PORT, DASHBOARD_PORT, *SCRIPT_PORTS) if control_ports else (RTDE_PORT,)
        # Start a little after zero: a zero timestamp reads as "no package yet" to clients.
        self._t0 = time.monotonic() - 1.0
        self._process: Any = None

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self._process is not None and self._process.is_alive()

    def start(self, timeout_s: float = 5.0) -> None:
        """Listen on (host, 30004) and the control ports; returns once they accept. No-op if running."""
        if self.running:
            return
        self._reap()
        listeners: dict[int, socket.socket] = {}
        try:
            for port in self.ports:
                listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                listeners[port] = listener
                listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                listener.bind((self.host, port))
                listener.listen(8)
            self._shared.stop.clear()
            self._shared.ready.clear()
            self._shared.clients.value = 0
            process = self._ctx.Process(
                target=_child_main,
                args=(listeners, self._shared, self._pose_fn, self.frequency_hz, self._t0, self.controller_version),
                name=f"sim-rtde-{self.host}",
                daemon=True,
            )
            process.start()
        finally:
            for listener in listeners.values():
                listener.close()  # the child has its own copies
        self._process = process
        if not self._shared.ready.wait(timeout_s):
            self.stop()
            raise RuntimeError(f"sim RTDE controller at {self.host}:{self.port} did not start in {timeout_s} s")

    def stop(self) -> None:
        """Close every connection and the port, like a controller powering off. Idempotent."""
        if self._process is None:
            return
        self._shared.stop.set()
        self._reap()

    def _reap(self) -> None:
        process, self._process = self._process, None
        if process is None:
            return
        process.join(_STOP_TIMEOUT_S)
        if process.is_alive():
            process.terminate()
            process.join(_STOP_TIMEOUT_S)
        if process.is_alive():
            process.kill()
            process.join(_STOP_TIMEOUT_S)
        self._shared.clients.value = 0

    def __enter__(self) -> SimRTDEController:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- faults ------------------------------------------------------------------------------

    def drop_connections(self, timeout_s: float = 2.0) -> None:
        """Close every client connection (the port stays open), as a controller reboot would.

        Returns once the controller has closed them. For a controller that stays away for a
        while, use `stop()` and later `start()`.
        """
        with self._shared.drop_generation.get_lock():
            self._shared.drop_generation.value += 1
            generation = self._shared.drop_generation.value
        deadline = time.monotonic() + timeout_s
        while self.running and self._shared.drop_done.value < generation and time.monotonic() < deadline:
            time.sleep(_POLL_S / 2)

    def trip(self, stop: str) -> None:
        """Put the controller in one of `STOPS`, as a real one reports it: the safety mode and status
        bits, the robot mode (an e-stop cuts the arm's power) and the program (the control script ends:
        PAUSED, and nothing but a new upload plays again). The arm holds its pose."""
        if stop not in STOPS:
            raise ValueError(f"stop = {stop!r}: allowed: {', '.join(STOPS)}")
        self._shared.trip(stop)

    def release_protective_stop(self) -> None:
        """What 'Enable robot' on the pendant does (no 5 s wait): safety NORMAL; the script stays ended."""
        if self._shared.safety_mode.value == SAFETY_MODE_PROTECTIVE_STOP:
            self._shared.clear_safety()

    def release_safeguard(self) -> None:
        """The safeguard input closes and is reset: a safeguard stop holds the program, which resumes."""
        if self._shared.safety_mode.value in (SafetyMode.SAFEGUARD_STOP, SafetyMode.AUTOMATIC_MODE_SAFEGUARD_STOP):
            self._shared.clear_safety(resume=True)

    def release_emergency_stop(self) -> None:
        """The e-stop button is released: safety NORMAL, but the arm stays powered off and the script ended."""
        if self._shared.safety_mode.value in (SafetyMode.ROBOT_EMERGENCY_STOP, SafetyMode.SYSTEM_EMERGENCY_STOP):
            self._shared.clear_safety()
            self._shared.runtime_state.value = RUNTIME_STATE_STOPPED

    def set_remote_control(self, remote: bool) -> None:
        """The pendant's Local/Remote switch; in Local mode the dashboard refuses commands and no program
        sent to the script ports starts (PolyScope >= 5.6)."""
        self._shared.remote_control.value = int(bool(remote))

    def set_protective_stop(self, stopped: bool) -> None:
        """A protective stop (True), or its release from the pendant (False)."""
        if stopped:
            self.trip("protective_stop")
        else:
            self.release_protective_stop()

    def set_emergency_stop(self, stopped: bool) -> None:
        """The pendant's e-stop pressed (True) or released (False; the arm then stays powered off)."""
        if stopped:
            self.trip("emergency_stop_robot")
        else:
            self.release_emergency_stop()

    @property
    def robot_mode(self) -> int:
        return int(self._shared.robot_mode.value)

    @property
    def safety_mode(self) -> int:
        return int(self._shared.safety_mode.value)

    @property
    def runtime_state(self) -> int:
        return int(self._shared.runtime_state.value)

    # -- what happened -----------------------------------------------------------------------

    @property
    def connections(self) -> int:
        """RTDE connections accepted so far (over every start)."""
        return int(self._shared.connections.value)

    @property
    def clients(self) -> int:
        """RTDE connections open now."""
        return int(self._shared.clients.value)

    @property
    def packages_sent(self) -> int:
        """Data packages sent so far, to all clients."""
        return int(self._shared.packages_sent.value)

    @property
    def program_running(self) -> bool:
        """Whether a program (ur_rtde's control script, once uploaded) is running."""
        return bool(self._shared.playing)

    @property
    def scripts_received(self) -> int:
        """Programs received on the script ports so far."""
        return int(self._shared.scripts_received.value)

    @property
    def requested_variables(self) -> list[str]:
        """The variable names of the last output recipe a client asked for (as parsed)."""
        raw = bytes(self._shared.recipe.value).decode(errors="replace")
        return [n for n in raw.split(",") if n] if raw else []

    def timestamp_s(self) -> float:
        """The controller timestamp now (seconds since this controller's creation)."""
        period = 1.0 / self.frequency_hz
        return int((time.monotonic() - self._t0) / period) * period
