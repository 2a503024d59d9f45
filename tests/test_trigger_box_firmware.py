"""The trigger box firmware, built with avr-gcc and run in simavr, read by the real host driver.

The firmware (drivers/laser/trigger_box/trigger_box.c) runs on a simulated ATmega328P at 16 MHz;
its UART is bridged to a pseudo-terminal that `SerialTriggerBox` opens as it would the board's
USB serial port, and the harness drives the laser's sync on ICP1 at 10 Hz on simulated cycles,
each pulse followed by a ringing glitch the firmware must not count. simavr paces simulated time
to the wall clock while the firmware sleeps, so the driver's clock sync sees a real 10 Hz box.

Needs Debian's gcc-avr, avr-libc, simavr and libsimavr-dev, and make and a C compiler; skipped where
they are missing, except with HIL_CI=1 (as in CI), where their absence fails.
"""

from __future__ import annotations

import itertools
import os
import select
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivers.laser.trigger import SYNC_REQUEST, SerialTriggerBox

FIRMWARE_DIR = Path(__file__).resolve().parents[1] / "drivers" / "laser" / "trigger_box"
PERIOD_US = 100_000  # the laser's 10 Hz
RING_US = 40  # a glitch this long after each rise, inside the firmware's 1 ms hold-off
PULSES = 12
RESOLUTION_NS = 1_000  # the box prints whole microseconds (its timer ticks every 0.5 us)


def _missing_tools() -> list[str]:
    missing = [f"{tool} (Debian {package})" for tool, package in
               (("avr-gcc", "gcc-avr"), ("make", "make"), ("cc", "gcc")) if shutil.which(tool) is None]
    headers = {"/usr/lib/avr/include/avr/io.h": "avr-libc", "/usr/include/simavr/sim_avr.h": "libsimavr-dev"}
    missing += [f"{path} (Debian {package})" for path, package in headers.items() if not Path(path).is_file()]
    return missing


_MISSING = _missing_tools()
_WHY = ("the trigger box test needs the AVR toolchain and simavr: missing " + ", ".join(_MISSING)
        + "; apt-get install gcc-avr avr-libc simavr libsimavr-dev")
if _MISSING and os.environ.get("HIL_CI") == "1":  # CI must run it, not skip it
    pytest.fail(_WHY, pytrace=False)
pytestmark = pytest.mark.skipif(bool(_MISSING), reason=_WHY)


@pytest.fixture(scope="module")
def build_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    build = tmp_path_factory.mktemp("trigger_box")
    subprocess.run(["make", "-s", "-C", str(FIRMWARE_DIR), f"BUILD={build}", "sim"], check=True, timeout=120)
    return build


@dataclass
class SimulatedBox:
    process: subprocess.Popen[bytes]
    port: str

    def start_pulses(self) -> None:
        self.process.send_signal(signal.SIGUSR1)


