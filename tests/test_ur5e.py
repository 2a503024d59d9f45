"""The real UR5e driver against fakes of ur_rtde's two interfaces: no network, no robot.

The fakes are driven by the test (an explicit controller clock that only moves when told), so the
poller's handling of repeated and fresh packages is checked deterministically.
"""

from __future__ import annotations

import logging
import math
import re
import socket
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from drivers.interfaces import DeviceError, PathWaypoint, Robot, RobotFault, TcpPose
from drivers.robot import ur5e
from drivers.robot.ur5e import (
    UR5E_MAX_TCP_ACCEL_M_S2,
    UR5E_MAX_TCP_SPEED_M_S,
    UR5eRobot,
    path_rows,
    tcp_offset_from_mm_deg,
)

HOST = "10.0.0.7"
HOST_T0_NS = 1_700_000_000_000_000_000
CONTROLLER_T0_S = 100.0
OFFSET_NS = HOST_T0_NS - 100_000_000_000
START = TcpPose(0.4, -0.1, 0.3, 0.0, math.pi, 0.0)


def NO_PROBE(host: str, timeout_s: float) -> None:
    """The fakes need no network: the RTDE handshake probe is tested on loopback in test_robot_deadlines."""


class FakeClock:
    def __init__(self, t_ns: int = HOST_T0_NS) -> None:
        self.t_ns = t_ns

    def now_ns(self) -> int:
        return self.t_ns

    def sleep_until_ns(self, t_ns: int) -> None:
        self.t_ns = max(self.t_ns, t_ns)


class ScriptedClock(FakeClock):
    """Returns host times from a list, to model reads that arrive with different latencies."""

    def __init__(self, times_ns: list[int]) -> None:
        super().__init__(times_ns[0])
        self._times: Iterator[int] = iter(times_ns)

    def now_ns(self) -> int:
        self.t_ns = next(self._times, self.t_ns)
        return self.t_ns


class FakeReceive:
    """The controller's RTDE output: the pose and timestamp change only when the test calls advance()."""

    def __init__(self, timestamps_s: list[float] | None = None) -> None:
        self.lock = threading.Lock()
        self.t_s = CONTROLLER_T0_S
        self.pose = list(START)
        self.ts_reads = 0
        self.protective = False
        self.emergency = False
        self.connected = True
        self.disconnects = 0
        self.status_reads = 0
        self.mode_reads = 0
        self.reconnect_calls = 0
        self.reconnect_raises: Exception | None = None
        self.reconnect_raises_forever = False
        self.half_open_on_raise = False  # ur_rtde after a failed handshake: isConnected() stays True
        self.disconnect_raises: Exception | None = None
        self._scripted: Iterator[float] | None = iter(timestamps_s) if timestamps_s else None

    def advance(self, dt_s: float = 0.002, dx_m: float = 0.001) -> None:
        with self.lock:
            self.t_s = round(self.t_s + dt_s, 9)
            self.pose[0] += dx_m

    def getTimestamp(self) -> float:
        with self.lock:
            self.ts_reads += 1
            if self._scripted is not None:
                nxt = next(self._scripted, None)
                if nxt is None:
                    self._scripted = None
                else:
                    self.t_s = nxt
            return self.t_s

    def getActualTCPPose(self) -> list[float]:
        with self.lock:
            return list(self.pose)

    tcp_speed = (0.0,) * 6

    def getActualTCPSpeed(self) -> list[float]:
        return list(self.tcp_speed)

    def isProtectiveStopped(self) -> bool:
        self.status_reads += 1
        return self.protective

    def isEmergencyStopped(self) -> bool:
        self.status_reads += 1
        return self.emergency

    # the controller's modes, as UR numbers them: RUNNING, NORMAL, only the "normal" bit
    robot_mode, safety_mode, safety_bits, runtime_state = 7, 1, 0b1, 2

    def getRobotMode(self) -> int:
        self.mode_reads += 1
        return self.robot_mode

    def getSafetyMode(self) -> int:
        return self.safety_mode

    def getSafetyStatusBits(self) -> int:
        return self.safety_bits

    def getRuntimeState(self) -> int:
        return self.runtime_state

    def isConnected(self) -> bool:
        return self.connected

    def reconnect(self) -> bool:
        """Like ur_rtde's: connected again, with an empty state (stamp 0, all-zero pose) until a package."""
        with self.lock:
            self.reconnect_calls += 1
            if self.reconnect_raises is not None:
                exc = self.reconnect_raises
                if not self.reconnect_raises_forever:
                    self.reconnect_raises = None
                self.connected = self.half_open_on_raise
                raise exc
            self.t_s = 0.0
            self.pose = [0.0] * 6
            self.connected = True
            return True

    def drop(self) -> None:
        """The controller closed the link: ur_rtde keeps the last package and reports it disconnected."""
        self.connected = False

    def deliver(self, t_s: float, pose: TcpPose = START) -> None:
        """A package arrives (after a reconnect: the first one, on a clock that may have restarted)."""
        with self.lock:
            self.t_s = t_s
            self.pose = list(pose)

    def disconnect(self) -> None:
        self.disconnects += 1
        if self.disconnect_raises is not None:
            raise self.disconnect_raises
        self.connected = False

    def wait_polled(self, timeout_s: float = 1.0) -> None:
        """Until the poller has read the current package and started its next poll."""
        with self.lock:
            target = self.ts_reads + 4
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.ts_reads >= target:
                    return
            time.sleep(0.0005)
        raise AssertionError("the poller did not read the fake in time")


