"""The laser's serial dialect as data, and the strict parser of its replies.

Opotek does not publish the Phocus command set, so nothing about the wire lives in code: commands,
reply forms, line endings and timeouts come from a YAML table (`opotek_dialect.yaml` beside this
file is the default). The driver and the simulator read the same table, so an edit made in the lab
reaches both.

The reply parser is the one place where bytes from the laser become meaning. It accepts exactly
the three reply forms the table describes and turns anything else into a `DeviceError` that quotes
the line, because on a class 4 laser a misread reply must stop the run rather than be guessed at.
"""

from __future__ import annotations

import enum
import functools
import re
import string
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from drivers.interfaces import DeviceError, LaserState

DEFAULT_DIALECT_PATH = Path(__file__).with_name("opotek_dialect.yaml")

# How many characters of an offending line an error message quotes; a fuzzed megabyte of garbage
# should not become a megabyte of log.
_QUOTE_CHARS = 80

# The parameters each command template must take, and nothing else.
COMMAND_PARAMS: dict[str, frozenset[str]] = {
    "identify": frozenset(),
    "status": frozenset(),
    "set_wavelength": frozenset({"wavelength_nm"}),
    "get_wavelength": frozenset(),
    "set_prf": frozenset({"prf_hz"}),
    "get_prf": frozenset(),
    "arm": frozenset(),
    "disarm": frozenset(),
    "start_emission": frozenset(),
    "stop_emission": frozenset(),
    "energy": frozenset(),
    "fault": frozenset(),
    "clear_fault": frozenset(),
}

CommandEffect = Literal["query", "safe", "setting", "emission"]

# What each command does to the laser, by its role in the driver: a lab's edit of the table
# changes the bytes, never what a command is for, so this is not in the table. `query` reads,
# `safe` moves toward no light (Q-switch off, lamp off), `setting` changes the laser's state
# without light, `emission` starts the flash lamp or the Q-switch. The laser console sends only
# queries and safe commands unless the operator allows emission.
COMMAND_EFFECTS: dict[str, CommandEffect] = {
    "identify": "query",
    "status": "query",
    "set_wavelength": "setting",
    "get_wavelength": "query",
    "set_prf": "setting",
    "get_prf": "query",
    "arm": "emission",
    "disarm": "safe",
    "start_emission": "emission",
    "stop_emission": "safe",
    "energy": "query",
    "fault": "query",
    "clear_fault": "setting",
}

CommandName = Literal[
    "identify",
    "status",
    "set_wavelength",
    "get_wavelength",
    "set_prf",
    "get_prf",
    "arm",
    "disarm",
    "start_emission",
    "stop_emission",
    "energy",
    "fault",
    "clear_fault",
]

# A template's numbers as the simulator reads them back.
_NUMBER_PATTERN = r"[-+]?[0-9]{1,9}(?:\.[0-9]{0,9})?"


class DialectError(ValueError):
    """A dialect file that cannot be used; the message names the file and the field."""


def _printable(text: str) -> bool:
    return all(" " <= ch <= "~" for ch in text)


def _quote(text: str | bytes) -> str:
    shown = text[:_QUOTE_CHARS]
    more = "..." if len(text) > _QUOTE_CHARS else ""
    return f"{shown!r}{more}"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Eol = Literal["\r", "\n", "\r\n"]


class SerialSettings(_Strict):
    baud: int = Field(gt=0, le=4_000_000)
    bytesize: Literal[5, 6, 7, 8] = 8
    parity: Literal["N", "E", "O", "M", "S"] = "N"
    stopbits: float = 1
    encoding: Literal["ascii"] = "ascii"
    command_eol: Eol
    reply_eol: Eol
    reply_timeout_s: float = Field(gt=0.0, le=60.0)
    max_line_bytes: int = Field(default=256, ge=16, le=4096)

    @field_validator("stopbits")
    @classmethod
    def _stopbits(cls, stopbits: float) -> float:
        if stopbits not in (1, 1.5, 2):
            raise ValueError("stopbits must be 1, 1.5 or 2")
        return stopbits


