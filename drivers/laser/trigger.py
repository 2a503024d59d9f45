"""An external trigger box that timestamps every Q-switch pulse, read over a serial port.

The box prints `P <pulse_id> <t_us>` for each pulse on its own microsecond clock (a box with an
energy monitor appends the pulse's energy, `P <pulse_id> <t_us> <energy_uj>`) and answers
`SYNC?` with `T <t_us>`. The laser's serial port cannot say when a pulse left; the box can, so the
pulse times the recording pairs with frames and poses come from here, moved onto the host clock
with an offset measured at connect.

One reader thread owns the input: it routes `T` lines to the clock sync and `P` lines to the pulse
queue, so a sync while pulses stream neither loses a pulse nor has its reply stolen.
"""

from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import serial

from drivers.interfaces import DeviceError, DeviceTimeout, LaserPulse, PulseTrigger
from drivers.laser.opotek import SerialFactory, SerialPort

log = logging.getLogger(__name__)

_POLL_S = 0.02
_MAX_LINE_BYTES = 64
_MAX_DIGITS = 19  # a 63-bit counter; longer is garbage, and Python would happily parse it
SYNC_REQUEST = b"SYNC?\r\n"


@dataclass(frozen=True)
class BoxPulse:
    pulse_id: int
    t_us: int
    energy_uj: int | None = None


@dataclass(frozen=True)
class BoxTime:
    t_us: int


def _count(token: str) -> int | None:
    if not token or len(token) > _MAX_DIGITS or not token.isascii() or not token.isdigit():
        return None
    return int(token)


def parse_box_line(line: bytes) -> BoxPulse | BoxTime | None:
    """A pulse, a sync reply, or None for anything else (the caller counts those)."""
    if len(line) > _MAX_LINE_BYTES:
        return None
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        return None
    parts = text.removesuffix("\r").split(" ")
    if len(parts) in (3, 4) and parts[0] == "P":
        pulse_id, t_us = _count(parts[1]), _count(parts[2])
        energy_uj = _count(parts[3]) if len(parts) == 4 else None
        if pulse_id is not None and t_us is not None and (len(parts) == 3 or energy_uj is not None):
            return BoxPulse(pulse_id, t_us, energy_uj)
    elif len(parts) == 2 and parts[0] == "T":
        t_us = _count(parts[1])
        if t_us is not None:
            return BoxTime(t_us)
    return None