class FakeControl:
    def __init__(self, receive: FakeReceive) -> None:
        self.receive = receive
        self.calls: list[tuple[str, tuple[Any, ...]]] = []
        self.move_result = True
        self.move_hook: Callable[[], None] | None = None
        self.stop_raises: Exception | None = None
        self.progress = -1
        self.steady = True
        self.program_running = True
        self.connected = True
        self.reupload_starts_script = True

    def _move(self, name: str, *args: Any) -> bool:
        self.calls.append((name, args))
        if self.move_hook is not None:
            self.move_hook()
        if self.move_result and args[-1]:  # asynchronous: the move thread starts
            self.progress = 0
            self.steady = False
        return self.move_result

    def moveL(self, pose: list[float], speed: float, acceleration: float, asynchronous: bool) -> bool:
        return self._move("moveL", pose, speed, acceleration, asynchronous)

    def movePath(self, path: Any, asynchronous: bool) -> bool:
        return self._move("movePath", path, asynchronous)

    def stopL(self, deceleration: float) -> None:
        self.calls.append(("stopL", (deceleration,)))
        if self.stop_raises is not None:
            raise self.stop_raises
        self.progress = -2 if self.progress == -1 else -1
        self.steady = True

    def setTcp(self, tcp_offset: list[float]) -> bool:
        self.calls.append(("setTcp", (tcp_offset,)))
        return True

    def getAsyncOperationProgress(self) -> int:
        return self.progress

    def isSteady(self) -> bool:
        return self.steady

    def isProgramRunning(self) -> bool:
        return self.program_running

    def isConnected(self) -> bool:
        return self.connected

    def reuploadScript(self) -> bool:
        self.calls.append(("reuploadScript", ()))
        self.program_running = self.reupload_starts_script
        return True

    def disconnect(self) -> None:
        self.calls.append(("disconnect", ()))
        self.connected = False

    def names(self) -> list[str]:
        return [name for name, _ in self.calls]


class Rig:
    def __init__(self, receive: FakeReceive | None = None, clock: FakeClock | None = None) -> None:
        self.rx = receive or FakeReceive()
        self.ctrl = FakeControl(self.rx)
        self.clock = clock or FakeClock()
        self.factory_args: dict[str, tuple[Any, ...]] = {}
        self.probes = 0
        self.probe_failures_left = 0  # the RTDE port refuses this many probes, then answers

        def port_probe(host: str) -> None:
            assert host == HOST
            self.probes += 1
            if self.probe_failures_left > 0:
                self.probe_failures_left -= 1
                raise ConnectionRefusedError(111, "Connection refused")

        def control_factory(host: str) -> FakeControl:
            self.factory_args["control"] = (host,)
            return self.ctrl

        def receive_factory(host: str, frequency_hz: float) -> FakeReceive:
            self.factory_args["receive"] = (host, frequency_hz)
            return self.rx

        self.robot = UR5eRobot(HOST, self.clock, control_factory=control_factory,
                               receive_factory=receive_factory, port_probe=port_probe, handshake_probe=NO_PROBE)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    r.robot.connect()
    yield r
    r.robot.close()