class LaserLimits(_Strict):
    prf_hz: float = Field(gt=0.0, le=1000.0)
    prf_tolerance_hz: float = Field(default=0.05, ge=0.0)
    wavelength_min_nm: float = Field(gt=0.0)
    wavelength_max_nm: float = Field(gt=0.0)
    wavelength_tolerance_nm: float = Field(default=0.5, ge=0.0)

    @model_validator(mode="after")
    def _range_ordered(self) -> LaserLimits:
        if self.wavelength_min_nm >= self.wavelength_max_nm:
            raise ValueError("wavelength_min_nm must be below wavelength_max_nm")
        return self


class Command(_Strict):
    send: str = Field(min_length=1, max_length=128)
    reply: Literal["ok", "fields"]
    keys: tuple[str, ...] = ()
    timeout_s: float | None = Field(default=None, gt=0.0, le=120.0)

    @field_validator("send")
    @classmethod
    def _send_printable(cls, send: str) -> str:
        if not _printable(send):
            raise ValueError(f"command {send!r} must be printable ASCII without line endings")
        return send

    @model_validator(mode="after")
    def _keys_match_reply(self) -> Command:
        if self.reply == "fields" and not self.keys:
            raise ValueError("a 'fields' reply needs the keys it must carry")
        if self.reply == "ok" and self.keys:
            raise ValueError("an 'ok' reply carries no keys")
        return self


class Commands(_Strict):
    identify: Command
    status: Command
    set_wavelength: Command
    get_wavelength: Command
    set_prf: Command
    get_prf: Command
    arm: Command
    disarm: Command
    start_emission: Command
    stop_emission: Command
    energy: Command
    fault: Command
    clear_fault: Command

    @field_validator("*")
    @classmethod
    def _template_params(cls, command: Command, info: ValidationInfo) -> Command:
        assert info.field_name is not None
        expected = COMMAND_PARAMS[info.field_name]
        try:
            names = {name for _, name, _, _ in string.Formatter().parse(command.send) if name is not None}
        except ValueError as exc:
            raise ValueError(f"send template {command.send!r} is not a valid format string: {exc}") from exc
        if names != expected:
            raise ValueError(
                f"send template {command.send!r} takes {sorted(names) or 'no parameters'}, "
                f"it must take {sorted(expected) or 'no parameters'}"
            )
        try:
            command.send.format(**{name: 750.0 for name in expected})
        except (ValueError, IndexError, KeyError) as exc:
            raise ValueError(f"send template {command.send!r} does not format a number: {exc}") from exc
        return command

    def get(self, name: str) -> Command:
        if name not in COMMAND_PARAMS:
            raise KeyError(f"no command {name!r} in the dialect")
        command: Command = getattr(self, name)
        return command


class ReplyFormat(_Strict):
    ok: str = Field(min_length=1, max_length=32)
    error: str
    field_separator: str = Field(min_length=1, max_length=1)
    key_value_separator: str = Field(min_length=1, max_length=1)
    key: str

    @field_validator("ok", "field_separator", "key_value_separator")
    @classmethod
    def _printable(cls, value: str) -> str:
        if not _printable(value):
            raise ValueError(f"{value!r} must be printable ASCII")
        return value

    @field_validator("error")
    @classmethod
    def _error_pattern(cls, pattern: str) -> str:
        compiled = _compile(pattern)
        if "code" not in compiled.groupindex:
            raise ValueError(f"pattern {pattern!r} needs a named group 'code'")
        return pattern

    @field_validator("key")
    @classmethod
    def _key_pattern(cls, pattern: str) -> str:
        _compile(pattern)
        return pattern

    @model_validator(mode="after")
    def _separators_differ(self) -> ReplyFormat:
        if self.field_separator == self.key_value_separator:
            raise ValueError("field_separator and key_value_separator must differ")
        return self


