"""`hil laser-console`: type lines to the laser's serial port, see the replies, keep a transcript.

The lab's first session with the manual happens here: each line is sent as it is typed (the
dialect's line ending added), through the driver when the dialect knows the command, so the reply
is also shown as the driver reads it. Without `--allow-emission` only the dialect's queries and
its safe commands (Q-switch off, lamp off) go out: anything that could change the laser's state
or light it, and any line the dialect does not know (the console cannot tell what it does), is
refused, naming why. The console ends as every run does, with the Q-switch off.

`--record FILE` writes the session as a transcript (drivers/laser/transcript.py), which replays
as a test of the dialect and the driver (tests/test_laser_transcripts.py).
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, TextIO

import serial

from drivers.interfaces import DeviceError, DeviceTimeout
from drivers.laser.dialect import COMMAND_EFFECTS, COMMAND_PARAMS, Dialect, default_dialect, load_dialect
from drivers.laser.opotek import OpotekLaser, SerialFactory
from drivers.laser.transcript import (
    ACTIONS,
    Exchange,
    RecordingPort,
    TranscriptWriter,
    dialect_digest,
    result_to_json,
)
from hil.config import Rig

# After a raw line's first reply line, how long the console keeps listening for more: a line the
# dialect does not know may answer with several.
RAW_SETTLE_S = 0.2
RAW_MAX_BYTES = 65536
ALLOWED_WITHOUT_EMISSION = ("query", "safe")

EXIT_OK, EXIT_FAILED, EXIT_REFUSED = 0, 1, 2


@dataclass(frozen=True)
class LaserPort:
    """Where the console's laser is: a real port from the rig, or a simulated laser on a pty."""

    port: str
    label: str  # the port's name in messages and transcripts
    dialect: Dialect
    dialect_file: str | None
    baud: int | None
    simulated: bool


@contextlib.contextmanager
def laser_port_for(rig: Rig) -> Iterator[LaserPort]:
    """The rig's laser port; a simulated rig gets a simulated laser for as long as the console runs."""
    if rig.kind == "real":
        assert rig.laser is not None  # guaranteed by the rig model
        dialect = load_dialect(Path(rig.laser.dialect)) if rig.laser.dialect else default_dialect()
        yield LaserPort(rig.laser.port, rig.laser.port, dialect, rig.laser.dialect, rig.laser.baud, simulated=False)
        return
    from sim_backends.clock import SimClock
    from sim_backends.laser import SimOpotekLaser

    dialect = default_dialect()
    sim = SimOpotekLaser(SimClock(), dialect=dialect, seed=rig.sim.seed if rig.sim else 0)
    sim.start()
    try:
        yield LaserPort(sim.port, "simulated-laser", dialect, None, None, simulated=True)
    finally:
        sim.stop()


def help_text(dialect: Dialect, allow_emission: bool) -> str:
    lines = [f"dialect {dialect.name} v{dialect.version}; type a line to send it, or :NAME [VALUE] to send the "
             "dialect's command NAME, :help, :quit"]
    for name in COMMAND_PARAMS:
        effect = COMMAND_EFFECTS[name]
        sent = "sent" if allow_emission or effect in ALLOWED_WITHOUT_EMISSION else "refused without --allow-emission"
        lines.append(f"  {name:<15} {effect:<9} {dialect.commands.get(name).send!r:<24} {sent}")
    return "\n".join(lines)


