"""ur_rtde's own interfaces, and our UR5e driver on top of them, against the simulated controller.

ur_rtde always uses port 30004, so each test takes its own loopback address (127.0.0.50 + N).
ur_rtde's disconnect() sleeps 0.5 s, and its destructor disconnects again: most of this file's
time is spent there.
"""

from __future__ import annotations

import itertools
import math
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

rtde_receive = pytest.importorskip("rtde_receive")

from drivers.clock import WallClock  # noqa: E402
from drivers.interfaces import PoseSample, RobotFault, TcpPose  # noqa: E402
from drivers.robot import ur5e  # noqa: E402
from drivers.robot.ur5e import UR5eRobot  # noqa: E402
from sim_backends.rtde_controller import (  # noqa: E402
    RUNTIME_STATE_PAUSED,
    RUNTIME_STATE_PLAYING,
    SAFETY_MODE_NORMAL,
    SAFETY_MODE_PROTECTIVE_STOP,
    SimRTDEController,
)

PERIOD_S = 0.002
WAIT_S = 2.0


def sweep(t: float) -> tuple[float, float, float, float, float, float]:
    """A slow lateral sine, a different pose at every controller tick."""
    return (0.4 + 0.02 * math.sin(2 * math.pi * 0.5 * t), -0.1 + 0.001 * t, 0.3, 0.0, math.pi, 0.0)


def wait_for(cond: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.002)
    return cond()


def check_stream(stamps: list[float], min_coverage: float = 0.3) -> None:
    """Controller stamps, in order: on the 2 ms grid, with consecutive packages among them.

    How many packages a Python poller catches depends on the host's load (CI runners are small
    and shared), so only a loose share of them is required; the grid itself must be exact.
    """
    assert len(stamps) > 10
    steps = [b - a for a, b in itertools.pairwise(stamps)]
    ticks = [step / PERIOD_S for step in steps]
    for tick in ticks:
        assert tick >= 1 - 1e-6 and tick == pytest.approx(round(tick), abs=1e-6)
    assert min(steps) == pytest.approx(PERIOD_S, abs=1e-9)
    span_ticks = round((stamps[-1] - stamps[0]) / PERIOD_S)
    assert len(stamps) >= min_coverage * (span_ticks + 1)


def read_consistent(rx: Any) -> tuple[float, list[float]]:
    """A timestamp and the pose of the same package (the receive thread may swap between getters)."""
    for _ in range(100):
        before = rx.getTimestamp()
        pose = rx.getActualTCPPose()
        if rx.getTimestamp() == before:
            return before, list(pose)
    raise AssertionError("no consistent (timestamp, pose) read in 100 tries")


def collect(rx: Any, duration_s: float) -> dict[float, list[float]]:
    samples: dict[float, list[float]] = {}
    end = time.monotonic() + duration_s
    while time.monotonic() < end:
        ts, pose = read_consistent(rx)
        samples[ts] = pose
        time.sleep(0.0003)
    return samples


@pytest.fixture
def controller(sim_controllers: Callable[..., SimRTDEController]) -> Callable[..., SimRTDEController]:
    """Started controllers on addresses of their own (127.0.0.50+n), always stopped."""
    return lambda n, **kwargs: sim_controllers(f"127.0.0.{50 + n}", **kwargs)


@pytest.fixture
def receivers() -> Iterator[list[Any]]:
    """RTDEReceiveInterfaces to close at the end.

    Dropping the last reference runs ur_rtde's destructor, which disconnects; calling disconnect()
    first would cost a second 0.5 s sleep inside ur_rtde.
    """
    made: list[Any] = []
    yield made
    made.clear()


