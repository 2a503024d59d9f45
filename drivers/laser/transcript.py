"""Laser transcripts: what a console session sent the laser and what came back, replayable as a test.

A transcript is a JSON Lines file. Its first line is the header, every other line one entry:

    {"hil_laser_transcript": 1, "dialect": {"name": ..., "version": ..., "sha256": ...},
     "port": "/dev/ttyUSB0", "recorded": "2026-01-05T10:12:00+00:00", "allow_emission": false}
    {"n": 1, "line": "STATUS?", "action": "status", "params": {}, "effect": "query",
     "exchanges": [{"send": "STATUS?", "reply": ["STATE=STBY;WL=750.0;..."], "partial": ""}],
     "result": {"state": "standby", ...}}

`line` is what the operator typed; `action` the driver method that carried it (`raw` for a line
the dialect does not know, sent as it is); `exchanges` every command line the driver wrote, without
the command line ending, with the complete reply lines that came back, without the reply line
ending, and any bytes after the last complete line (`partial`); then the decoded `result`, or an
`error` with its exception type and message. Entries without an exchange are allowed: a refusal is
not recorded, as nothing was sent.

Replaying runs the driver again on every entry against a fake port that answers from the
transcript and fails on the first line the driver writes that the transcript does not have next:
the dialect must format the same bytes, and the driver must read the same result from the
laser's replies. So a lab's first session with the manual becomes a regression test of its
dialect table and of the driver.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.interfaces import DeviceError
from drivers.laser.dialect import Dialect, Reply
from drivers.laser.opotek import OpotekLaser, SerialPort

FORMAT_VERSION = 1
HEADER_KEY = "hil_laser_transcript"


class TranscriptError(ValueError):
    """A transcript file that cannot be read; the message names the file, the line and the field."""


class TranscriptMismatch(AssertionError):
    """The driver wrote a line the transcript does not have next."""


@dataclass(frozen=True)
class Exchange:
    send: str
    reply: tuple[str, ...] = ()
    partial: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"send": self.send, "reply": list(self.reply), "partial": self.partial}


@dataclass(frozen=True)
class Entry:
    n: int
    line: str | None
    action: str
    params: dict[str, float] = field(default_factory=dict)
    effect: str = ""
    exchanges: tuple[Exchange, ...] = ()
    result: Any = None
    error: dict[str, str] | None = None

    def to_json(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "n": self.n,
            "line": self.line,
            "action": self.action,
            "params": self.params,
            "effect": self.effect,
            "exchanges": [exchange.to_json() for exchange in self.exchanges],
        }
        if self.error is not None:
            data["error"] = self.error
        else:
            data["result"] = self.result
        return data


@dataclass(frozen=True)
class Transcript:
    header: dict[str, Any]
    entries: tuple[Entry, ...]


def dialect_digest(dialect: Dialect) -> dict[str, Any]:
    """Name, version and a checksum of the table's content, so a replay can say which table it was."""
    text = json.dumps(dialect.model_dump(mode="json"), sort_keys=True)
    return {"name": dialect.name, "version": dialect.version,
            "sha256": hashlib.sha256(text.encode("utf-8")).hexdigest()}


def result_to_json(value: object) -> Any:
    """A driver method's return value as JSON: dataclasses as objects, enums by value, NaN as "nan"."""
    if isinstance(value, Reply):
        return {"kind": value.kind.value, "fields": dict(value.fields)}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: result_to_json(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, tuple | list):
        return [result_to_json(item) for item in value]
    return value


def error_to_json(exc: BaseException) -> dict[str, str]:
    return {"type": type(exc).__name__, "message": str(exc)}


# -- the laser's actions, by dialect command ------------------------------------------------------

Action = Callable[[OpotekLaser, dict[str, float]], object]

# The driver method that carries each dialect command: what the run itself would call, so a
# transcript exercises the same checks (arm reads the status first, a wavelength is read back).
ACTIONS: dict[str, Action] = {
    "identify": lambda laser, _: laser.identify(),
    "status": lambda laser, _: laser.status(),
    "get_wavelength": lambda laser, _: laser.wavelength_nm(),
    "set_wavelength": lambda laser, p: laser.set_wavelength_nm(p["wavelength_nm"]),
    "get_prf": lambda laser, _: laser.command("get_prf"),
    "set_prf": lambda laser, p: laser.command("set_prf", prf_hz=p["prf_hz"]),
    "arm": lambda laser, _: laser.arm(),
    "disarm": lambda laser, _: laser.disarm(),
    "start_emission": lambda laser, _: laser.start_emission(),
    "stop_emission": lambda laser, _: laser.stop_emission(),
    "energy": lambda laser, _: laser.energy_mj(),
    "fault": lambda laser, _: laser.fault(),
    "clear_fault": lambda laser, _: laser.clear_fault(),
    "close": lambda laser, _: laser.close(),
}


# -- recording ------------------------------------------------------------------------------------