class StatusKeys(_Strict):
    state: str
    wavelength_nm: str
    prf_hz: str
    interlock: str
    fault: str
    energy_mj: str
    firmware: str
    model: str
    trigger: str
    fault_text: str


StateName = Literal["off", "standby", "armed", "emitting", "fault"]


class StatusFormat(_Strict):
    keys: StatusKeys
    states: dict[str, StateName]
    interlock_closed: str
    interlock_open: str
    no_fault: str
    internal_trigger: str

    @field_validator("states")
    @classmethod
    def _states_one_to_one(cls, states: dict[str, StateName]) -> dict[str, StateName]:
        names = list(states.values())
        duplicates = sorted({name for name in names if names.count(name) > 1})
        if duplicates:
            raise ValueError(f"states map more than one wire value to {duplicates}")
        missing = sorted({"standby", "armed", "emitting", "fault"} - set(names))
        if missing:
            raise ValueError(f"states lack a wire value for {missing}")
        return states

    @model_validator(mode="after")
    def _interlock_values_differ(self) -> StatusFormat:
        if self.interlock_closed == self.interlock_open:
            raise ValueError("interlock_closed and interlock_open must differ")
        return self

    def state_from_wire(self, value: str) -> LaserState | None:
        name = self.states.get(value)
        return None if name is None else LaserState(name)

    def state_to_wire(self, state: LaserState) -> str:
        for wire, name in self.states.items():
            if name == state.value:
                return wire
        raise KeyError(f"the dialect has no wire value for {state.value!r}")


class Dialect(_Strict):
    name: str
    version: int = 1
    serial: SerialSettings
    laser: LaserLimits
    commands: Commands
    replies: ReplyFormat
    status: StatusFormat

    @model_validator(mode="after")
    def _replies_carry_what_the_driver_reads(self) -> Dialect:
        keys = self.status.keys
        for name in keys.__class__.model_fields:
            key = getattr(keys, name)
            if not _compile(self.replies.key).fullmatch(key):
                raise ValueError(f"status.keys.{name} = {key!r} does not match replies.key")
        needs = {
            "identify": [keys.firmware],
            "status": [keys.state, keys.wavelength_nm, keys.prf_hz, keys.interlock, keys.fault],
            "get_wavelength": [keys.wavelength_nm],
            "get_prf": [keys.prf_hz, keys.trigger],
            "energy": [keys.energy_mj],
            "fault": [keys.fault, keys.fault_text],
        }
        for command_name, needed in needs.items():
            have = self.commands.get(command_name).keys
            missing = [key for key in needed if key not in have]
            if missing:
                raise ValueError(f"commands.{command_name}.keys lacks {missing}, which the driver reads")
        return self

    def format_command(self, name: str, **params: float) -> bytes:
        """The bytes of one command line, line ending included."""
        command = self.commands.get(name)
        if set(params) != COMMAND_PARAMS[name]:
            raise TypeError(f"command {name!r} takes {sorted(COMMAND_PARAMS[name])}, got {sorted(params)}")
        return (command.send.format(**params) + self.serial.command_eol).encode("ascii")

    def match_command(self, line: str) -> tuple[str, dict[str, float]] | None:
        """Which command a line is, and its parameters: the simulator's reading of the templates."""
        for name in COMMAND_PARAMS:
            match = _template_pattern(self.commands.get(name).send).fullmatch(line)
            if match is not None:
                return name, {key: float(value) for key, value in match.groupdict().items()}
        return None


@functools.lru_cache(maxsize=64)
def _compile(pattern: str) -> re.Pattern[str]:
    try:
        return re.compile(pattern)
    except re.error as exc:
        raise ValueError(f"pattern {pattern!r} is not a valid regular expression: {exc}") from exc


@functools.lru_cache(maxsize=64)
def _template_pattern(template: str) -> re.Pattern[str]:
    parts: list[str] = []
    for literal, name, _, _ in string.Formatter().parse(template):
        parts.append(re.escape(literal))
        if name is not None:
            parts.append(f"(?P<{name}>{_NUMBER_PATTERN})")
    return re.compile("".join(parts))