def test_receive_interface_streams_poses_at_500_hz(controller: Any, receivers: list[Any]) -> None:
    ctl = controller(0, pose_fn=sweep, control_ports=False)  # the receive interface needs RTDE alone
    rx = rtde_receive.RTDEReceiveInterface(ctl.host, 500.0)
    receivers.append(rx)
    assert rx.isConnected()
    requested = ctl.requested_variables
    for name in ("timestamp", "actual_TCP_pose", "robot_mode", "safety_mode", "runtime_state",
                 "safety_status_bits", "robot_status_bits", "joint_mode", "actual_digital_input_bits"):
        assert name in requested
    assert wait_for(lambda: rx.getTimestamp() > 0)

    sent_before, stamp_before, wall_before = ctl.packages_sent, rx.getTimestamp(), time.monotonic()
    samples = collect(rx, 0.4)
    wall_s = time.monotonic() - wall_before
    # the controller keeps 500 Hz on its own clock, and that clock keeps up with the wall
    assert (ctl.packages_sent - sent_before) / wall_s == pytest.approx(500.0, rel=0.2)
    assert (rx.getTimestamp() - stamp_before) / wall_s == pytest.approx(1.0, rel=0.2)

    check_stream(sorted(samples))
    for ts, pose in samples.items():
        assert pose == pytest.approx(sweep(ts), abs=1e-12)

    assert rx.getRobotMode() == 7
    assert rx.getSafetyMode() == SAFETY_MODE_NORMAL
    assert rx.getRuntimeState() == RUNTIME_STATE_PLAYING
    assert not rx.isProtectiveStopped() and not rx.isEmergencyStopped()

    # a protective stop: seen through the safety status bits, the arm holds where it was caught
    ctl.set_protective_stop(True)
    assert wait_for(rx.isProtectiveStopped)
    assert rx.getSafetyMode() == SAFETY_MODE_PROTECTIVE_STOP
    assert rx.getRuntimeState() == RUNTIME_STATE_PAUSED
    held = read_consistent(rx)[1]
    time.sleep(0.05)
    assert read_consistent(rx)[1] == held

    ctl.set_protective_stop(False)
    assert wait_for(lambda: not rx.isProtectiveStopped())
    ts, pose = read_consistent(rx)
    assert pose == pytest.approx(sweep(ts), abs=1e-12)

    ctl.set_emergency_stop(True)
    assert wait_for(rx.isEmergencyStopped)
    ctl.set_emergency_stop(False)
    assert wait_for(lambda: not rx.isEmergencyStopped())


def test_receive_interface_reconnects_after_the_controller_drops_it(controller: Any, receivers: list[Any]) -> None:
    ctl = controller(1, pose_fn=sweep, control_ports=False)
    rx = rtde_receive.RTDEReceiveInterface(ctl.host, 500.0)
    receivers.append(rx)
    assert wait_for(lambda: rx.getTimestamp() > 0)

    # a short hiccup: the link drops, the port stays open
    ctl.drop_connections()
    assert wait_for(lambda: not rx.isConnected())
    stale = rx.getTimestamp()
    time.sleep(0.02)
    assert rx.getTimestamp() == stale  # ur_rtde keeps the last package and does not reconnect by itself
    assert rx.reconnect()
    assert wait_for(lambda: rx.getTimestamp() > stale + 0.01)
    assert ctl.connections == 2

    # a reboot: the port is closed for a while, and reconnect() fails until it is back
    ctl.stop()
    ctl.stop()  # idempotent
    assert wait_for(lambda: not rx.isConnected())
    with pytest.raises(RuntimeError, match="Could not connect"):
        rx.reconnect()
    ctl.start()
    ctl.start()  # idempotent
    stale = rx.getTimestamp()
    assert rx.reconnect()
    assert wait_for(lambda: rx.getTimestamp() > stale)
    ts, pose = read_consistent(rx)
    assert pose == pytest.approx(sweep(ts), abs=1e-12)
    assert ctl.connections == 3