class RecordingPort:
    """A serial port that keeps every line written and every byte read, one exchange per write."""

    def __init__(self, port: SerialPort, dialect: Dialect) -> None:
        self._port = port
        self._command_eol = dialect.serial.command_eol.encode("ascii")
        self._reply_eol = dialect.serial.reply_eol.encode("ascii")
        self._sent: list[bytes] = []
        self._received: list[bytearray] = []

    @property
    def in_waiting(self) -> int:
        return self._port.in_waiting

    def read(self, size: int = 1) -> bytes:
        data = self._port.read(size)
        if data and self._received:
            self._received[-1] += data
        return data

    def write(self, data: bytes, /) -> int | None:
        self._sent.append(bytes(data))
        self._received.append(bytearray())
        return self._port.write(data)

    def reset_input_buffer(self) -> None:
        self._port.reset_input_buffer()

    def close(self) -> None:
        self._port.close()

    def take_exchanges(self) -> tuple[Exchange, ...]:
        """The exchanges since the last call, and forget them."""
        exchanges = []
        for sent, received in zip(self._sent, self._received, strict=True):
            lines = bytes(received).split(self._reply_eol)
            exchanges.append(Exchange(
                send=sent.removesuffix(self._command_eol).decode("latin-1"),
                reply=tuple(line.decode("latin-1") for line in lines[:-1]),
                partial=lines[-1].decode("latin-1"),
            ))
        self._sent.clear()
        self._received.clear()
        return tuple(exchanges)


class TranscriptWriter:
    """Appends entries to a transcript file as they happen, so a session cut short keeps its lines."""

    def __init__(self, path: Path, header: dict[str, Any]) -> None:
        self.path = path
        self._file = path.open("w", encoding="utf-8")
        self._n = 0
        self._write({HEADER_KEY: FORMAT_VERSION, **header})

    def add(self, line: str | None, action: str, params: dict[str, float], effect: str,
            exchanges: tuple[Exchange, ...], result: object = None, error: BaseException | None = None) -> Entry:
        self._n += 1
        entry = Entry(self._n, line, action, dict(params), effect, exchanges,
                      None if error is not None else result_to_json(result),
                      None if error is None else error_to_json(error))
        self._write(entry.to_json())
        return entry

    def close(self) -> None:
        self._file.close()

    def _write(self, data: dict[str, Any]) -> None:
        self._file.write(json.dumps(data, ensure_ascii=True) + "\n")
        self._file.flush()


# -- reading --------------------------------------------------------------------------------------


def _exchange(path: Path, number: int, data: Any) -> Exchange:
    if not isinstance(data, dict) or not isinstance(data.get("send"), str):
        raise TranscriptError(f"{path}: line {number}: each exchange needs a 'send' string")
    reply = data.get("reply", [])
    partial = data.get("partial", "")
    if not isinstance(reply, list) or not all(isinstance(item, str) for item in reply):
        raise TranscriptError(f"{path}: line {number}: an exchange's 'reply' is a list of strings")
    if not isinstance(partial, str):
        raise TranscriptError(f"{path}: line {number}: an exchange's 'partial' is a string")
    return Exchange(data["send"], tuple(reply), partial)


def _entry(path: Path, number: int, data: Any) -> Entry:
    if not isinstance(data, dict):
        raise TranscriptError(f"{path}: line {number}: an entry is a JSON object")
    action = data.get("action")
    if action != "raw" and action not in ACTIONS:
        allowed = ", ".join(["raw", *ACTIONS])
        raise TranscriptError(f"{path}: line {number}: action {action!r} is not one of {allowed}")
    params = data.get("params", {})
    if not isinstance(params, dict) or not all(isinstance(v, int | float) for v in params.values()):
        raise TranscriptError(f"{path}: line {number}: 'params' maps parameter names to numbers")
    exchanges = data.get("exchanges", [])
    if not isinstance(exchanges, list):
        raise TranscriptError(f"{path}: line {number}: 'exchanges' is a list")
    error = data.get("error")
    if error is not None and not (isinstance(error, dict) and isinstance(error.get("type"), str)):
        raise TranscriptError(f"{path}: line {number}: 'error' is an object with a 'type' string")
    line = data.get("line")
    return Entry(
        n=int(data.get("n", number - 1)),
        line=line if isinstance(line, str) else None,
        action=action,
        params={str(k): float(v) for k, v in params.items()},
        effect=str(data.get("effect", "")),
        exchanges=tuple(_exchange(path, number, item) for item in exchanges),
        result=data.get("result"),
        error=error,
    )


def load_transcript(path: str | Path) -> Transcript:
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise TranscriptError(f"{path}: cannot read the transcript: {exc.strerror or exc}") from exc
    records: list[tuple[int, Any]] = []
    for number, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        try:
            records.append((number, json.loads(text)))
        except json.JSONDecodeError as exc:
            raise TranscriptError(f"{path}: line {number}: not JSON: {exc.msg}") from None
    if not records or not isinstance(records[0][1], dict) or records[0][1].get(HEADER_KEY) != FORMAT_VERSION:
        raise TranscriptError(f"{path}: line 1: the header must be an object with \"{HEADER_KEY}\": "
                              f"{FORMAT_VERSION}")
    header: dict[str, Any] = records[0][1]
    return Transcript(header, tuple(_entry(path, number, data) for number, data in records[1:]))


