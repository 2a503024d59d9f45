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
ROBOT_MODE_RUNNING: Final = 7
SAFETY_MODE_NORMAL: Final = 1
SAFETY_MODE_PROTECTIVE_STOP: Final = 3
SAFETY_MODE_ROBOT_EMERGENCY_STOP: Final = 7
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
        self.protective_stop = ctx.Value("b", 0, lock=False)
        self.emergency_stop = ctx.Value("b", 0, lock=False)
        self.drop_generation = ctx.Value("i", 0)
        self.drop_done = ctx.Value("i", 0)  # the last generation whose connections the child closed
        self.connections = ctx.Value("i", 0)
        self.clients = ctx.Value("i", 0)
        self.packages_sent = ctx.Value("q", 0)
        self.recipe = ctx.Array("c", _RECIPE_BUFFER)
        self.program_running = ctx.Value("b", 1, lock=False)
        self.scripts_received = ctx.Value("i", 0)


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
        self.script_state = SCRIPT_READY if shared.program_running.value else 0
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
        with self.script_lock:
            self.shared.program_running.value = 1
            self.script_state = SCRIPT_READY if self._command() == 0 else SCRIPT_DONE_WITH_CMD

    def program_stopped(self) -> None:
        with self.script_lock:
            self.shared.program_running.value = 0
            self.script_state = 0

    def inputs_changed(self) -> None:
        """The script's loop: take a command when ready, signal done, get ready again on NO_CMD."""
        with self.script_lock:
            if not self.shared.program_running.value:
                return
            command = self._command()
            if command == SCRIPT_NO_CMD:
                self.script_state = SCRIPT_READY
            elif self.script_state == SCRIPT_READY:
                if command == SCRIPT_CMD_STOP_SCRIPT:
                    self.shared.program_running.value = 0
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
        protective = bool(self.shared.protective_stop.value)
        emergency = bool(self.shared.emergency_stop.value)
        stopped = protective or emergency
        if stopped:
            if self.frozen_pose is None:
                self.frozen_pose = tuple(float(v) for v in self.pose_fn(timestamp_s))
            pose = self.frozen_pose
        else:
            self.frozen_pose = None
            pose = tuple(float(v) for v in self.pose_fn(timestamp_s))
        if emergency:
            safety_mode = SAFETY_MODE_ROBOT_EMERGENCY_STOP
            safety_bits = SAFETY_STATUS_ROBOT_EMERGENCY_STOPPED | SAFETY_STATUS_EMERGENCY_STOPPED
        elif protective:
            safety_mode, safety_bits = SAFETY_MODE_PROTECTIVE_STOP, SAFETY_STATUS_PROTECTIVE_STOPPED
        else:
            safety_mode, safety_bits = SAFETY_MODE_NORMAL, SAFETY_STATUS_NORMAL_MODE
        running = bool(self.shared.program_running.value)
        playing = running and not stopped
        if stopped and running:
            runtime_state = RUNTIME_STATE_PAUSED
        else:
            runtime_state = RUNTIME_STATE_PLAYING if running else RUNTIME_STATE_STOPPED
        special: dict[str, Any] = {
            "timestamp": timestamp_s,
            "actual_TCP_pose": pose,
            "target_TCP_pose": pose,
            "actual_q": _DEFAULT_JOINTS,
            "target_q": _DEFAULT_JOINTS,
            "robot_mode": ROBOT_MODE_RUNNING,
            "joint_mode": (JOINT_MODE_RUNNING,) * 6,
            "safety_mode": safety_mode,
            "safety_status": safety_mode,
            "runtime_state": runtime_state,
            "robot_status_bits": ROBOT_STATUS_POWER_ON | (ROBOT_STATUS_PROGRAM_RUNNING if playing else 0),
            f"output_int_register_{self.reg_offset}": self.script_state,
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
        running = bool(shared.program_running.value)
        major, minor, bugfix, build = ctl.version
        if shared.emergency_stop.value:
            safety = "ROBOT_EMERGENCY_STOP"
        elif shared.protective_stop.value:
            safety = "PROTECTIVE_STOP"
        else:
            safety = "NORMAL"
        if command == "stop":
            ctl.program_stopped()
            return "Stopped"
        if command == "unlock protective stop":
            shared.protective_stop.value = 0
            return "Protective stop releasing"
        fixed = {
            "PolyscopeVersion": f"URSoftware {major}.{minor}.{bugfix}.{build} (Jan 01 2024)",
            "version": f"Version: {major}.{minor}.{bugfix}.{build}",
            "get serial number": "20235500001",
            "get robot model": "UR5",
            "is in remote control": "true",
            "robotmode": "Robotmode: RUNNING",
            "safetymode": f"Safetymode: {safety}",
            "safetystatus": f"Safetystatus: {safety}",
            "programState": "PLAYING rtde_control" if running else "STOPPED <unnamed>",
            "running": f"Program running: {str(running).lower()}",
            "get loaded program": "Loaded program: <unnamed>",
            "isProgramSaved": "true <unnamed>",
            "play": "Starting program",
            "pause": "Pausing program",
            "power on": "Powering on",
            "power off": "Powering off",
            "brake release": "Brake releasing",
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
        self._shared.program_running.value = int(program_running)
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

    def set_protective_stop(self, stopped: bool) -> None:
        """Safety mode PROTECTIVE_STOP and status bit 2; the program pauses and the arm holds its pose."""
        self._shared.protective_stop.value = int(bool(stopped))

    def set_emergency_stop(self, stopped: bool) -> None:
        """Safety mode ROBOT_EMERGENCY_STOP and status bits 6 and 7."""
        self._shared.emergency_stop.value = int(bool(stopped))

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
        return bool(self._shared.program_running.value)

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
