"""`hil doctor`: is each device of a rig there and ready? Connects, reads status, versions and
clock offsets, and touches no motion and no emission (the laser is only told to stay off).

Every check runs in a thread of its own with its own deadline, all at once: a device that never
answers is reported as such when its deadline passes, and the others are reported all the same.
Each device ends as one of four: ready; not ready (it answers, and says why it cannot run: a
protective stop, an open interlock); absent (nothing there: a refused connection, no such serial
port, with the cause); not answering (something accepted the connection, or nothing replied at all,
within the deadline). The robot's check also brings back a control script that a stop ended.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from drivers.interfaces import DeviceTimeout, LaserFault, RobotFault
from hil.config import Protocol, Rig
from hil.rig import RigDevices, build_devices
from hil.scanner_check import describe_scanner

READY, NOT_READY, ABSENT, NOT_ANSWERING = "ready", "not ready", "absent", "not answering"
_SCRIPT_START_S = 5.0   # ur_rtde's own wait for its control script to start, inside the robot's connect
_MARGIN_S = 1.0         # the reads after a connect, each bounded by its driver
_SIM_HELLO_S = 2.0      # the simulated Vantage client's wait for its hello (VantageScanner's default)


@dataclass(frozen=True)
class DeviceCheck:
    device: str
    status: str
    detail: str

    @property
    def ready(self) -> bool:
        return self.status == READY


def classify(exc: BaseException) -> str:
    """Which of absent / not answering / not ready an exception from a check means."""
    if isinstance(exc, DeviceTimeout | TimeoutError):
        return NOT_ANSWERING
    if isinstance(exc, RobotFault):
        return NOT_READY
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, TimeoutError):
            return NOT_ANSWERING
        if isinstance(seen, OSError):
            return ABSENT
        seen = seen.__cause__
    return NOT_READY


class _Check:
    """One device's check in its own thread; the thread also releases the device when done."""

    def __init__(self, name: str, fn: Callable[[], str], close: Callable[[], None], deadline_s: float) -> None:
        self.name, self.fn, self.close, self.deadline_s = name, fn, close, deadline_s
        self.result: DeviceCheck | None = None
        self.thread = threading.Thread(target=self._run, name=f"doctor-{name}", daemon=True)

    def _run(self) -> None:
        try:
            self.result = DeviceCheck(self.name, READY, self.fn())
        except Exception as exc:  # a doctor reports every failure, it never stops at the first
            self.result = DeviceCheck(self.name, classify(exc), f"{type(exc).__name__}: {exc}")
        finally:
            with contextlib.suppress(Exception):  # closing is best effort; the result above stands
                self.close()


def diagnose(rig: Rig, protocol: Protocol) -> list[DeviceCheck]:
    try:
        devices = build_devices(rig, protocol)
    except Exception as exc:
        return [DeviceCheck("rig", ABSENT, f"could not build the rig's devices: {type(exc).__name__}: {exc}")]
    checks = _checks(devices, rig, protocol)
    started = time.monotonic()
    for check in checks:
        check.thread.start()
    results = []
    for check in checks:
        check.thread.join(max(0.0, started + check.deadline_s - time.monotonic()))
        if check.result is None:  # still inside its connect: abandoned (a daemon thread), never closed
            results.append(DeviceCheck(check.name, NOT_ANSWERING, f"no answer within {check.deadline_s:g} s"))
        else:
            results.append(check.result)
    # each check closed its own device; what is left are the simulated servers
    devices.close(skip=[d for d in (devices.robot, devices.laser, devices.trigger, devices.scanner) if d is not None])
    return results


def _checks(d: RigDevices, rig: Rig, protocol: Protocol) -> list[_Check]:
    deadlines = rig.deadlines

    def robot() -> str:
        d.robot.connect()
        notes = [getattr(d.robot, "script_note", "")]
        state = d.robot.state()
        recover = getattr(d.robot, "recover_control", None)
        if not state.causes and not state.program_running and recover is not None:
            notes.append(recover())  # a stop was released, but it ended the control script
            state = d.robot.state()
        if not state.healthy:
            actions = " ".join(f"To do: {c.action}." for c in state.causes)
            raise RobotFault(f"{state.summary}{'. ' + actions if actions else ''}")
        pose = d.robot.tcp_pose()
        offset = getattr(d.robot, "clock_offset_ns", None)
        where = ", ".join(f"{v * 1000:.1f}" for v in pose.position_m)
        clock = f", controller clock offset {offset / 1e6:.3f} ms" if isinstance(offset, int) else ""
        script = "; ".join(n for n in notes if n)
        return (f"healthy (no stop, powered, brakes released{'; ' + script if script else ''}), "
                f"tool tip at [{where}] mm in base{clock}")

    def laser() -> str:
        d.laser.connect()
        s = d.laser.status()
        if s.fault or not s.interlock_closed:
            interlock = "closed" if s.interlock_closed else "OPEN"
            raise LaserFault(f"{s.state.value}, fault {s.fault!r}, interlock {interlock}")
        return (f"{s.state.value}, {s.wavelength_nm:g} nm, {s.prf_hz:g} Hz, interlock closed, "
                f"firmware {s.firmware!r}")

    def trigger() -> str:
        assert d.trigger is not None
        d.trigger.connect()
        offset, rtt = getattr(d.trigger, "offset_ns", None), getattr(d.trigger, "sync_rtt_ns", None)
        if offset is None:
            return "connected"
        return f"clock synchronised: box - host = {offset / 1e6:.3f} ms (round trip {(rtt or 0) / 1e6:.3f} ms)"

    def scanner() -> str:
        d.scanner.connect()
        return describe_scanner(d.scanner, rig, protocol)

    checks = [
        _Check("robot", robot, d.robot.close, 3 * deadlines.robot_s + _SCRIPT_START_S + _MARGIN_S),
        _Check("laser", laser, d.laser.close, deadlines.laser_s),
    ]
    if d.trigger is not None:
        checks.append(_Check("trigger", trigger, d.trigger.close, 5 * deadlines.trigger_s + _MARGIN_S))
    # the connect, then the sender's hello (the client waits for it: a silent host is not answering)
    hello_s = rig.scanner.hello_timeout_s if rig.scanner is not None else _SIM_HELLO_S
    checks.append(_Check("scanner", scanner, d.scanner.close, deadlines.scanner_s + hello_s + _MARGIN_S))
    return checks