# -- replaying ------------------------------------------------------------------------------------


class ReplayPort:
    """A serial port that answers from recorded exchanges and refuses any other line."""

    def __init__(self, dialect: Dialect) -> None:
        self._command_eol = dialect.serial.command_eol
        self._reply_eol = dialect.serial.reply_eol
        self._expected: list[Exchange] = []
        self._rx = bytearray()
        self._lock = threading.Lock()
        self.mismatch: TranscriptMismatch | None = None
        self.where = ""

    def expect(self, exchanges: Iterable[Exchange], where: str) -> None:
        self._expected = list(exchanges)
        self.where = where
        self.mismatch = None

    @property
    def remaining(self) -> list[Exchange]:
        return list(self._expected)

    @property
    def in_waiting(self) -> int:
        with self._lock:
            return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        with self._lock:
            chunk = bytes(self._rx[:size])
            del self._rx[:size]
        if not chunk:
            time.sleep(0.001)  # as a port's read timeout would; the driver polls its deadline
        return chunk

    def write(self, data: bytes, /) -> int:
        text = data.decode("latin-1")
        if not self._expected:
            self._fail(f"the driver sent {text!r}, the transcript has nothing more here")
        exchange = self._expected[0]
        if text != exchange.send + self._command_eol:
            self._fail(f"the driver sent {text!r}, the transcript has {exchange.send + self._command_eol!r}")
        self._expected.pop(0)
        reply = "".join(line + self._reply_eol for line in exchange.reply) + exchange.partial
        with self._lock:
            self._rx += reply.encode("latin-1")
        return len(data)

    def reset_input_buffer(self) -> None:
        with self._lock:
            self._rx.clear()

    def close(self) -> None:
        pass

    def _fail(self, message: str) -> None:
        # Kept as well as raised: the driver turns port errors into DeviceError, and some paths
        # (a fault's text) survive a DeviceError, so the replay must not rely on the raise alone.
        self.mismatch = TranscriptMismatch(f"{self.where}: {message}")
        raise self.mismatch


@dataclass
class ReplayReport:
    replayed: int = 0
    raw_skipped: int = 0
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures


def replay(transcript: Transcript, dialect: Dialect, *, reply_timeout_s: float = 0.2) -> ReplayReport:
    """Run every entry's action again through `OpotekLaser` on a port answering from the transcript.

    Each entry must make the driver send exactly its recorded lines, in order, all of them, and
    give the recorded result (or an error of the recorded type). `raw` entries (lines the dialect
    does not know) are notes of the session, not driver behaviour: they are counted, not replayed.
    A recorded silence costs `reply_timeout_s` of waiting, the driver's timeout during the replay.
    """
    report = ReplayReport()
    port = ReplayPort(dialect)
    laser = OpotekLaser("transcript", dialect=dialect, timeout_s=reply_timeout_s,
                        serial_factory=lambda *args, **kwargs: port)
    for entry in transcript.entries:
        if entry.action == "raw":
            report.raw_skipped += 1
            continue
        where = f"entry {entry.n} ({entry.line!r}, {entry.action})"
        if not laser.connected:
            laser.connect(handshake=False)
        port.expect(entry.exchanges, where)
        result: object = None
        error: BaseException | None = None
        try:
            result = ACTIONS[entry.action](laser, entry.params)
        except (DeviceError, TranscriptMismatch, ValueError) as exc:
            error = exc
        report.replayed += 1
        if port.mismatch is not None:
            report.failures.append(str(port.mismatch))
            continue
        if port.remaining:
            report.failures.append(f"{where}: the driver sent {len(entry.exchanges) - len(port.remaining)} of the "
                                   f"{len(entry.exchanges)} recorded lines; next recorded: "
                                   f"{port.remaining[0].send!r}")
            continue
        if entry.error is not None:
            if error is None:
                report.failures.append(f"{where}: recorded {entry.error['type']}, the driver now returns "
                                       f"{result_to_json(result)!r}")
            elif type(error).__name__ != entry.error["type"]:
                report.failures.append(f"{where}: recorded {entry.error['type']}, the driver now raises "
                                       f"{type(error).__name__}: {error}")
        elif error is not None:
            report.failures.append(f"{where}: recorded {entry.result!r}, the driver now raises "
                                   f"{type(error).__name__}: {error}")
        elif result_to_json(result) != entry.result:
            report.failures.append(f"{where}: recorded {entry.result!r}, the driver now returns "
                                   f"{result_to_json(result)!r}")
    return report


def iter_sent_lines(transcript: Transcript) -> Iterator[str]:
    """Every line the session sent the laser, in order."""
    for entry in transcript.entries:
        for exchange in entry.exchanges:
            yield exchange.send