class LaserConsole:
    """One session: each input line is checked, sent, shown and recorded."""

    def __init__(self, target: LaserPort, *, allow_emission: bool, writer: TranscriptWriter | None,
                 echo: Callable[[str], None], serial_factory: SerialFactory = serial.serial_for_url) -> None:
        self.target = target
        self.dialect = target.dialect
        self.allow_emission = allow_emission
        self.writer = writer
        self.echo = echo
        self.refused = 0
        self._serial_factory = serial_factory
        self._port: RecordingPort | None = None
        self.laser = OpotekLaser(target.label, dialect=self.dialect, baud=target.baud,
                                 serial_factory=self._recording_factory)

    def _recording_factory(self, _label: str, **kwargs: Any) -> RecordingPort:
        self._port = RecordingPort(self._serial_factory(self.target.port, **kwargs), self.dialect)
        return self._port

    def run(self, lines: Iterable[str]) -> int:
        try:
            self.laser.connect(handshake=False)
        except DeviceError as exc:
            self.echo(f"error: {exc}")
            return EXIT_FAILED
        try:
            for raw in lines:
                text = raw.rstrip("\r\n")
                if not text.strip():
                    continue
                if text.strip() in (":quit", ":q", ":exit"):
                    break
                self.handle(text)
        except KeyboardInterrupt:
            self.echo("interrupted")
        finally:
            self.close()
        return EXIT_REFUSED if self.refused else EXIT_OK

    def handle(self, text: str) -> None:
        if text.startswith(":"):
            named = self._named_command(text)
            if named is None:
                return
            text = named
        matched = self.dialect.match_command(text)
        if matched is None:
            self._raw(text)
            return
        name, params = matched
        effect = COMMAND_EFFECTS[name]
        if effect not in ALLOWED_WITHOUT_EMISSION and not self.allow_emission:
            self._refuse(f"{text!r} is the dialect's {name}, a{'n' if effect == 'emission' else ''} {effect} "
                         "command: the console sends it only with --allow-emission (shutter closed, beam "
                         "dumped, the laser's operator present)")
            return
        self._through_driver(text, name, params, effect)

    def close(self) -> None:
        """The Q-switch off and the port closed, as after every run; recorded like any exchange."""
        if not self.laser.connected:
            return
        self.laser.close()
        self._record(None, "close", {}, "safe", None, None)

    # -- the three ways a line goes out ---------------------------------------------------------

    def _through_driver(self, text: str, name: str, params: dict[str, float], effect: str) -> None:
        result: object = None
        error: BaseException | None = None
        try:
            result = ACTIONS[name](self.laser, params)
        except (DeviceError, ValueError) as exc:
            error = exc
        exchanges = self._record(text, name, params, effect, result, error)
        self._show(exchanges)
        if error is not None:
            self.echo(f"   {type(error).__name__}: {error}")
        elif effect == "query":
            self.echo(f"   {name} -> {json.dumps(result_to_json(result))}")

    def _raw(self, text: str) -> None:
        if not self.allow_emission:
            self._refuse(f"{text!r} is not a command of the dialect {self.dialect.name}: the console cannot tell "
                         "what it does, so it sends it only with --allow-emission (or add it to the dialect)")
            return
        port = self._port
        assert port is not None  # connected
        serial_settings = self.dialect.serial
        eol = serial_settings.reply_eol.encode("ascii")
        received = bytearray()
        error: BaseException | None = None
        try:
            port.reset_input_buffer()
            port.write((text + serial_settings.command_eol).encode("latin-1"))
            deadline_s = time.monotonic() + serial_settings.reply_timeout_s
            while time.monotonic() < deadline_s and len(received) < RAW_MAX_BYTES:
                chunk = port.read(max(1, port.in_waiting))
                received += chunk
                if chunk and eol in received[-(len(chunk) + len(eol) - 1):]:  # a line ended just now
                    deadline_s = time.monotonic() + RAW_SETTLE_S
        except Exception as exc:  # pyserial raises OSError, termios.error and more by platform
            error = DeviceError(f"laser on {self.target.label}: port failed: {exc!r}")
        exchanges = port.take_exchanges()
        if error is None and not any(exchange.reply for exchange in exchanges):
            error = DeviceTimeout(f"laser on {self.target.label}: no complete reply line within "
                                  f"{serial_settings.reply_timeout_s} s")
        result = {"lines": [line for exchange in exchanges for line in exchange.reply]}
        if self.writer is not None:
            self.writer.add(text, "raw", {}, "unknown", exchanges, result, error)
        self._show(exchanges)
        if error is not None:
            self.echo(f"   {error}")

    def _named_command(self, text: str) -> str | None:
        """`:NAME [VALUE]` as the dialect's wire line, or None after saying what is wrong."""
        parts = text[1:].split()
        if not parts or parts[0] == "help":
            self.echo(help_text(self.dialect, self.allow_emission))
            return None
        name, values = parts[0], parts[1:]
        if name not in COMMAND_PARAMS:
            self.echo(f"no command {name!r} in the dialect; :help lists them")
            return None
        needed = sorted(COMMAND_PARAMS[name])
        if len(values) != len(needed):
            self.echo(f":{name} takes {' '.join(needed) or 'no value'}")
            return None
        try:
            params = {key: float(value) for key, value in zip(needed, values, strict=True)}
        except ValueError:
            self.echo(f":{name}: {values[0]!r} is not a number")
            return None
        return self.dialect.format_command(name, **params).decode("ascii").removesuffix(
            self.dialect.serial.command_eol)

    # -- output ---------------------------------------------------------------------------------

    def _refuse(self, message: str) -> None:
        self.refused += 1
        self.echo(f"refused: {message}")

    def _record(self, text: str | None, action: str, params: dict[str, float], effect: str, result: object,
                error: BaseException | None) -> tuple[Exchange, ...]:
        port = self._port
        exchanges = port.take_exchanges() if port is not None else ()
        if self.writer is not None:
            self.writer.add(text, action, params, effect, exchanges, result, error)
        return exchanges

    def _show(self, exchanges: tuple[Exchange, ...]) -> None:
        for exchange in exchanges:
            self.echo(f">> {exchange.send}")
            for line in exchange.reply:
                self.echo(f"<< {line}")
            if exchange.partial:
                self.echo(f"<< {exchange.partial!r} (no line ending)")


def transcript_header(target: LaserPort, rig: Rig, allow_emission: bool) -> dict[str, Any]:
    return {
        "dialect": dialect_digest(target.dialect),
        "dialect_file": target.dialect_file,
        "rig": rig.name,
        "port": target.label,
        "simulated": target.simulated,
        "recorded": datetime.now(UTC).isoformat(timespec="seconds"),
        "allow_emission": allow_emission,
    }


def run_session(target: LaserPort, rig: Rig, record: Path | None, allow_emission: bool, stdin: TextIO,
                echo: Callable[[str], None], note: Callable[[str], None]) -> int:
    """The console on `stdin` (a prompt when it is a terminal); the exit code: 0, 1 (the port failed)
    or 2 (a line was refused)."""
    writer = TranscriptWriter(record, transcript_header(target, rig, allow_emission)) if record else None
    interactive = stdin.isatty()
    where = "a simulated laser" if target.simulated else target.label
    note(f"laser console on {where}, dialect {target.dialect.name}{'' if allow_emission else ', read-only'}; "
         ":help lists the commands, Ctrl-D ends")

    def lines() -> Iterator[str]:
        while True:
            if interactive:
                sys.stderr.write("laser> ")
                sys.stderr.flush()
            line = stdin.readline()
            if not line:
                return
            yield line

    try:
        return LaserConsole(target, allow_emission=allow_emission, writer=writer, echo=echo).run(lines())
    finally:
        if writer is not None:
            writer.close()
            note(f"transcript: {record}")
