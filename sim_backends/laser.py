"""A simulated Opotek laser and trigger box, each a serial device on a pseudo-terminal.

They sit on ptys rather than behind the `Laser` interface so that the real drivers, pyserial
included, run unchanged in CI. The laser answers from the same dialect table the driver reads, so
a lab's edit to the table is tested against the simulator too.

Determinism: the devices never move the clock. The flash lamp ticks on a timer the clock runs;
commands are handled in the serving thread while the commanding thread waits for the reply, so they
take effect at the virtual time the clock stands at.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import math
import os
import select
import threading
import tty
from collections.abc import Callable
from typing import Protocol, Self

import numpy as np

from drivers.interfaces import LaserPulse, LaserState
from drivers.laser.dialect import Dialect, default_dialect
from sim_backends.clock import SimClock

log = logging.getLogger(__name__)

_MAX_PENDING_BYTES = 4096
_WRITE_WAIT_S = 0.2

# Error codes the simulated laser answers with (placeholders, like the dialect).
ERR_UNKNOWN_COMMAND = 1
ERR_BAD_PARAMETER = 2
ERR_WAVELENGTH_RANGE = 20
ERR_PRF_FIXED = 21
ERR_NOT_ARMED = 30
ERR_INTERLOCK_OPEN = 101


class _Cancellable(Protocol):
    def cancel(self) -> None: ...


class _PtyDevice:
    """A pty whose master end a thread serves line by line; the slave path is the device's port."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._master_fd: int | None = None
        self._slave_fd: int | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._port: str | None = None
        self._thread: threading.Thread | None = None
        self._write_lock = threading.Lock()
        self._lifecycle_lock = threading.Lock()
        self.bytes_dropped = 0

    @property
    def port(self) -> str:
        if self._port is None:
            raise RuntimeError(f"{self._name} is not started")
        return self._port

    @property
    def running(self) -> bool:
        return self._thread is not None

    def start(self) -> None:
        with self._lifecycle_lock:
            if self._thread is not None:
                return
            master_fd, slave_fd = os.openpty()
            # The sim holds the slave open for its whole life, so the master never sees a hang-up
            # when a driver closes and reopens the port.
            tty.setraw(slave_fd)
            flags = fcntl.fcntl(master_fd, fcntl.F_GETFL)
            fcntl.fcntl(master_fd, fcntl.F_SETFL, flags | os.O_NONBLOCK)
            self._master_fd, self._slave_fd = master_fd, slave_fd
            self._wake_r, self._wake_w = os.pipe()
            self._port = os.ttyname(slave_fd)
            self._on_start()
            self._thread = threading.Thread(target=self._serve, name=self._name, daemon=True)
            self._thread.start()

    def stop(self) -> None:
        with self._lifecycle_lock:
            self._on_stop()
            thread, self._thread = self._thread, None
            if thread is None:
                return
            assert self._wake_w is not None
            os.write(self._wake_w, b"x")
            thread.join(timeout=2.0)
            # Under the write lock: a pulse written from the clock's thread must not reach an fd
            # number that was closed here and reused by some other file.
            with self._write_lock:
                for fd in (self._master_fd, self._slave_fd, self._wake_r, self._wake_w):
                    if fd is not None:
                        os.close(fd)
                self._master_fd = self._slave_fd = self._wake_r = self._wake_w = None

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def _on_start(self) -> None:
        pass

    def _on_stop(self) -> None:
        pass

    def _handle_line(self, line: bytes) -> None:
        raise NotImplementedError

    def _write(self, data: bytes) -> None:
        """Write to the master without ever blocking for long: a device nobody reads loses bytes."""
        with self._write_lock:
            fd = self._master_fd
            if fd is None:
                self.bytes_dropped += len(data)
                return
            view = memoryview(data)
            while view:
                try:
                    written = os.write(fd, view)
                except BlockingIOError:
                    _, writable, _ = select.select([], [fd], [], _WRITE_WAIT_S)
                    if not writable:
                        self.bytes_dropped += len(view)
                        return
                    continue
                except OSError as exc:
                    log.debug("%s: write failed: %s", self._name, exc)
                    self.bytes_dropped += len(view)
                    return
                view = view[written:]

    def _serve(self) -> None:
        master_fd, wake_r = self._master_fd, self._wake_r
        assert master_fd is not None and wake_r is not None
        pending = bytearray()
        while True:
            readable, _, _ = select.select([master_fd, wake_r], [], [])
            if wake_r in readable:
                return
            try:
                chunk = os.read(master_fd, 4096)
            except BlockingIOError:
                continue
            except OSError as exc:
                if exc.errno != errno.EIO:
                    log.debug("%s: read failed: %s", self._name, exc)
                return
            pending += chunk
            # Either line ending ends a line: the driver sends the dialect's own, and empty
            # lines (the \n of a \r\n) carry nothing.
            while True:
                ends = [i for i in (pending.find(b"\r"), pending.find(b"\n")) if i >= 0]
                if not ends:
                    break
                end = min(ends)
                line = bytes(pending[:end])
                del pending[: end + 1]
                if line:
                    try:
                        self._handle_line(line)
                    except Exception:  # a bug in the sim must not kill the device silently
                        log.exception("%s: handling %r failed", self._name, line)
            if len(pending) > _MAX_PENDING_BYTES:
                pending.clear()