class SerialTriggerBox:
    """`PulseTrigger` over a serial trigger box; pulses come out stamped on the host clock."""

    def __init__(
        self,
        port: str,
        now_ns: Callable[[], int],
        baud: int = 115200,
        serial_factory: SerialFactory = serial.serial_for_url,
        *,
        sync_rounds: int = 5,
        sync_timeout_s: float = 0.5,
        queue_size: int = 1024,
    ) -> None:
        if sync_rounds < 1:
            raise ValueError("sync_rounds must be at least 1")
        self.port_name = port
        self.baud = baud
        self._now_ns = now_ns
        self._serial_factory = serial_factory
        self._sync_rounds = sync_rounds
        self._sync_timeout_s = sync_timeout_s
        self._port: SerialPort | None = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._pulses: collections.deque[BoxPulse] = collections.deque(maxlen=queue_size)
        self._pulses_ready = threading.Condition()
        self._sync_replies: queue.Queue[BoxTime] = queue.Queue(maxsize=16)
        self._reader_error: BaseException | None = None
        self._offset_ns: int | None = None
        self._sync_rtt_ns: int | None = None
        self._connect_lock = threading.Lock()
        self.malformed_lines = 0
        self.pulses_dropped = 0
        self.pulses_received = 0

    @property
    def offset_ns(self) -> int | None:
        """Box clock minus host clock, from the last sync; None before the first."""
        return self._offset_ns

    @property
    def sync_rtt_ns(self) -> int | None:
        """Round trip of the sync sample the offset came from: the offset's uncertainty is half of it."""
        return self._sync_rtt_ns

    def connect(self) -> None:
        with self._connect_lock:
            if self._port is not None:
                return
            try:
                self._port = self._serial_factory(self.port_name, baudrate=self.baud, timeout=_POLL_S)
            except (OSError, ValueError) as exc:
                raise DeviceError(f"trigger box on {self.port_name}: cannot open the port: {exc}") from exc
            try:
                self._port.reset_input_buffer()  # lines from before we listened have no known offset
                self._stop.clear()
                self._reader_error = None
                self._reader = threading.Thread(
                    target=self._read_loop,
                    args=(self._port,),
                    name=f"trigger-box {self.port_name}",
                    daemon=True,
                )
                self._reader.start()
                self.sync_clock()
            except BaseException as exc:
                self._shutdown()
                if isinstance(exc, Exception) and not isinstance(exc, DeviceError):
                    raise DeviceError(f"trigger box on {self.port_name}: connect failed: {exc!r}") from exc
                raise

    def close(self) -> None:
        with self._connect_lock:
            self._shutdown()

    def sync_clock(self, rounds: int | None = None) -> int:
        """Measure the box-to-host offset again (drift over a long run) and return it in ns.

        Each round stamps the request and the reply on the host clock and takes the box time to
        belong to their midpoint; the round with the shortest trip has the least room for error.
        """
        port = self._port
        if port is None:
            raise DeviceError(f"trigger box on {self.port_name}: not connected")
        samples: list[tuple[int, int]] = []
        for _ in range(self._sync_rounds if rounds is None else rounds):
            while True:  # a late reply to an earlier round would pair with the wrong request
                try:
                    self._sync_replies.get_nowait()
                except queue.Empty:
                    break
            sent_ns = self._now_ns()
            try:
                port.write(SYNC_REQUEST)
            except Exception as exc:  # pyserial raises OSError, termios.error and more by platform
                raise DeviceError(
                    f"trigger box on {self.port_name}: port failed during sync: {exc!r}"
                ) from exc
            try:
                reply = self._sync_replies.get(timeout=self._sync_timeout_s)
            except queue.Empty:
                raise DeviceTimeout(
                    f"trigger box on {self.port_name}: no reply to SYNC? within {self._sync_timeout_s} s"
                ) from None
            received_ns = self._now_ns()
            midpoint_ns = sent_ns + (received_ns - sent_ns) // 2
            samples.append((received_ns - sent_ns, reply.t_us * 1000 - midpoint_ns))
        rtt_ns, offset_ns = min(samples, key=lambda sample: sample[0])
        self._offset_ns, self._sync_rtt_ns = offset_ns, rtt_ns
        return offset_ns

    def next_pulse(self, timeout_s: float) -> LaserPulse:
        offset_ns = self._offset_ns
        if self._port is None or offset_ns is None:
            raise DeviceError(f"trigger box on {self.port_name}: not connected")
        deadline_s = time.monotonic() + timeout_s
        with self._pulses_ready:
            while not self._pulses:
                if self._reader_error is not None:
                    raise DeviceError(
                        f"trigger box on {self.port_name}: reader stopped: {self._reader_error}"
                    ) from self._reader_error
                remaining_s = deadline_s - time.monotonic()
                if remaining_s <= 0:
                    raise DeviceTimeout(f"trigger box on {self.port_name}: no pulse within {timeout_s} s")
                self._pulses_ready.wait(remaining_s)
            pulse = self._pulses.popleft()
        energy_mj = pulse.energy_uj / 1000.0 if pulse.energy_uj is not None else math.nan
        return LaserPulse(pulse.pulse_id, pulse.t_us * 1000 - offset_ns, energy_mj)

    def _shutdown(self) -> None:
        self._stop.set()
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.join(timeout=2.0)
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception as exc:  # close must not raise on exit paths
                log.warning("trigger box on %s: closing the port failed: %s", self.port_name, exc)

    def _read_loop(self, port: SerialPort) -> None:
        buffer = bytearray()
        discarding = False  # inside an overlong line, which counts once however long it runs
        try:
            while not self._stop.is_set():
                chunk = port.read(max(1, port.in_waiting))
                if not chunk:
                    continue
                buffer += chunk
                while (end := buffer.find(b"\n")) >= 0:
                    line = bytes(buffer[:end])
                    del buffer[: end + 1]
                    if discarding:
                        discarding = False
                    else:
                        self._route(line)
                if len(buffer) > _MAX_LINE_BYTES:
                    buffer.clear()
                    if not discarding:
                        self.malformed_lines += 1
                        discarding = True
        except Exception as exc:  # surfaced to the consumer by next_pulse
            if not self._stop.is_set():
                log.error("trigger box on %s: reader stopped: %s", self.port_name, exc)
                self._reader_error = exc
        finally:
            with self._pulses_ready:
                self._pulses_ready.notify_all()

    def _route(self, line: bytes) -> None:
        parsed = parse_box_line(line)
        if isinstance(parsed, BoxPulse):
            with self._pulses_ready:
                if len(self._pulses) == self._pulses.maxlen:
                    self.pulses_dropped += 1  # the deque drops the oldest; the consumer is behind
                self._pulses.append(parsed)
                self.pulses_received += 1
                self._pulses_ready.notify()
        elif isinstance(parsed, BoxTime):
            try:
                self._sync_replies.put_nowait(parsed)
            except queue.Full:
                self.malformed_lines += 1  # nobody asked for that many
        elif line.strip():
            self.malformed_lines += 1
            log.debug("trigger box on %s: skipped %r", self.port_name, line[:80])


if TYPE_CHECKING:  # mypy checks the driver against the interface; nothing runs
    _trigger_conforms: PulseTrigger = SerialTriggerBox("", time.monotonic_ns)