class IdleControl:
    """The control half, faked: these tests are about the pose stream (RTDEControlInterface needs
    the dashboard and script ports the sim does not serve)."""

    def moveL(self, pose: list[float], speed: float, acceleration: float, asynchronous: bool, /) -> bool:
        return True

    def movePath(self, path: Any, asynchronous: bool, /) -> bool:
        return True

    def stopL(self, deceleration: float, /) -> None:
        pass

    def setTcp(self, tcp_offset: list[float], /) -> bool:
        return True

    def getAsyncOperationProgress(self) -> int:
        return -1

    def isSteady(self) -> bool:
        return True

    def isProgramRunning(self) -> bool:
        return True

    def isConnected(self) -> bool:
        return True

    def disconnect(self) -> None:
        pass


def real_receive(host: str, frequency_hz: float) -> Any:
    return rtde_receive.RTDEReceiveInterface(host, frequency_hz)


@pytest.fixture
def robot() -> Iterator[Callable[[str], UR5eRobot]]:
    made: list[UR5eRobot] = []

    def make(host: str) -> UR5eRobot:
        r = UR5eRobot(host, WallClock(), 500.0, control_factory=lambda _h: IdleControl(),
                      receive_factory=real_receive)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def test_ur5e_driver_streams_pose_samples_through_ur_rtde(controller: Any, robot: Any) -> None:
    ctl = controller(2, pose_fn=sweep, control_ports=False)
    ur = robot(ctl.host)
    ur.connect()
    state = ur.state()
    assert state.connected and not state.protective_stop and not state.emergency_stop
    ctl.set_protective_stop(True)
    assert wait_for(lambda: ur.state().protective_stop)
    ctl.set_protective_stop(False)
    assert wait_for(lambda: not ur.state().protective_stop)

    missed_before = ur.samples_missed
    ur.drain_poses()
    time.sleep(0.3)
    host_now_ns = WallClock().now_ns()
    samples = ur.drain_poses()
    missed = ur.samples_missed - missed_before

    stamps = [s.controller_time_s for s in samples]
    check_stream(stamps)
    # every gap in the stream is counted as missed
    assert missed >= round((stamps[-1] - stamps[0]) / PERIOD_S) - (len(stamps) - 1)
    for s in samples:
        assert tuple(s.pose) == pytest.approx(sweep(s.controller_time_s), abs=1e-12)
        # moved onto the host clock by the offset estimated at connect
        assert s.t_ns == round(s.controller_time_s * 1e9) + ur.clock_offset_ns
    lag_s = (host_now_ns - samples[-1].t_ns) / 1e9
    assert -0.01 < lag_s < 0.1


def check_fresh_samples(ur: UR5eRobot, after_s: float, duration_s: float = 0.3) -> list[PoseSample]:
    """The stream is live again: new samples after `after_s`, on the grid, on the host clock.

    Coverage is the business of the streaming test above (and suffers first when the host is
    loaded); here it is enough that packages keep coming, in order.
    """
    ur.drain_poses()
    time.sleep(duration_s)
    samples = ur.drain_poses()
    stamps = [s.controller_time_s for s in samples]
    assert len(stamps) > 5
    assert stamps[0] > after_s
    for a, b in itertools.pairwise(stamps):
        tick = (b - a) / PERIOD_S
        assert tick >= 1 - 1e-6 and tick == pytest.approx(round(tick), abs=1e-6)
    assert all(a.t_ns < b.t_ns for a, b in itertools.pairwise(samples))
    for s in samples:
        assert tuple(s.pose) == pytest.approx(sweep(s.controller_time_s), abs=1e-12)  # no empty packages
        assert s.t_ns == round(s.controller_time_s * 1e9) + ur.clock_offset_ns
    return samples


