"""What `hil doctor` says about the scanner: its sender's hello, and whether the Vantage host's clock
agrees with hil's closely enough for frames to pair with trigger-box pulses."""

from __future__ import annotations

from drivers.interfaces import Scanner
from drivers.scanner.wire import SenderHello, hello_mismatch
from hil.config import Protocol, Rig


class ScannerNotReady(RuntimeError):
    """The scanner answers, but a run on it would be refused or could not pair its frames."""


def describe_scanner(scanner: Scanner, rig: Rig, protocol: Protocol) -> str:
    """One line for a connected scanner; raises `ScannerNotReady` with the reason and the fix."""
    hello: SenderHello | None = getattr(scanner, "hello", None)
    if hello is None:
        return "connected (no hello on this link); frames flow only with emission"
    text = f"hello: {hello.describe()}"
    if rig.scanner_expect is not None:
        problems = hello_mismatch(hello, rig.scanner_expect.model_dump())
        if problems:
            raise ScannerNotReady(f"{text}; not what the rig expects (scanner_expect): {'; '.join(problems)}")
    offset_ns: int | None = getattr(scanner, "hello_clock_offset_ns", None)
    if offset_ns is None:
        return text
    tolerance_ms = protocol.watchdog.pairing_tolerance_ms
    clock = f"Vantage clock - hil clock = {offset_ns / 1e6:+.1f} ms (by the hello, link delay included)"
    # The calibrated lag absorbs a steady offset, but the first pairs of a run happen before any
    # calibration is trusted; half the tolerance leaves room for the callback's own latency.
    if abs(offset_ns) > tolerance_ms * 1e6 / 2:
        raise ScannerNotReady(f"{text}; {clock}, more than half the pairing tolerance ({tolerance_ms:g} ms): "
                              "synchronise the Vantage host's clock with hil's (NTP, docs/real_rig_scanner.md)")
    return f"{text}; {clock}; frames flow only with emission"