def _poller_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("ur5e-poses")]


def _wait_until(cond: Callable[[], bool], timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.0005)


class RecordingEvent(threading.Event):
    """The poller's stop event, recording each reconnect backoff and cutting it short.

    Waits shorter than the smallest backoff (the poll period) run as usual.
    """

    def __init__(self) -> None:
        super().__init__()
        self.backoffs_s: list[float] = []

    def wait(self, timeout: float | None = None) -> bool:
        if timeout is not None and timeout >= ur5e._RECONNECT_MIN_S:
            self.backoffs_s.append(timeout)
            timeout = 0.001
        return super().wait(timeout)


# -- connect, clock offset, pose stream ------------------------------------------------------


def test_satisfies_robot_protocol() -> None:
    assert isinstance(Rig().robot, Robot)


def test_connect_opens_both_interfaces_at_the_receive_rate(rig: Rig) -> None:
    assert rig.factory_args == {"control": (HOST,), "receive": (HOST, 500.0)}
    assert rig.robot.clock_offset_ns == OFFSET_NS


def test_offset_is_the_smallest_host_minus_controller_difference() -> None:
    # Each read sees the offset plus a latency; the estimate keeps the smallest latency (120 us).
    latencies_us = [300, 120, 900, 450, 200, 700, 130, 600]
    controller_s = [CONTROLLER_T0_S + 0.002 * i for i in range(len(latencies_us))]
    host_ns = [round(c * 1e9) + OFFSET_NS + lat_us * 1000
               for c, lat_us in zip(controller_s, latencies_us, strict=True)]
    # the first stamp is read by connect's wait for the first package, before the offset reads
    r = Rig(receive=FakeReceive(timestamps_s=[CONTROLLER_T0_S - 0.002, *controller_s]), clock=ScriptedClock(host_ns))
    r.robot.connect()
    try:
        assert r.robot.clock_offset_ns == OFFSET_NS + 120_000
    finally:
        r.robot.close()


def test_poller_stamps_controller_time_plus_offset_on_host_clock(rig: Rig) -> None:
    rig.rx.wait_polled()
    for _ in range(3):
        rig.rx.advance(0.002, 0.001)
        rig.rx.wait_polled()
    samples = rig.robot.drain_poses()
    assert [s.controller_time_s for s in samples] == [100.0, 100.002, 100.004, 100.006]
    assert [s.t_ns for s in samples] == [HOST_T0_NS + k * 2_000_000 for k in range(4)]
    assert [s.pose.x_m for s in samples] == pytest.approx([0.4, 0.401, 0.402, 0.403])
    assert all(isinstance(s.pose, TcpPose) for s in samples)
    assert rig.robot.samples_missed == 0


def test_poller_drops_repeated_controller_timestamps(rig: Rig) -> None:
    # Many polls of one unchanged package give one sample.
    for _ in range(5):
        rig.rx.wait_polled()
    assert len(rig.robot.drain_poses()) == 1
    for _ in range(5):
        rig.rx.wait_polled()
    assert rig.robot.drain_poses() == []


def test_drain_returns_oldest_first_and_clears(rig: Rig) -> None:
    rig.rx.wait_polled()
    rig.rx.advance()
    rig.rx.wait_polled()
    first = rig.robot.drain_poses()
    assert len(first) == 2 and first[0].t_ns < first[1].t_ns
    assert rig.robot.drain_poses() == []
    rig.rx.advance()
    rig.rx.wait_polled()
    assert [s.controller_time_s for s in rig.robot.drain_poses()] == [100.004]


def test_poller_counts_skipped_packages(rig: Rig) -> None:
    rig.rx.wait_polled()
    rig.rx.advance(0.006)  # two 2 ms packages never seen
    rig.rx.wait_polled()
    assert len(rig.robot.drain_poses()) == 2
    assert rig.robot.samples_missed == 2