def _wire_safe(text: str, forbidden: str = "") -> str:
    return "".join(ch if " " <= ch <= "~" and ch not in forbidden else "_" for ch in text)


class SimOpotekLaser(_PtyDevice):
    """The Phocus as its serial port shows it: state machine, free-running flash lamp, faults."""

    MODEL = "PHOCUS-SIM"
    FIRMWARE = "1.0.0-sim"

    def __init__(
        self,
        clock: SimClock,
        prf_hz: float = 10.0,
        dialect: Dialect | None = None,
        energy_mj: float = 12.0,
        seed: int = 0,
        energy_factor: Callable[[int], float] | None = None,
    ) -> None:
        super().__init__("sim-opotek-laser")
        if prf_hz <= 0:
            raise ValueError("prf_hz must be positive")
        self._clock = clock
        self.dialect = default_dialect() if dialect is None else dialect
        self.prf_hz = prf_hz
        self.period_ns = round(1e9 / prf_hz)
        self.nominal_energy_mj = energy_mj
        self._rng = np.random.default_rng(seed)
        # the world's draw of each pulse's energy (sim.laser_energy_sd), so the reported energy is the
        # one the signal was scaled by; without it, a 2 % spread of its own that shapes nothing
        self._energy_factor = energy_factor
        self._lock = threading.Lock()
        self._state = LaserState.STANDBY
        self._wavelength_nm = 750.0
        self._interlock_closed = True
        self._fault_code = 0
        self._fault_text = ""
        self._unresponsive = False
        self._pulse_id = 0
        self._last_energy_mj = energy_mj
        self._listeners: list[Callable[[LaserPulse], None]] = []
        self._timer: _Cancellable | None = None
        self.commands_received: list[str] = []
        self.transitions: list[tuple[int, LaserState]] = []  # (t_ns, new state), for tests and logs

    # -- observation ------------------------------------------------------------------------

    @property
    def state(self) -> LaserState:
        return self._state

    @property
    def emitting(self) -> bool:
        return self._state is LaserState.EMITTING

    @property
    def pulses_emitted(self) -> int:
        return self._pulse_id

    @property
    def wavelength_nm(self) -> float:
        return self._wavelength_nm

    @property
    def interlock_closed(self) -> bool:
        return self._interlock_closed

    def add_pulse_listener(self, fn: Callable[[LaserPulse], None]) -> None:
        """`fn` runs in the clock's thread at each pulse, before the clock moves on."""
        with self._lock:
            self._listeners.append(fn)

    # -- fault injection --------------------------------------------------------------------

    def open_interlock(self) -> None:
        """The door opened: emission stops now and the laser latches a fault."""
        with self._lock:
            self._interlock_closed = False
            self._latch_fault(ERR_INTERLOCK_OPEN, "interlock open")

    def close_interlock(self) -> None:
        """The door closed again; the fault stays latched until the driver clears it."""
        with self._lock:
            self._interlock_closed = True

    def report_error(self, code: int, text: str) -> None:
        """An internal laser error: emission stops, status shows the fault, commands that would
        light the laser are refused with `ERR <code> <text>` until the fault is cleared."""
        if not 0 < code < 100_000:
            raise ValueError("code must be a positive number of at most 5 digits")
        with self._lock:
            self._latch_fault(code, text)

    def set_unresponsive(self, unresponsive: bool) -> None:
        """Swallow commands without answering, as a hung controller or a pulled cable would."""
        with self._lock:
            self._unresponsive = unresponsive

    # -- lifecycle --------------------------------------------------------------------------

    def _on_start(self) -> None:
        now_ns = self._clock.now_ns()
        # The lamp's grid is fixed to multiples of the period from clock zero, whatever the
        # start time, so pulse times are predictable from the period alone.
        first_ns = (now_ns // self.period_ns + 1) * self.period_ns
        self._timer = self._clock.call_every(self.period_ns, self._tick, first_ns)

    def _on_stop(self) -> None:
        timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()

    # -- behaviour --------------------------------------------------------------------------

    def _set_state(self, state: LaserState) -> None:
        if state is not self._state:
            self._state = state
            self.transitions.append((self._clock.now_ns(), state))

    def _latch_fault(self, code: int, text: str) -> None:
        self._fault_code = code
        self._fault_text = _wire_safe(text, self.dialect.replies.field_separator)
        self._set_state(LaserState.FAULT)

    def _tick(self, t_ns: int) -> None:
        with self._lock:
            if self._state is not LaserState.EMITTING:
                return
            self._pulse_id += 1
            if self._energy_factor is not None:
                energy_mj = float(self.nominal_energy_mj * self._energy_factor(self._pulse_id))
            else:
                energy_mj = float(self.nominal_energy_mj * (1.0 + 0.02 * self._rng.standard_normal()))
            self._last_energy_mj = energy_mj
            pulse = LaserPulse(self._pulse_id, t_ns, energy_mj)
            listeners = list(self._listeners)
        for listener in listeners:
            listener(pulse)

    def _fields(self, keys: tuple[str, ...]) -> str | None:
        fmt = self.dialect.status
        names = fmt.keys
        values = {
            names.state: fmt.state_to_wire(self._state),
            names.wavelength_nm: f"{self._wavelength_nm:.1f}",
            names.prf_hz: f"{self.prf_hz:.1f}",
            names.interlock: fmt.interlock_closed if self._interlock_closed else fmt.interlock_open,
            names.fault: str(self._fault_code) if self._fault_code else fmt.no_fault,
            names.energy_mj: f"{self._last_energy_mj:.2f}",
            names.firmware: self.FIRMWARE,
            names.model: self.MODEL,
            names.trigger: fmt.internal_trigger,
            names.fault_text: self._fault_text,
        }
        if any(key not in values for key in keys):
            return None
        separator = self.dialect.replies.field_separator
        kv = self.dialect.replies.key_value_separator
        return separator.join(f"{key}{kv}{values[key]}" for key in keys)

    def _error(self, code: int, text: str) -> str:
        return f"ERR {code} {_wire_safe(text)}"

    def _refused_by_fault(self) -> str | None:
        if self._state is LaserState.FAULT:
            return self._error(self._fault_code, self._fault_text)
        if not self._interlock_closed:
            return self._error(ERR_INTERLOCK_OPEN, "interlock open")
        return None

    def _answer(self, name: str, params: dict[str, float]) -> str:
        ok = self.dialect.replies.ok
        command = self.dialect.commands.get(name)
        if command.reply == "fields":
            fields = self._fields(command.keys)
            return fields if fields is not None else self._error(ERR_UNKNOWN_COMMAND, "unknown field")
        if name == "stop_emission":
            if self._state is LaserState.EMITTING:
                self._set_state(LaserState.ARMED)
            return ok
        if name == "disarm":
            if self._state is not LaserState.FAULT:
                self._set_state(LaserState.STANDBY)
            return ok
        if name == "clear_fault":
            if not self._interlock_closed:
                return self._error(ERR_INTERLOCK_OPEN, "interlock open")
            if self._state is LaserState.FAULT:
                self._fault_code, self._fault_text = 0, ""
                self._set_state(LaserState.STANDBY)
            return ok
        refused = self._refused_by_fault()
        if refused is not None:
            return refused
        if name == "arm":
            if self._state in (LaserState.OFF, LaserState.STANDBY):
                self._set_state(LaserState.ARMED)
            return ok
        if name == "start_emission":
            if self._state not in (LaserState.ARMED, LaserState.EMITTING):
                return self._error(ERR_NOT_ARMED, "not armed")
            self._set_state(LaserState.EMITTING)
            return ok
        if name == "set_wavelength":
            wavelength_nm = params["wavelength_nm"]
            limits = self.dialect.laser
            if not limits.wavelength_min_nm <= wavelength_nm <= limits.wavelength_max_nm:
                return self._error(ERR_WAVELENGTH_RANGE, "wavelength out of range")
            self._wavelength_nm = wavelength_nm
            return ok
        if name == "set_prf":
            if abs(params["prf_hz"] - self.prf_hz) > 1e-6:
                return self._error(ERR_PRF_FIXED, f"prf fixed at {self.prf_hz:.1f} Hz")
            return ok
        return self._error(ERR_UNKNOWN_COMMAND, "unknown command")

    def _handle_line(self, line: bytes) -> None:
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            text = None
        with self._lock:
            self.commands_received.append(line.decode("ascii", "replace"))
            if self._unresponsive:
                return
            matched = None if text is None else self.dialect.match_command(text)
            if matched is None:
                reply = self._error(ERR_UNKNOWN_COMMAND, "unknown command")
            else:
                reply = self._answer(*matched)
        self._write((reply + self.dialect.serial.reply_eol).encode("ascii"))


class SimTriggerBox(_PtyDevice):
    """The trigger box: a line per pulse on its own microsecond clock, which runs `box_offset_us`
    ahead of the host's, so the driver's offset measurement has something to find. With
    `report_energy` it is a box with an energy monitor: each line also carries the pulse's energy (uJ)."""

    def __init__(self, clock: SimClock, box_offset_us: int = 123456, report_energy: bool = False) -> None:
        super().__init__("sim-trigger-box")
        self._clock = clock
        self.box_offset_us = box_offset_us
        self.report_energy = report_energy
        self.pulses_sent = 0

    def box_time_us(self, t_ns: int) -> int:
        return t_ns // 1000 + self.box_offset_us

    def on_pulse(self, pulse: LaserPulse) -> None:
        """A laser pulse listener: report the pulse as the box saw it."""
        self.pulses_sent += 1
        energy = f" {round(pulse.energy_mj * 1000)}" if self.report_energy and math.isfinite(pulse.energy_mj) else ""
        self._write(f"P {pulse.pulse_id} {self.box_time_us(pulse.t_ns)}{energy}\r\n".encode("ascii"))

    def inject_line(self, raw: bytes) -> None:
        """Send raw bytes as they are, for tests of the driver's tolerance of a noisy line."""
        self._write(raw)

    def _handle_line(self, line: bytes) -> None:
        if line.strip() == b"SYNC?":
            self._write(f"T {self.box_time_us(self._clock.now_ns())}\r\n".encode("ascii"))