def _format_validation_error(path: Path, exc: ValidationError) -> str:
    lines = [f"{path}: invalid laser dialect ({exc.error_count()} error(s))"]
    for error in exc.errors():
        loc = ".".join(str(part) for part in error["loc"]) or "(top level)"
        lines.append(f"  {path}: {loc}: {error['msg']}")
    return "\n".join(lines)


def load_dialect(path: str | Path | None = None) -> Dialect:
    """Read a dialect file; `None` is the default table shipped beside this module."""
    path = DEFAULT_DIALECT_PATH if path is None else Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise DialectError(f"{path}: cannot read the laser dialect: {exc.strerror or exc}") from exc
    try:
        data: Any = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        where = ""
        mark = getattr(exc, "problem_mark", None)
        if mark is not None:
            where = f" at line {mark.line + 1}, column {mark.column + 1}"
        raise DialectError(f"{path}: not valid YAML{where}: {exc}") from exc
    if not isinstance(data, dict):
        kind = type(data).__name__
        raise DialectError(f"{path}: a laser dialect is a mapping at the top level, got {kind}")
    try:
        return Dialect.model_validate(data)
    except ValidationError as exc:
        raise DialectError(_format_validation_error(path, exc)) from exc


@functools.lru_cache(maxsize=1)
def default_dialect() -> Dialect:
    return load_dialect(None)


class ReplyKind(enum.Enum):
    OK = "ok"
    ERROR = "error"
    FIELDS = "fields"


@dataclass(frozen=True)
class Reply:
    kind: ReplyKind
    line: str
    fields: Mapping[str, str] = field(default_factory=dict)
    error_code: int | None = None
    error_text: str = ""


def parse_reply(raw: str | bytes, dialect: Dialect | None = None) -> Reply:
    """One reply line as ok, error or fields; anything else is a `DeviceError` quoting the line.

    A trailing reply line ending is allowed, nothing else outside printable ASCII. The length is
    checked before any pattern runs, so arbitrary input costs time linear in its length at most.
    """
    dialect = default_dialect() if dialect is None else dialect
    replies = dialect.replies
    eol = dialect.serial.reply_eol
    limit = dialect.serial.max_line_bytes
    if len(raw) > limit + len(eol):
        raise DeviceError(f"laser reply longer than {limit} bytes: {_quote(raw)}")
    if isinstance(raw, bytes):
        try:
            text = raw.decode("ascii")
        except UnicodeDecodeError:
            raise DeviceError(f"laser reply is not ASCII: {_quote(raw)}") from None
    else:
        text = raw
    if text.endswith(eol):
        text = text[: -len(eol)]
    if not text:
        raise DeviceError("laser sent an empty reply")
    if len(text) > limit:
        raise DeviceError(f"laser reply longer than {limit} bytes: {_quote(text)}")
    if not _printable(text):
        raise DeviceError(f"laser reply has control or non-ASCII characters: {_quote(text)}")

    if text == replies.ok:
        return Reply(ReplyKind.OK, text)

    error = _compile(replies.error).fullmatch(text)
    if error is not None:
        try:
            code = int(error.group("code"))
        except (TypeError, ValueError):
            raise DeviceError(f"laser error reply has no numeric code: {_quote(text)}") from None
        detail = error.groupdict().get("text") or ""
        return Reply(ReplyKind.ERROR, text, error_code=code, error_text=detail)

    key_pattern = _compile(replies.key)
    fields: dict[str, str] = {}
    for part in text.split(replies.field_separator):
        key, separator, value = part.partition(replies.key_value_separator)
        if not separator or key_pattern.fullmatch(key) is None:
            raise DeviceError(f"laser reply is neither ok, error nor {replies.key_value_separator!r} fields: "
                              f"{_quote(text)}")
        if key in fields:
            raise DeviceError(f"laser reply repeats field {key!r}: {_quote(text)}")
        fields[key] = value
    return Reply(ReplyKind.FIELDS, text, fields=fields)
