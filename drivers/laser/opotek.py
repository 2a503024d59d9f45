"""The Opotek Phocus over its serial port, spoken in the dialect table.

One request, one reply, under one lock: the laser's protocol has no request ids, so the only way to
know which reply belongs to which command is never to have two in flight. Any reply the driver
cannot read, or that comes late, is an error rather than something to skip past, because the next
reply would then be mistaken for the answer to the wrong command.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

import serial

from drivers.interfaces import DeviceError, DeviceTimeout, Laser, LaserFault, LaserState, LaserStatus
from drivers.laser.dialect import Dialect, Reply, ReplyKind, default_dialect, parse_reply

log = logging.getLogger(__name__)

# The port's own read timeout: only how often a waiting read looks at its deadline.
_POLL_S = 0.02


class SerialPort(Protocol):
    """The slice of `serial.Serial` the laser drivers use, so tests can hand in a fake."""

    @property
    def in_waiting(self) -> int: ...

    def read(self, size: int = 1) -> bytes: ...

    def write(self, data: bytes, /) -> int | None: ...

    def reset_input_buffer(self) -> None: ...

    def close(self) -> None: ...


SerialFactory = Callable[..., SerialPort]


def read_line(port: SerialPort, eol: bytes, max_line_bytes: int, deadline_s: float) -> bytes:
    """Bytes up to (not including) `eol`, or `DeviceTimeout` at the monotonic `deadline_s`.

    Reads what is waiting rather than one byte at a time, and never more than one line's worth, so
    a reply is not held back by the port timeout and garbage cannot grow without bound.
    """
    buffer = bytearray()
    while True:
        end = buffer.find(eol)
        if end >= 0:
            return bytes(buffer[:end])
        if len(buffer) > max_line_bytes + len(eol):
            raise DeviceError(f"line longer than {max_line_bytes} bytes: {bytes(buffer[:80])!r}...")
        if time.monotonic() >= deadline_s:
            raise DeviceTimeout(f"partial line {bytes(buffer[:80])!r}" if buffer else "nothing received")
        waiting = port.in_waiting
        buffer += port.read(max(1, min(waiting, max_line_bytes + len(eol) + 1 - len(buffer))))


class OpotekLaser:
    """`Laser` for the Opotek Phocus: emission is gated by arm (flash lamp) and start (Q-switch)."""

    def __init__(
        self,
        port: str,
        dialect: Dialect | None = None,
        baud: int | None = None,
        timeout_s: float | None = None,
        serial_factory: SerialFactory = serial.serial_for_url,
    ) -> None:
        self.port_name = port
        self.dialect = default_dialect() if dialect is None else dialect
        self.baud = self.dialect.serial.baud if baud is None else baud
        if timeout_s is not None and timeout_s <= 0:
            raise ValueError("timeout_s must be positive")
        self._timeout_override_s = timeout_s
        self._serial_factory = serial_factory
        self._port: SerialPort | None = None
        self._lock = threading.RLock()
        self.model = ""
        self.firmware = ""

    # -- connection -------------------------------------------------------------------------

    def connect(self, *, handshake: bool = True) -> None:
        """Open the port and leave the laser in a known, non-emitting state at its internal PRF.

        `handshake=False` only opens the port and sends nothing, for a console or a transcript
        replay that must send exactly the commands it is given.
        """
        with self._lock:
            if self._port is not None:
                return
            settings = self.dialect.serial
            try:
                self._port = self._serial_factory(
                    self.port_name,
                    baudrate=self.baud,
                    bytesize=settings.bytesize,
                    parity=settings.parity,
                    stopbits=settings.stopbits,
                    timeout=_POLL_S,
                    write_timeout=settings.reply_timeout_s,
                )
            except (OSError, ValueError) as exc:
                raise DeviceError(f"laser on {self.port_name}: cannot open the port: {exc}") from exc
            if not handshake:
                return
            try:
                self.identify()
                self.stop_emission()
                self._confirm_internal_prf()
            except BaseException:
                self._release_port()
                raise

    def close(self) -> None:
        """Stop emission (best effort: the port may already be gone) and release the port."""
        with self._lock:
            if self._port is None:
                return
            try:
                self._transact("stop_emission")
            except Exception as exc:  # close must not raise: it runs on every exit path
                log.warning("laser on %s: stop emission at close failed: %s", self.port_name, exc)
            self._release_port()

    def __enter__(self) -> OpotekLaser:
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._port is not None

    # -- queries ----------------------------------------------------------------------------

    def identify(self) -> str:
        """The firmware version; kept for `LaserStatus.firmware` and the recording's provenance."""
        reply = self._transact("identify")
        keys = self.dialect.status.keys
        self.firmware = reply.fields[keys.firmware]
        self.model = reply.fields.get(keys.model, "")
        return self.firmware

    def status(self) -> LaserStatus:
        fmt = self.dialect.status
        keys = fmt.keys
        with self._lock:
            reply = self._transact("status")
            fields = reply.fields
            state = fmt.state_from_wire(fields[keys.state])
            if state is None:
                raise self._garbled("status", reply, f"unknown state {fields[keys.state]!r}")
            interlock_closed = self._interlock(fields[keys.interlock], "status", reply)
            fault: str | None = None
            if fields[keys.fault] != fmt.no_fault:
                fault = self._fault_text(fields[keys.fault])
            elif not interlock_closed:
                fault = "interlock open"
            energy_mj = math.nan
            if keys.energy_mj in fields:
                energy_mj = self._number(fields[keys.energy_mj], "status", reply, finite=False)
            return LaserStatus(
                state=state,
                wavelength_nm=self._number(fields[keys.wavelength_nm], "status", reply),
                prf_hz=self._number(fields[keys.prf_hz], "status", reply),
                interlock_closed=interlock_closed,
                fault=fault,
                energy_mj=energy_mj,
                firmware=self.firmware,
            )

    def wavelength_nm(self) -> float:
        reply = self._transact("get_wavelength")
        return self._number(reply.fields[self.dialect.status.keys.wavelength_nm], "get_wavelength", reply)

    def energy_mj(self) -> float:
        """The laser's own pulse energy reading (its internal photodiode), not the energy at the tip."""
        reply = self._transact("energy")
        return self._number(reply.fields[self.dialect.status.keys.energy_mj], "energy", reply, finite=False)

    def fault(self) -> str | None:
        """The active fault as `code: text`, or None; its own query, as status carries only the code."""
        keys = self.dialect.status.keys
        reply = self._transact("fault")
        if reply.fields[keys.fault] == self.dialect.status.no_fault:
            return None
        return f"{reply.fields[keys.fault]}: {reply.fields[keys.fault_text]}"

    # -- commands ---------------------------------------------------------------------------

    def set_wavelength_nm(self, wavelength_nm: float) -> None:
        limits = self.dialect.laser
        if not limits.wavelength_min_nm <= wavelength_nm <= limits.wavelength_max_nm:
            raise ValueError(
                f"wavelength {wavelength_nm} nm outside the laser's range "
                f"{limits.wavelength_min_nm}-{limits.wavelength_max_nm} nm"
            )
        with self._lock:
            self._transact("set_wavelength", wavelength_nm=wavelength_nm)
            reached_nm = self.wavelength_nm()
        if abs(reached_nm - wavelength_nm) > limits.wavelength_tolerance_nm:
            raise LaserFault(
                f"laser on {self.port_name}: asked for {wavelength_nm} nm, the laser reports {reached_nm} nm"
            )

    def arm(self) -> None:
        """Flash lamp on; refused while the interlock is open or a fault is latched."""
        with self._lock:
            self._require_ready("arm")
            self._transact("arm")

    def disarm(self) -> None:
        with self._lock:
            self._transact("disarm")

    def start_emission(self) -> None:
        with self._lock:
            current = self._require_ready("start emission")
            if current.state not in (LaserState.ARMED, LaserState.EMITTING):
                raise LaserFault(f"laser on {self.port_name}: start emission refused: laser is "
                                 f"{current.state.value}, not armed")
            self._transact("start_emission")

    def stop_emission(self) -> None:
        """Q-switch off. A laser that refuses because it is not emitting has done what was asked."""
        with self._lock:
            try:
                self._transact("stop_emission")
            except LaserFault as refused:
                if self.status().state is LaserState.EMITTING:
                    raise LaserFault(
                        f"laser on {self.port_name}: STILL EMITTING, stop emission refused: {refused}"
                    ) from refused
                log.info("laser on %s: stop emission refused while not emitting: %s", self.port_name, refused)

    def clear_fault(self) -> None:
        """Clear a latched fault; the laser refuses (LaserFault) while its cause persists."""
        with self._lock:
            self._transact("clear_fault")

    def command(self, name: str, **params: float) -> Reply:
        """One command of the dialect and its reply, as the table describes it: no state checks
        and no follow-up queries. Error replies raise `LaserFault`; for consoles and replays."""
        return self._transact(name, **params)

    # -- wire -------------------------------------------------------------------------------

    def _require_ready(self, action: str) -> LaserStatus:
        current = self.status()
        if not current.interlock_closed:
            raise LaserFault(f"laser on {self.port_name}: {action} refused: interlock open")
        if current.state is LaserState.FAULT or current.fault is not None:
            raise LaserFault(f"laser on {self.port_name}: {action} refused: fault {current.fault}")
        return current

    def _fault_text(self, code: str) -> str:
        try:
            text = self.fault()
        except DeviceError as exc:
            log.warning("laser on %s: cannot read the text of fault %s: %s", self.port_name, code, exc)
            return code
        return code if text is None else text

    def _interlock(self, value: str, command: str, reply: Reply) -> bool:
        fmt = self.dialect.status
        if value == fmt.interlock_closed:
            return True
        if value == fmt.interlock_open:
            return False
        raise self._garbled(command, reply, f"interlock value {value!r}")

    def _number(self, value: str, command: str, reply: Reply, finite: bool = True) -> float:
        try:
            number = float(value)
        except ValueError:
            raise self._garbled(command, reply, f"{value!r} is not a number") from None
        if finite and not math.isfinite(number):
            raise self._garbled(command, reply, f"{value!r} is not a finite number")
        return number

    def _garbled(self, command: str, reply: Reply, why: str) -> DeviceError:
        return DeviceError(f"laser on {self.port_name}: unreadable reply to {command}: {why}: {reply.line!r}")

    def _confirm_internal_prf(self) -> None:
        limits = self.dialect.laser
        fmt = self.dialect.status
        self._transact("set_prf", prf_hz=limits.prf_hz)
        reply = self._transact("get_prf")
        prf_hz = self._number(reply.fields[fmt.keys.prf_hz], "get_prf", reply)
        trigger = reply.fields[fmt.keys.trigger]
        if abs(prf_hz - limits.prf_hz) > limits.prf_tolerance_hz or trigger != fmt.internal_trigger:
            raise LaserFault(
                f"laser on {self.port_name}: fires at {prf_hz} Hz on trigger {trigger!r}, "
                f"expected {limits.prf_hz} Hz on {fmt.internal_trigger!r}"
            )

    def _release_port(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception as exc:  # the port may already be gone (unplugged adapter)
                log.warning("laser on %s: closing the port failed: %s", self.port_name, exc)

    def _transact(self, name: str, **params: float) -> Reply:
        """Send one command and read its one reply; error replies become `LaserFault`."""
        command = self.dialect.commands.get(name)
        if self._timeout_override_s is not None:
            timeout_s = self._timeout_override_s
        else:
            timeout_s = command.timeout_s or self.dialect.serial.reply_timeout_s
        line = self.dialect.format_command(name, **params)
        eol = self.dialect.serial.reply_eol.encode("ascii")
        with self._lock:
            port = self._port
            if port is None:
                raise DeviceError(f"laser on {self.port_name}: not connected ({name})")
            try:
                # Whatever is waiting now answers nothing we asked (a reply that came too late).
                port.reset_input_buffer()
                port.write(line)
                raw = read_line(port, eol, self.dialect.serial.max_line_bytes, time.monotonic() + timeout_s)
            except DeviceTimeout as exc:
                raise DeviceTimeout(
                    f"laser on {self.port_name}: no reply to {name} ({line!r}) "
                    f"within {timeout_s:.3g} s: {exc}"
                ) from None
            except DeviceError as exc:
                raise DeviceError(
                    f"laser on {self.port_name}: bad reply to {name} ({line!r}): {exc}"
                ) from None
            except Exception as exc:  # pyserial raises OSError, termios.error and more by platform
                raise DeviceError(f"laser on {self.port_name}: port failed during {name}: {exc!r}") from exc
        try:
            reply = parse_reply(raw, self.dialect)
        except DeviceError as exc:
            raise DeviceError(f"laser on {self.port_name}: bad reply to {name} ({line!r}): {exc}") from None
        return self._check(name, command.reply, command.keys, reply)

    def _check(self, name: str, expected: str, keys: tuple[str, ...], reply: Reply) -> Reply:
        if reply.kind is ReplyKind.ERROR:
            detail = f"error {reply.error_code} {reply.error_text}".rstrip()
            raise LaserFault(f"laser on {self.port_name}: {name} refused: {detail}")
        if expected == "ok":
            if reply.kind is not ReplyKind.OK:
                raise self._garbled(name, reply, "expected an ok reply")
            return reply
        if reply.kind is not ReplyKind.FIELDS:
            raise self._garbled(name, reply, "expected fields")
        missing = [key for key in keys if key not in reply.fields]
        if missing:
            raise self._garbled(name, reply, f"missing fields {missing}")
        return reply


if TYPE_CHECKING:  # mypy checks the driver against the interface; nothing runs
    _laser_conforms: Laser = OpotekLaser("")
