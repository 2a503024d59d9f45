"""`hil doctor`: is each device of a rig there and ready? Connects, reads status, versions and
clock offsets, and touches no motion and no emission (the laser is only told to stay off)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass

from hil.config import Protocol, Rig
from hil.rig import RigDevices, build_devices
from hil.scanner_check import describe_scanner


@dataclass(frozen=True)
class DeviceCheck:
    device: str
    ready: bool
    detail: str


def _check(name: str, fn: Callable[[], str]) -> DeviceCheck:
    try:
        return DeviceCheck(name, True, fn())
    except Exception as exc:  # a doctor reports every failure, it never stops at the first
        return DeviceCheck(name, False, f"{type(exc).__name__}: {exc}")


def diagnose(rig: Rig, protocol: Protocol) -> list[DeviceCheck]:
    try:
        devices = build_devices(rig, protocol)
    except Exception as exc:
        return [DeviceCheck("rig", False, f"could not build the rig's devices: {type(exc).__name__}: {exc}")]
    try:
        return _diagnose(devices, rig, protocol)
    finally:
        with contextlib.suppress(Exception):
            devices.close()


def _diagnose(d: RigDevices, rig: Rig, protocol: Protocol) -> list[DeviceCheck]:
    def robot() -> str:
        d.robot.connect()
        state = d.robot.state()
        pose = d.robot.tcp_pose()
        offset = getattr(d.robot, "clock_offset_ns", None)
        if not state.healthy:
            raise RuntimeError(f"not ready: {state}")
        where = ", ".join(f"{v * 1000:.1f}" for v in pose.position_m)
        clock = f", controller clock offset {offset / 1e6:.3f} ms" if isinstance(offset, int) else ""
        return f"healthy, tool tip at [{where}] mm in base{clock}"

    def laser() -> str:
        d.laser.connect()
        s = d.laser.status()
        if s.fault or not s.interlock_closed:
            interlock = "closed" if s.interlock_closed else "OPEN"
            raise RuntimeError(f"{s.state.value}, fault {s.fault!r}, interlock {interlock}")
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

    checks = [_check("robot", robot), _check("laser", laser)]
    if d.trigger is not None:
        checks.append(_check("trigger", trigger))
    checks.append(_check("scanner", scanner))
    return checks