def test_poller_survives_a_failing_read(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    rig.rx.wait_polled()
    good = rig.rx.getActualTCPPose

    def broken() -> list[float]:
        raise RuntimeError("socket closed")

    rig.rx.getActualTCPPose = broken  # type: ignore[method-assign]
    rig.rx.advance()
    time.sleep(0.05)
    rig.rx.getActualTCPPose = good  # type: ignore[method-assign]
    rig.rx.wait_polled()
    assert [s.controller_time_s for s in rig.robot.drain_poses()] == [100.0, 100.002]
    assert "socket closed" in caplog.text


def test_connect_failure_names_the_host() -> None:
    def refuse(host: str, frequency_hz: float) -> FakeReceive:
        raise RuntimeError("connection timed out")

    robot = UR5eRobot(HOST, FakeClock(), receive_factory=refuse,
                      control_factory=lambda host: FakeControl(FakeReceive()), handshake_probe=NO_PROBE)
    with pytest.raises(DeviceError, match=re.escape(HOST)) as info:
        robot.connect()
    assert "connection timed out" in str(info.value)
    assert _poller_threads() == []


def test_control_failure_releases_the_receive_interface() -> None:
    rx = FakeReceive()

    def refuse(host: str) -> FakeControl:
        raise RuntimeError("RTDE control script is not running")

    robot = UR5eRobot(HOST, FakeClock(), control_factory=refuse, receive_factory=lambda h, f: rx,
                      handshake_probe=NO_PROBE)
    with pytest.raises(DeviceError, match=rf"{re.escape(HOST)}.*Remote Control"):
        robot.connect()
    assert rx.disconnects == 1


def test_commands_before_connect_raise_device_error() -> None:
    robot = Rig().robot
    with pytest.raises(DeviceError, match="not connected"):
        robot.move_linear(START, 0.01, 0.1)
    with pytest.raises(DeviceError, match="not connected"):
        robot.tcp_pose()
    robot.stop()  # safe in any state
    assert robot.state().connected is False


def test_poller_skips_empty_packages() -> None:
    # ur_rtde reads stamp 0 and an all-zero pose until a package is in: never a sample.
    rx = FakeReceive(timestamps_s=[CONTROLLER_T0_S] * 9 + [0.0])  # connect's first-package and offset reads, then empty
    r = Rig(receive=rx)
    r.robot.connect()
    try:
        rx.pose = [0.0] * 6
        rx.wait_polled()
        rx.wait_polled()
        assert r.robot.drain_poses() == []
        rx.deliver(0.002)
        rx.wait_polled()
        assert [s.controller_time_s for s in r.robot.drain_poses()] == [0.002]
    finally:
        r.robot.close()


# -- link loss and reconnect -----------------------------------------------------------------


def test_link_loss_reconnects_and_reestimates_the_offset(rig: Rig, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger=ur5e.__name__)
    rig.rx.wait_polled()
    assert [s.controller_time_s for s in rig.robot.drain_poses()] == [100.0]
    assert rig.robot.state().connected
    assert (rig.robot.link_losses, rig.robot.reconnects) == (0, 0)

    rig.rx.drop()
    _wait_until(lambda: rig.rx.reconnect_calls == 1)
    assert rig.robot.link_losses == 1 and rig.probes >= 1
    # Reconnected, but no package yet: nothing is sampled, the link does not count as back.
    for _ in range(3):
        rig.rx.wait_polled()
    assert rig.robot.drain_poses() == []
    assert rig.robot.reconnects == 0
    assert not rig.robot.state().connected

    # The controller rebooted: its clock restarted at 5 s, while the host's moved on by a minute.
    rig.clock.t_ns = HOST_T0_NS + 60_000_000_000
    rig.rx.deliver(5.0)
    _wait_until(lambda: rig.robot.reconnects == 1)
    new_offset_ns = HOST_T0_NS + 60_000_000_000 - 5_000_000_000
    assert rig.robot.clock_offset_ns == new_offset_ns
    rig.rx.wait_polled()
    rig.rx.advance()
    rig.rx.wait_polled()
    samples = rig.robot.drain_poses()
    # The first stamps after the reboot are far below the last one before it, and still sampled.
    assert [s.controller_time_s for s in samples] == [5.0, 5.002]
    assert [s.t_ns for s in samples] == [5_000_000_000 + new_offset_ns, 5_002_000_000 + new_offset_ns]
    assert all(s.pose != TcpPose(0, 0, 0, 0, 0, 0) for s in samples)
    assert rig.robot.samples_missed == 0  # the gap across the reboot is not a run of missed packages
    assert rig.robot.state().connected
    assert (rig.robot.link_losses, rig.robot.reconnects, rig.rx.reconnect_calls) == (1, 1, 1)
    assert caplog.text.count("RTDE link lost") == 1
    assert "RTDE link back" in caplog.text


def test_reconnect_waits_for_the_port_and_retries_a_failed_reconnect(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ur5e, "_RECONNECT_MIN_S", 0.002)
    monkeypatch.setattr(ur5e, "_RECONNECT_MAX_S", 0.01)
    rig.rx.wait_polled()
    rig.robot.drain_poses()
    rig.probe_failures_left = 2  # the controller is still booting
    rig.rx.reconnect_raises = RuntimeError("Could not connect to robot")
    rig.ctrl.connected, rig.ctrl.move_result = False, False  # its control link went down with it
    rig.rx.drop()
    _wait_until(lambda: rig.rx.reconnect_calls == 2)
    assert rig.probes == 4  # ur_rtde's reconnect is only called once the port answers
    assert not rig.robot.state().connected
    rig.rx.deliver(7.0)
    _wait_until(lambda: rig.robot.reconnects == 1)
    assert rig.robot.link_losses == 1
    assert [s.controller_time_s for s in rig.robot.drain_poses()] == [7.0]
    # The control interface is not reconnected: commands keep failing, state() stays down.
    assert not rig.robot.state().connected
    with pytest.raises(RobotFault, match="connection to the controller lost"):
        rig.robot.move_linear(START, 0.02, 0.3)


def test_reconnect_backoff_doubles_to_a_second_and_restarts_after_each_loss() -> None:
    r = Rig()
    stop_event = RecordingEvent()
    r.robot._stop_poller = stop_event
    r.robot.connect()
    try:
        r.rx.wait_polled()
        r.probe_failures_left = 8
        r.rx.drop()
        _wait_until(lambda: r.rx.reconnect_calls == 1)
        r.rx.deliver(3.0)
        _wait_until(lambda: r.robot.reconnects == 1)
        # one wait before each attempt, the first one included
        assert stop_event.backoffs_s == [0.05, 0.1, 0.2, 0.4, 0.8, 1.0, 1.0, 1.0, 1.0]
        r.probe_failures_left = 2
        r.rx.drop()
        _wait_until(lambda: r.rx.reconnect_calls == 2)
        r.rx.deliver(4.0)
        _wait_until(lambda: r.robot.reconnects == 2)
        assert stop_event.backoffs_s[9:] == [0.05, 0.1, 0.2]
        assert (r.robot.link_losses, r.rx.reconnect_calls, r.probes) == (2, 2, 12)
    finally:
        r.robot.close()


def test_a_half_open_reconnect_is_retried_and_never_disconnected(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # ur_rtde's reconnect fails after its TCP connect and still reports the link connected: the
    # poller must not believe it, and close() must not disconnect it (ur_rtde would abort).
    monkeypatch.setattr(ur5e, "_UNRELEASABLE", [])
    monkeypatch.setattr(ur5e, "_RECONNECT_MIN_S", 0.002)
    rig.rx.wait_polled()
    rig.rx.half_open_on_raise = True
    rig.rx.reconnect_raises = RuntimeError("read: Connection reset by peer")
    rig.rx.drop()
    _wait_until(lambda: rig.rx.reconnect_calls == 2)  # retried although isConnected() said True
    rig.rx.deliver(9.0)
    _wait_until(lambda: rig.robot.reconnects == 1)
    assert rig.robot.link_losses == 1
    rig.robot.close()
    assert rig.rx.disconnects == 1  # healed by the second reconnect: released as usual
    assert ur5e._UNRELEASABLE == []

    # The same, and then the controller stays away: close() keeps the half-open interface alive.
    r = Rig()
    r.robot.connect()
    try:
        r.rx.wait_polled()
        r.rx.half_open_on_raise = r.rx.reconnect_raises_forever = True
        r.rx.reconnect_raises = RuntimeError("read: Connection reset by peer")
        r.rx.drop()
        _wait_until(lambda: r.rx.reconnect_calls >= 2)
    finally:
        r.robot.close()
    assert r.rx.disconnects == 0
    assert [r.rx] == ur5e._UNRELEASABLE
    assert not r.robot.state().connected


def test_a_receive_interface_that_fails_to_disconnect_is_kept_alive(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(ur5e, "_UNRELEASABLE", [])
    rig.rx.disconnect_raises = RuntimeError("write: Broken pipe")
    rig.robot.close()
    assert rig.rx.disconnects == 1
    assert [rig.rx] == ur5e._UNRELEASABLE


def test_close_stops_a_poller_that_is_reconnecting(rig: Rig) -> None:
    rig.rx.wait_polled()
    rig.probe_failures_left = 10**9
    rig.rx.drop()
    _wait_until(lambda: rig.probes >= 2)  # now in a backoff wait
    started = time.monotonic()
    rig.robot.close()
    assert time.monotonic() - started < 1.0
    assert _poller_threads() == []


def test_default_probe_connects_to_the_rtde_port_with_a_timeout() -> None:
    host = "127.0.0.49"  # a loopback address of its own: the probe always goes to port 30004
    listener = socket.socket()
    try:
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind((host, ur5e.RTDE_PORT))
    except OSError as exc:
        listener.close()
        pytest.skip(f"cannot bind {host}:{ur5e.RTDE_PORT}: {exc}")
    with listener:
        listener.listen(1)
        ur5e._probe_rtde_port(host)
    started = time.monotonic()
    with pytest.raises(OSError):
        ur5e._probe_rtde_port(host)  # closed: refused at once
    assert time.monotonic() - started < 1.0


# -- commands --------------------------------------------------------------------------------


def test_move_linear_blocking_passes_pose_speed_accel(rig: Rig) -> None:
    target = START._replace(x_m=0.45)
    rig.robot.move_linear(target, 0.02, 0.3)
    assert rig.ctrl.calls == [("moveL", (list(target), 0.02, 0.3, False))]
    assert rig.robot.motion_done()


def test_move_linear_async_and_motion_done(rig: Rig) -> None:
    rig.robot.move_linear(START, 0.02, 0.3, asynchronous=True)
    assert rig.ctrl.calls[-1] == ("moveL", (list(START), 0.02, 0.3, True))
    assert not rig.robot.motion_done()
    rig.rx.tcp_speed = (0.02, 0.0, 0.0, 0.0, 0.0, 0.0)  # the arm is measured moving
    assert rig.robot.state().moving
    rig.ctrl.progress, rig.ctrl.steady = -2, True  # the controller's move thread finished
    rig.rx.tcp_speed = (0.00005, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert rig.robot.motion_done()
    assert not rig.robot.state().moving


def test_motion_done_sees_a_move_too_short_to_catch_running(rig: Rig) -> None:
    rig.ctrl.progress = -2
    rig.robot.move_linear(START, 0.02, 0.3, asynchronous=True)
    rig.ctrl.progress = -1  # toggled straight from -2 to -1: started and finished between polls
    assert rig.robot.motion_done()


def test_motion_done_falls_back_to_steady_when_progress_never_changes(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    # An old control script that writes -1 on every finish: the register alone cannot tell.
    monkeypatch.setattr(ur5e, "_ASYNC_START_GRACE_S", 0.0)
    rig.robot.move_linear(START, 0.02, 0.3, asynchronous=True)
    rig.ctrl.progress, rig.ctrl.steady = -1, False
    assert not rig.robot.motion_done()
    rig.ctrl.steady = True
    assert rig.robot.motion_done()


def test_stop_ends_the_pending_motion(rig: Rig) -> None:
    rig.robot.move_linear(START, 0.02, 0.3, asynchronous=True)
    rig.robot.stop(3.0)
    assert rig.ctrl.calls[-1] == ("stopL", (3.0,))
    assert rig.robot.motion_done()


def test_move_path_rows_carry_speed_accel_blend(rig: Rig) -> None:
    a = START
    b = START._replace(x_m=0.5)
    c = START._replace(x_m=0.5, y_m=0.0)
    rig.robot.move_path([PathWaypoint(a, 0.01, 0.2), PathWaypoint(b, 0.02, 0.3, blend_m=0.005),
                         PathWaypoint(c, 0.03, 0.4)], asynchronous=True)
    assert path_rows([PathWaypoint(a, 0.01, 0.2), PathWaypoint(b, 0.02, 0.3, blend_m=0.005)]) == [
        [*a, 0.01, 0.2, 0.0], [*b, 0.02, 0.3, 0.005],
    ]
    name, (path, asynchronous) = rig.ctrl.calls[-1]
    assert name == "movePath" and asynchronous is True
    # What the controller will run: ur_rtde's own script for the path (v = speed, a = accel, r = blend).
    moves = re.findall(r"movel\(p\[([^\]]*)\],a=([^,]*),v=([^,]*),r=([^)]*)\)", path.toScriptCode())
    assert [(float(a_), float(v), float(r)) for _, a_, v, r in moves] == [
        (0.2, 0.01, 0.0), (0.3, 0.02, 0.005), (0.4, 0.03, 0.0),
    ]
    assert [float(x) for x in moves[1][0].split(",")] == pytest.approx(list(b))


def test_set_tcp_and_tcp_pose(rig: Rig) -> None:
    offset = tcp_offset_from_mm_deg(0, 0, 215, 0, 0, 90)
    assert offset == pytest.approx((0.0, 0.0, 0.215, 0.0, 0.0, math.pi / 2))
    rig.robot.set_tcp(offset)
    assert rig.ctrl.calls == [("setTcp", (list(offset),))]
    assert rig.robot.tcp_pose() == pytest.approx(tuple(START))


def test_stop_does_not_raise_when_the_controller_is_gone(rig: Rig) -> None:
    rig.ctrl.stop_raises = RuntimeError("RTDE control script is not running!")
    rig.robot.stop()
    rig.robot.stop(float("nan"))  # a bad deceleration still stops, at the default
    assert rig.ctrl.calls == [("stopL", (2.0,)), ("stopL", (2.0,))]


# -- faults ----------------------------------------------------------------------------------


def test_protective_stop_shows_in_state_and_refuses_moves(rig: Rig) -> None:
    rig.rx.protective = True
    state = rig.robot.state()
    assert state.protective_stop and not state.healthy
    with pytest.raises(RobotFault, match="protective stop"):
        rig.robot.move_linear(START, 0.02, 0.3)
    with pytest.raises(RobotFault, match="protective stop"):
        rig.robot.move_path([PathWaypoint(START, 0.02, 0.3)])
    assert rig.ctrl.calls == []


def test_protective_stop_during_a_move_raises_robot_fault(rig: Rig) -> None:
    def trip() -> None:
        rig.rx.protective = True

    rig.ctrl.move_hook = trip
    rig.ctrl.move_result = False
    with pytest.raises(RobotFault, match=rf"{re.escape(HOST)}: moveL failed: protective stop"):
        rig.robot.move_linear(START, 0.02, 0.3)


def test_protective_stop_during_an_async_move_faults_motion_done(rig: Rig) -> None:
    rig.robot.move_linear(START, 0.02, 0.3, asynchronous=True)
    rig.rx.protective = True
    with pytest.raises(RobotFault, match="protective stop"):
        rig.robot.motion_done()
    assert rig.robot.motion_done()  # reported once; the motion is over


def test_failed_move_names_the_cause(rig: Rig) -> None:
    rig.ctrl.move_result = False
    rig.ctrl.program_running = False
    with pytest.raises(RobotFault, match="control script not running"):
        rig.robot.move_linear(START, 0.02, 0.3)
    rig.ctrl.program_running = True
    with pytest.raises(RobotFault, match="rejected"):
        rig.robot.move_path([PathWaypoint(START, 0.02, 0.3)])


def test_runtime_error_from_ur_rtde_becomes_robot_fault(rig: Rig) -> None:
    def boom() -> None:
        rig.rx.emergency = True
        raise RuntimeError("RTDE control script is not running!")

    rig.ctrl.move_hook = boom
    with pytest.raises(RobotFault, match="emergency stop"):
        rig.robot.move_linear(START, 0.02, 0.3)
    assert rig.robot.state().emergency_stop


# -- input checks ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("speed", "accel", "field"),
    [
        (UR5E_MAX_TCP_SPEED_M_S * 1.01, 0.3, "speed_m_s"),
        (20.0, 0.3, "speed_m_s"),          # mm/s passed as m/s
        (0.0, 0.3, "speed_m_s"),
        (-0.01, 0.3, "speed_m_s"),
        (float("nan"), 0.3, "speed_m_s"),
        (0.02, UR5E_MAX_TCP_ACCEL_M_S2 + 0.1, "accel_m_s2"),
        (0.02, float("inf"), "accel_m_s2"),
    ],
)
def test_bad_move_linear_is_refused_before_anything_is_sent(rig: Rig, speed: float, accel: float,
                                                            field: str) -> None:
    with pytest.raises(ValueError, match=field) as info:
        rig.robot.move_linear(START, speed, accel)
    if math.isfinite(speed) and math.isfinite(accel):
        assert "allowed range" in str(info.value)
    assert rig.ctrl.calls == []
    assert rig.rx.status_reads == 0  # not even the pre-move safety check ran


def test_nan_pose_is_refused(rig: Rig) -> None:
    with pytest.raises(ValueError, match=r"pose\.y_m"):
        rig.robot.move_linear(START._replace(y_m=float("nan")), 0.02, 0.3)
    with pytest.raises(ValueError, match=r"tcp_offset\.rz_rad"):
        rig.robot.set_tcp(TcpPose(0, 0, 0.2, 0, 0, float("inf")))
    with pytest.raises(ValueError, match="tcp_offset"):
        rig.robot.set_tcp(TcpPose(0, 0, 215.0, 0, 0, 0))  # mm passed as m
    assert rig.ctrl.calls == []


@pytest.mark.parametrize(
    ("waypoints", "match"),
    [
        ([], "at least one"),
        ([PathWaypoint(START, 0.02, 0.3, blend_m=-0.001)], r"waypoints\[0\]\.blend_m"),
        ([PathWaypoint(START, 0.02, 0.3), PathWaypoint(START, 2.0, 0.3)], r"waypoints\[1\]\.speed_m_s"),
        ([PathWaypoint(START, 0.02, float("nan"))], r"waypoints\[0\]\.accel_m_s2"),
        ([PathWaypoint(START._replace(z_m=float("nan")), 0.02, 0.3)], r"waypoints\[0\]\.pose\.z_m"),
        ([PathWaypoint(START, 0.02, 0.3, blend_m=0.006),
          PathWaypoint(START._replace(x_m=0.41), 0.02, 0.3, blend_m=0.005)], "overlap"),
    ],
)
def test_bad_path_is_refused_before_anything_is_sent(rig: Rig, waypoints: list[PathWaypoint],
                                                     match: str) -> None:
    with pytest.raises(ValueError, match=match):
        rig.robot.move_path(waypoints)
    assert rig.ctrl.calls == []
    assert rig.rx.status_reads == 0


def test_lab_limits_may_tighten_but_not_loosen() -> None:
    robot = UR5eRobot(HOST, FakeClock(), max_speed_m_s=0.05,
                      control_factory=lambda h: FakeControl(FakeReceive()),
                      receive_factory=lambda h, f: FakeReceive(), handshake_probe=NO_PROBE)
    robot.connect()
    try:
        with pytest.raises(ValueError, match=r"speed_m_s = 0.06 m/s: allowed range is \(0, 0.05\]"):
            robot.move_linear(START, 0.06, 0.3)
    finally:
        robot.close()
    with pytest.raises(ValueError, match="max_speed_m_s"):
        UR5eRobot(HOST, FakeClock(), max_speed_m_s=2.0)
    with pytest.raises(ValueError, match="frequency_hz"):
        UR5eRobot(HOST, FakeClock(), frequency_hz=1000.0)


# -- close -----------------------------------------------------------------------------------


def test_close_is_idempotent_and_joins_the_poller() -> None:
    r = Rig()
    r.robot.connect()
    assert len(_poller_threads()) == 1
    r.robot.close()
    r.robot.close()
    assert _poller_threads() == []
    assert r.ctrl.names() == ["stopL", "disconnect"]
    assert r.rx.disconnects == 1
    assert r.robot.state().connected is False