def _start_box(build: Path, *args: str) -> SimulatedBox:
    process = subprocess.Popen(
        [str(build / "trigger_box_sim"), str(build / "trigger_box.elf"), "--max-wall-s", "60", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    assert process.stdout is not None
    out_fd = process.stdout.fileno()
    output = b""
    deadline_s = time.monotonic() + 10.0
    while time.monotonic() < deadline_s:  # simavr prints a few lines of its own before the pty's
        readable, _, _ = select.select([out_fd], [], [], 0.5)
        if not readable:
            continue
        chunk = os.read(out_fd, 4096)
        if not chunk:
            break
        output += chunk
        for line in output.decode("ascii", "replace").splitlines(keepends=True):
            if line.startswith("pty ") and line.endswith("\n"):
                return SimulatedBox(process, line.split(" ", 1)[1].strip())
    process.kill()
    _, stderr = process.communicate(timeout=5)
    raise AssertionError(f"trigger_box_sim printed no pty line: {output!r} {stderr!r}")


@pytest.fixture
def box(build_dir: Path) -> Iterator[SimulatedBox]:
    simulated = _start_box(build_dir, "--period-us", str(PERIOD_US), "--ring-us", str(RING_US),
                           "--edges", str(PULSES))
    yield simulated
    simulated.process.terminate()
    try:
        simulated.process.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        simulated.process.kill()
        simulated.process.communicate()


def test_firmware_counts_the_sync_edges_and_the_driver_reads_them_at_10_hz(box: SimulatedBox) -> None:
    driver = SerialTriggerBox(box.port, time.monotonic_ns)
    driver.connect()  # five SYNC? rounds against the firmware
    try:
        assert driver.offset_ns is not None and driver.sync_rtt_ns is not None  # each within 0.5 s

        # Noise on the line before the pulses: unknown commands, an overlong line, a bare line ending.
        port = driver._port
        assert port is not None
        port.write(b"HELLO\r\nSYNC?SYNC?SYNC?\r\n\r\nsync?\n")
        box.start_pulses()

        pulses, received_ns = [], []
        for index in range(PULSES):
            pulses.append(driver.next_pulse(timeout_s=2.0))
            received_ns.append(time.monotonic_ns())
            if index == PULSES // 2:
                driver.sync_clock()  # a re-sync while the pulses stream loses none of them
    finally:
        driver.close()

    assert [p.pulse_id for p in pulses] == list(range(1, PULSES + 1))  # ids from reset, ringing not counted
    intervals_ns = [b.t_ns - a.t_ns for a, b in itertools.pairwise(pulses)]
    # Pulses are moved onto the host clock as they are taken, so the interval across the re-sync
    # also holds the change of offset, which is within the sync's own uncertainty.
    resync_interval = PULSES // 2
    for index, interval_ns in enumerate(intervals_ns):
        if index != resync_interval:
            assert abs(interval_ns - PERIOD_US * 1000) <= RESOLUTION_NS, intervals_ns
    assert abs(intervals_ns[resync_interval] - PERIOD_US * 1000) <= 20_000_000, intervals_ns
    # On the host clock each pulse lands just before it was taken: typically a few ms, but this
    # test shares the CPU with simavr, so the bounds only catch a wrong offset (a sign, a unit),
    # not scheduling delays.
    lags_ms = [(arrived_ns - pulse.t_ns) / 1e6 for pulse, arrived_ns in zip(pulses, received_ns, strict=True)]
    assert all(-50 < lag_ms < 2_000 for lag_ms in lags_ms), lags_ms
    assert driver.malformed_lines == 0  # the firmware said nothing but pulse and sync lines
    assert driver.pulses_dropped == 0


def test_sync_reply_is_the_box_clock_in_microseconds(box: SimulatedBox) -> None:
    """Two SYNC? a known wall time apart: the box's clock advanced by that much (simavr paces it)."""
    fd = os.open(box.port, os.O_RDWR | os.O_NOCTTY)
    try:
        import tty

        tty.setraw(fd)

        def ask() -> int:
            os.write(fd, SYNC_REQUEST)
            reply = b""
            deadline_s = time.monotonic() + 2.0
            while not reply.endswith(b"\r\n") and time.monotonic() < deadline_s:
                readable, _, _ = select.select([fd], [], [], 0.1)
                if readable:
                    reply += os.read(fd, 64)
            assert reply.startswith(b"T ") and reply.endswith(b"\r\n"), reply
            return int(reply[2:-2])

        first_us, first_wall_ns = ask(), time.monotonic_ns()
        time.sleep(0.3)
        second_us, second_wall_ns = ask(), time.monotonic_ns()
    finally:
        os.close(fd)
    wall_us = (second_wall_ns - first_wall_ns) / 1000
    assert first_us > 0
    assert abs((second_us - first_us) - wall_us) < 50_000  # paced within tens of ms of the wall clock


def test_a_capture_racing_the_timer_wrap_keeps_its_time(build_dir: Path) -> None:
    """Edges walked across Timer1's wrap 2 cycles at a time, simulated as fast as simavr can.

    At the wrap the capture and the overflow interrupt are pending together (the capture runs
    first) or the timer wraps while the capture waits to be served: without the firmware's check
    of the pending overflow, those pulses come out 32.768 ms off.
    """
    pulses_wanted = 120
    period_ns = (3 * 65536 * 8 + 2) * 1_000 // 16  # three timer periods and 2 cycles at 16 MHz
    simulated = _start_box(build_dir, "--wrap-sweep-cycles", "120", "--edges", str(pulses_wanted), "--fast")
    driver = SerialTriggerBox(simulated.port, time.monotonic_ns)
    try:
        driver.connect()
        simulated.start_pulses()
        pulses = [driver.next_pulse(timeout_s=5.0) for _ in range(pulses_wanted)]
    finally:
        driver.close()
        simulated.process.terminate()
        simulated.process.communicate(timeout=5)
    assert [p.pulse_id for p in pulses] == list(range(1, pulses_wanted + 1))
    intervals_ns = [b.t_ns - a.t_ns for a, b in itertools.pairwise(pulses)]
    assert all(abs(interval_ns - period_ns) <= RESOLUTION_NS for interval_ns in intervals_ns), sorted(
        set(intervals_ns))