def test_ur5e_driver_reconnects_after_the_controller_drops_it(controller: Any, robot: Any) -> None:
    """The controller drops the link: the driver reconnects its receive interface by itself and
    the stream resumes. A controller that is away for a while (stopped) is probed with a backoff
    while the rest of the process keeps answering; the stream resumes once it is back."""
    ctl = controller(3, pose_fn=sweep, control_ports=False)
    ur = robot(ctl.host)
    ur.connect()
    assert wait_for(lambda: len(ur.drain_poses()) > 0)
    assert (ur.link_losses, ur.reconnects) == (0, 0)

    # a short hiccup: the link drops, the port stays open
    last_s = ctl.timestamp_s()
    ctl.drop_connections()
    assert wait_for(lambda: ur.reconnects == 1, timeout_s=5.0)
    assert wait_for(lambda: ur.state().connected)
    check_fresh_samples(ur, last_s)
    assert (ur.link_losses, ur.reconnects) == (1, 1)  # (ctl.connections also counts the port probes)

    # away for a while: the port is closed, every probe is refused
    ctl.stop()
    assert wait_for(lambda: ur.link_losses == 2)
    assert wait_for(lambda: not ur.state().connected)
    ur.drain_poses()  # what arrived before the link went down
    slowest_s = 0.0
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        started = time.monotonic()
        assert ur.drain_poses() == []
        assert not ur.state().connected
        slowest_s = max(slowest_s, time.monotonic() - started)
        time.sleep(0.01)
    assert slowest_s < 0.3  # nothing blocks the process while the poller probes
    assert ur.reconnects == 1

    last_s = ctl.timestamp_s()
    ctl.start()
    assert wait_for(lambda: ur.reconnects == 2, timeout_s=5.0)  # the backoff is at most 1 s
    assert wait_for(lambda: ur.state().connected)
    check_fresh_samples(ur, last_s)
    assert (ur.link_losses, ur.reconnects) == (2, 2)


class ResettingPort:
    """Something on the RTDE port that accepts and resets at once: a controller half shut down."""

    def __init__(self, host: str) -> None:
        self.accepted = 0
        self._sock = socket.socket()
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, 30004))
        self._sock.listen(8)
        self._sock.settimeout(0.01)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            self.accepted += 1
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # RST
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._sock.close()


def test_ur5e_driver_survives_a_reconnect_that_fails_half_way(controller: Any, robot: Any) -> None:
    """ur_rtde's reconnect() connects, then the peer resets the link mid-handshake: ur_rtde still
    reports itself connected, and disconnecting it then would abort the process. The driver keeps
    retrying and heals once the controller is back; a second driver closed while half-open keeps
    its interface alive instead (this test finishing at all shows the process was not aborted)."""
    ctl = controller(5, pose_fn=sweep, control_ports=False)
    ur = robot(ctl.host)
    ur.connect()
    assert wait_for(lambda: len(ur.drain_poses()) > 0)
    ctl.stop()
    port = ResettingPort(ctl.host)
    try:
        assert wait_for(lambda: port.accepted >= 4, timeout_s=5.0)  # probes and half-way reconnects
        assert ur.link_losses == 1 and ur.reconnects == 0
        assert not ur.state().connected
    finally:
        port.close()
    last_s = ctl.timestamp_s()
    ctl.start()
    assert wait_for(lambda: ur.reconnects == 1, timeout_s=5.0)
    check_fresh_samples(ur, last_s)

    ctl.stop()
    port = ResettingPort(ctl.host)
    try:
        assert wait_for(lambda: port.accepted >= 2, timeout_s=5.0)
        kept = len(ur5e._UNRELEASABLE)
        ur.close()  # half-open now: not disconnected, kept
        assert len(ur5e._UNRELEASABLE) == kept + 1
    finally:
        port.close()


def test_ur5e_driver_commands_through_ur_rtde_control(controller: Any) -> None:
    """Both of ur_rtde's interfaces, real: the control interface connects over the dashboard, the
    script port and the control script's register handshake, and the driver's commands are acknowledged."""
    ctl = controller(4, pose_fn=sweep)
    ur = UR5eRobot(ctl.host, WallClock(), 500.0)
    try:
        ur.connect()
        assert ctl.scripts_received == 1 and ctl.program_running
        state = ur.state()
        assert state.connected and state.program_running and not state.moving

        target = TcpPose(0.4, -0.1, 0.3, 0.0, math.pi, 0.0)
        ur.set_tcp(TcpPose(0.0, 0.0, 0.12, 0.0, 0.0, 0.0))
        ur.move_linear(target, 0.05, 0.5)
        ur.move_linear(target, 0.05, 0.5, asynchronous=True)
        assert wait_for(ur.motion_done, timeout_s=0.5)  # the sim's motions finish at once
        ur.stop()
        time.sleep(0.05)
        assert len(ur.drain_poses()) > 10  # the pose stream runs beside the commands

        ctl.set_protective_stop(True)
        assert wait_for(lambda: ur.state().protective_stop)
        with pytest.raises(RobotFault, match="protective stop"):
            ur.move_linear(target, 0.05, 0.5)
        ctl.set_protective_stop(False)
        assert wait_for(lambda: not ur.state().protective_stop)
    finally:
        ur.close()


class RawRTDEClient:
    """A bare RTDE client for the control script's register handshake, so that a test decides
    exactly when each input arrives (ur_rtde sends its clear right after a motion, racing a stop)."""

    HEADER = struct.Struct(">HB")
    OUTPUTS = struct.Struct(">BiI")  # recipe id, output_int_register_0, runtime_state
    INPUTS = struct.Struct(">Bi")    # recipe id, input_int_register_0

    def __init__(self, host: str) -> None:
        self.sock = socket.create_connection((host, 30004), timeout=2.0)
        assert self.request(b"V", struct.pack(">H", 2)) == b"\x01"
        reply = self.request(b"O", struct.pack(">d", 500.0) + b"output_int_register_0,runtime_state")
        assert reply[1:] == b"INT32,UINT32"
        self.output_id = reply[0]
        reply = self.request(b"I", b"input_int_register_0")
        assert reply[1:] == b"INT32"
        self.input_id = reply[0]
        assert self.request(b"S") == b"\x01"

    def _read(self) -> tuple[bytes, bytes]:
        head = self._exact(self.HEADER.size)
        size, kind = self.HEADER.unpack(head)
        return bytes([kind]), self._exact(size - self.HEADER.size)

    def _exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            assert chunk, "the controller closed the connection"
            buf += chunk
        return buf

    def request(self, kind: bytes, payload: bytes = b"") -> bytes:
        self.sock.sendall(self.HEADER.pack(self.HEADER.size + len(payload), kind[0]) + payload)
        while True:
            got, reply = self._read()
            if got == kind:
                return reply

    def write_command(self, command: int) -> None:
        payload = self.INPUTS.pack(self.input_id, command)
        self.sock.sendall(self.HEADER.pack(self.HEADER.size + len(payload), ord("U")) + payload)

    def wait_script_state(self, state: int, timeout_s: float = 1.0) -> bool:
        """True once a data package shows the control script's handshake register at `state`."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            kind, payload = self._read()
            if kind == b"U" and payload[0] == self.output_id:
                _, script_state, runtime_state = self.OUTPUTS.unpack(payload)
                if script_state == state and runtime_state == RUNTIME_STATE_PLAYING:
                    return True
        return False


def test_a_clear_sent_while_a_safeguard_stop_holds_the_script_is_seen_when_it_resumes(controller: Any) -> None:
    """The control script reads its command register every cycle: a NO_CMD that arrived while the
    program was held (a stop landing right after a motion finished) makes it ready once it resumes."""
    ready, done, move_l, no_cmd = 1, 2, 3, 0
    ctl = controller(6)
    client = RawRTDEClient(ctl.host)
    try:
        assert client.wait_script_state(ready)
        client.write_command(move_l)
        assert client.wait_script_state(done)
        ctl.trip("safeguard_stop")
        assert wait_for(lambda: ctl.runtime_state == RUNTIME_STATE_PAUSED)
        client.write_command(no_cmd)  # the clear, while the program is held
        time.sleep(0.05)
        ctl.release_safeguard()
        assert client.wait_script_state(ready)  # ur_rtde's next command waits for exactly this
    finally:
        client.sock.close()
