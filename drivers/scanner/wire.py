"""The Vantage wire messages: the single definition both ends of the link are written against.

The MATLAB sender (`matlab/hilSendFrame.m`), the simulated Vantage (`sim_backends.scanner`) and the
real client (`vantage.py`) must agree byte for byte; keeping the layout here, and the prose in
`WIRE.md`, means a change is made once and the tests catch the other ends.

Two messages travel on the link. A hello opens every connection and says who sends and what: wire
and sender versions, the frame shape and acquisition constants, the pulse-id offset and the
sender's clock, so that a receiver can refuse a sender it was not set up for before anything moves.
A frame follows each acquisition: a fixed little-endian header, the int16 payload in MATLAB's
column-major order, and a CRC32 of both. The decoder is incremental and never raises on input,
because it sits behind a TCP socket whose contents a buggy sender or a torn connection can make
arbitrary: it resynchronises on the magics, rejects what does not check out, and counts the rejects
for the scanner's stats.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from typing import Final

import numpy as np

from drivers.interfaces import ChannelFrame

VERSION: Final = 2
# The one default TCP port of the link, on both sides (hilCfg.port, the rig file's scanner.port).
DEFAULT_PORT: Final = 30100

MAGIC: Final = b"HILV"
# magic, version, header_len, frame_counter, pulse_id, t_ns, n_samples, n_channels,
# fs_hz, sound_speed_m_s, element_pitch_m, t0_s, payload_len
HEADER_STRUCT: Final = struct.Struct("<4sHHQQqIIddddI")
HEADER_LEN: Final = HEADER_STRUCT.size  # 76 bytes
CRC_STRUCT: Final = struct.Struct("<I")
CRC_LEN: Final = CRC_STRUCT.size
BYTES_PER_SAMPLE: Final = 2

HELLO_MAGIC: Final = b"HILO"
# The first 8 bytes of a hello (magic, version, hello_len) keep their place in every wire version,
# so a receiver can name the version of a sender it does not understand instead of guessing.
HELLO_PREFIX: Final = struct.Struct("<4sHH")
# magic, version, hello_len, sender_version, n_samples, n_channels, fs_hz, sound_speed_m_s,
# element_pitch_m, t0_s, pulse_id_offset, t_ns
HELLO_STRUCT: Final = struct.Struct("<4sHH32sIIddddqq")
HELLO_LEN: Final = HELLO_STRUCT.size  # 96 bytes, the CRC32 follows
SENDER_VERSION_LEN: Final = 32
# A hello of another version may be longer; past this its length field is taken as damage.
MAX_HELLO_LEN: Final = 4096

# 16 Mi samples (32 MiB of payload) is far beyond any Vantage acquisition (a P4-2v frame is
# about 64 channels x a few thousand samples) yet small enough that a corrupt length field cannot
# make the decoder hold an unbounded amount of memory while it waits for bytes.
DEFAULT_MAX_SAMPLES: Final = 16 * 1024 * 1024

# Byte offsets of the fields, for the documentation and for tests that damage one on purpose.
OFFSET_VERSION: Final = 4
OFFSET_HEADER_LEN: Final = 6
OFFSET_FRAME_COUNTER: Final = 8
OFFSET_PULSE_ID: Final = 16
OFFSET_T_NS: Final = 24
OFFSET_N_SAMPLES: Final = 32
OFFSET_N_CHANNELS: Final = 36
OFFSET_FS_HZ: Final = 40
OFFSET_SOUND_SPEED: Final = 48
OFFSET_ELEMENT_PITCH: Final = 56
OFFSET_T0_S: Final = 64
OFFSET_PAYLOAD_LEN: Final = 72
HELLO_OFFSET_VERSION: Final = 4
HELLO_OFFSET_LEN: Final = 6
HELLO_OFFSET_N_SAMPLES: Final = 40
HELLO_OFFSET_N_CHANNELS: Final = 44


@dataclass(frozen=True)
class SenderHello:
    """What the sender says about itself at the start of each connection (wire version 2)."""

    wire_version: int
    sender_version: str
    n_samples: int
    n_channels: int
    fs_hz: float
    sound_speed_m_s: float
    element_pitch_m: float
    t0_s: float
    pulse_id_offset: int        # added to the sender's acquisition count to form pulse_id
    t_ns: int                   # the sender's clock when it wrote the hello, ns since the UNIX epoch

    def describe(self) -> str:
        return (f"sender {self.sender_version!r}, wire version {self.wire_version}, "
                f"{self.n_samples} samples x {self.n_channels} channels at {self.fs_hz / 1e6:g} MHz, "
                f"sound speed {self.sound_speed_m_s:g} m/s, pitch {self.element_pitch_m * 1e3:g} mm, "
                f"t0 {self.t0_s * 1e6:g} us, pulse-id offset {self.pulse_id_offset}")


@dataclass(frozen=True)
class UnsupportedSender:
    """A well-formed hello of a wire version this decoder does not speak: the sender is named, not guessed."""

    wire_version: int


WireMessage = ChannelFrame | SenderHello | UnsupportedSender


def encode_hello(hello: SenderHello) -> bytes:
    """The hello message; refuses (ValueError) what the decoder would reject or misread."""
    name = hello.sender_version.encode("ascii", "replace")
    if len(name) > SENDER_VERSION_LEN:
        raise ValueError(f"sender_version is {len(name)} bytes, at most {SENDER_VERSION_LEN}")
    if hello.n_samples < 1 or hello.n_channels < 1:
        raise ValueError(f"empty frame shape {hello.n_samples} x {hello.n_channels}")
    try:
        body = HELLO_STRUCT.pack(
            HELLO_MAGIC, hello.wire_version, HELLO_LEN, name, hello.n_samples, hello.n_channels,
            hello.fs_hz, hello.sound_speed_m_s, hello.element_pitch_m, hello.t0_s,
            hello.pulse_id_offset, hello.t_ns,
        )
    except struct.error as exc:
        raise ValueError(f"hello does not fit the wire layout: {exc}") from exc
    return body + CRC_STRUCT.pack(zlib.crc32(body))


def hello_for(frame: ChannelFrame, sender_version: str, pulse_id_offset: int = 0, t_ns: int = 0) -> SenderHello:
    """The hello a sender of frames like `frame` sends."""
    return SenderHello(VERSION, sender_version, frame.n_samples, frame.n_channels, frame.fs_hz,
                       frame.sound_speed_m_s, frame.element_pitch_m, frame.t0_s, pulse_id_offset, t_ns)


def message_len(n_samples: int, n_channels: int) -> int:
    """Total bytes of one message for a frame of this shape (header + payload + CRC)."""
    return HEADER_LEN + n_samples * n_channels * BYTES_PER_SAMPLE + CRC_LEN


def encode_frame(frame: ChannelFrame, max_samples: int = DEFAULT_MAX_SAMPLES) -> bytes:
    """One wire message for `frame`.

    Refuses (ValueError) what the decoder would reject, so a sender bug shows up at the sender
    rather than as a silent stream of corrupt counts at the receiver.
    """
    samples = frame.samples
    if samples.ndim != 2:
        raise ValueError(f"samples must be 2-D (n_samples, n_channels), got shape {samples.shape}")
    if samples.dtype != np.int16:
        raise ValueError(f"samples must be int16, got {samples.dtype}")
    n_samples, n_channels = (int(n) for n in samples.shape)
    if n_samples < 1 or n_channels < 1:
        raise ValueError(f"empty frame: shape {samples.shape}")
    if n_samples * n_channels > max_samples:
        raise ValueError(f"frame of {n_samples} x {n_channels} exceeds {max_samples} samples")
    # Column-major (all samples of element 1, then element 2, ...) is how MATLAB lays out RcvData.
    payload = samples.astype("<i2", copy=False).tobytes(order="F")
    try:
        header = HEADER_STRUCT.pack(
            MAGIC,
            VERSION,
            HEADER_LEN,
            frame.frame_counter,
            frame.pulse_id,
            frame.t_ns,
            n_samples,
            n_channels,
            frame.fs_hz,
            frame.sound_speed_m_s,
            frame.element_pitch_m,
            frame.t0_s,
            len(payload),
        )
    except struct.error as exc:  # a counter or stamp outside its field's range
        raise ValueError(f"frame does not fit the wire header: {exc}") from exc
    crc = zlib.crc32(payload, zlib.crc32(header))
    return header + payload + CRC_STRUCT.pack(crc)


class FrameDecoder:
    """Turns a byte stream into wire messages, one `feed` at a time, whatever the stream contains.

    `feed` returns frames (`ChannelFrame`), hellos (`SenderHello`) and `UnsupportedSender` for a
    well-formed hello of another wire version. It never raises on input: anything else is counted
    and skipped.

    Bytes are kept only while they may still belong to a message: at most one maximal message
    (plus the chunk being fed), so memory stays bounded even when the stream is garbage.

    `corrupt_count` counts damage episodes rather than bytes: a run of garbage between two good
    messages is one reject, and so is each candidate message whose CRC does not match. Header
    candidates found while already resynchronising are not counted again, since a stray magic
    inside skipped bytes is part of the same damage.
    """

    def __init__(self, max_samples: int = DEFAULT_MAX_SAMPLES) -> None:
        if max_samples < 1:
            raise ValueError("max_samples must be positive")
        self.max_samples = max_samples
        self.max_message_len = max(message_len(max_samples, 1), MAX_HELLO_LEN + CRC_LEN)
        self.corrupt_count = 0
        self.frames_decoded = 0
        self.hellos_decoded = 0
        self.bytes_discarded = 0
        # Why messages were rejected, so that "everything is corrupt" can be told apart from a
        # sender of another wire version; a handful of keys, never unbounded.
        self.reject_reasons: dict[str, int] = {}
        self._buf = bytearray()
        self._in_sync = True
        # Bytes the message at the head of the buffer needs; saves re-parsing the header on every
        # small feed while a large payload trickles in.
        self._need = HELLO_PREFIX.size

    @property
    def buffered_len(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[WireMessage]:
        self._buf += data
        out: list[WireMessage] = []
        while len(self._buf) >= self._need:
            message = self._step()
            if message is not None:
                out.append(message)
        return out

    def reset(self) -> None:
        """Drop any partial message, keeping the counts: after a reconnect the old stream's tail
        can never be completed, and its loss shows as a frame-counter gap, not as corruption."""
        self._buf.clear()
        self._in_sync = True
        self._need = HELLO_PREFIX.size

    # -- internals ----------------------------------------------------------------------------

    def _reject(self, reason: str, always_count: bool = False) -> None:
        if self._in_sync or always_count:
            self.corrupt_count += 1
            self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        self._in_sync = False

    def _discard(self, n: int) -> None:
        del self._buf[:n]
        self.bytes_discarded += n
        self._need = HELLO_PREFIX.size

    def _find_magic(self) -> int:
        hits = [i for i in (self._buf.find(MAGIC), self._buf.find(HELLO_MAGIC)) if i >= 0]
        return min(hits) if hits else -1

    def _step(self) -> WireMessage | None:
        """Make progress on the head of the buffer; on return `_need` says when to call again."""
        buf = self._buf
        start = self._find_magic()
        if start < 0:
            # Keep a tail that could be the start of a magic split across two feeds.
            keep = len(MAGIC) - 1
            if len(buf) > keep:
                self._reject("no magic")
                self._discard(len(buf) - keep)
            self._need = len(buf) + 1
            return None
        if start > 0:
            self._reject("no magic")
            self._discard(start)
            return None
        if bytes(buf[: len(MAGIC)]) == HELLO_MAGIC:
            return self._step_hello()
        return self._step_frame()

    def _crc_ok(self, body_len: int) -> bool:
        """Whether the CRC32 after the first `body_len` bytes matches them; on a mismatch the
        message is counted and one byte skipped: if it was truncated, the next message's magic
        lies inside the bytes it claimed, and resynchronising finds it."""
        buf = self._buf
        (crc_sent,) = CRC_STRUCT.unpack_from(buf, body_len)
        if zlib.crc32(buf[:body_len]) == crc_sent:
            return True
        self._reject("crc mismatch", always_count=True)
        self._discard(1)
        return False

    def _step_hello(self) -> WireMessage | None:
        buf = self._buf
        if len(buf) < HELLO_PREFIX.size:
            self._need = HELLO_PREFIX.size
            return None
        _magic, version, hello_len = HELLO_PREFIX.unpack_from(buf, 0)
        if not HELLO_PREFIX.size <= hello_len <= MAX_HELLO_LEN or (version == VERSION and hello_len != HELLO_LEN):
            self._reject(f"hello length {hello_len} (expected {HELLO_LEN})")
            self._discard(1)
            return None
        total = hello_len + CRC_LEN
        if len(buf) < total:
            self._need = total
            return None
        if not self._crc_ok(hello_len):
            return None
        if version != VERSION:
            self._reject(f"wire version {version} (expected {VERSION})", always_count=True)
            self._discard(total)
            self._in_sync = True
            return UnsupportedSender(version)
        fields = HELLO_STRUCT.unpack_from(buf, 0)
        self._discard(total)
        self._in_sync = True
        self.hellos_decoded += 1
        name = fields[3].split(b"\0", 1)[0].decode("ascii", "replace")
        return SenderHello(version, name, *fields[4:])

    def _step_frame(self) -> ChannelFrame | None:
        buf = self._buf
        if len(buf) < HEADER_LEN:
            self._need = HEADER_LEN
            return None
        (
            _magic,
            version,
            header_len,
            frame_counter,
            pulse_id,
            t_ns,
            n_samples,
            n_channels,
            fs_hz,
            sound_speed_m_s,
            element_pitch_m,
            t0_s,
            payload_len,
        ) = HEADER_STRUCT.unpack_from(buf, 0)
        fault = _header_fault(version, header_len, n_samples, n_channels, payload_len, self.max_samples)
        if fault is not None:
            self._reject(fault)
            self._discard(1)  # step past this magic and look for the next one
            return None

        total = HEADER_LEN + payload_len + CRC_LEN
        if len(buf) < total:
            self._need = total
            return None
        if not self._crc_ok(HEADER_LEN + payload_len):
            return None
        payload = bytes(buf[HEADER_LEN : HEADER_LEN + payload_len])  # a copy, so the buffer can move on
        self._discard(total)
        self._in_sync = True
        samples = _samples(payload, n_samples, n_channels)
        if samples is None:  # unreachable while _header_fault holds; a reject, never an exception
            self._reject("payload length disagrees with shape", always_count=True)
            return None
        self.frames_decoded += 1
        return ChannelFrame(
            samples=samples,
            fs_hz=fs_hz,
            sound_speed_m_s=sound_speed_m_s,
            element_pitch_m=element_pitch_m,
            t0_s=t0_s,
            frame_counter=frame_counter,
            pulse_id=pulse_id,
            t_ns=t_ns,
        )


def _samples(payload: bytes, n_samples: int, n_channels: int) -> np.ndarray | None:
    """The (n_samples, n_channels) int16 array of a column-major payload; None if the sizes disagree."""
    if len(payload) != n_samples * n_channels * BYTES_PER_SAMPLE:
        return None
    column_major = np.frombuffer(payload, dtype="<i2").reshape(n_channels, n_samples)
    return np.ascontiguousarray(column_major.T, dtype=np.int16)


def _header_fault(
    version: int, header_len: int, n_samples: int, n_channels: int, payload_len: int, max_samples: int
) -> str | None:
    """Why a header cannot start a valid message, or None if it can."""
    if version != VERSION:
        return f"wire version {version} (expected {VERSION})"
    if header_len != HEADER_LEN:
        return f"header length {header_len} (expected {HEADER_LEN})"
    if n_samples < 1 or n_channels < 1 or n_samples * n_channels > max_samples:
        return "frame size out of range"
    if payload_len != n_samples * n_channels * BYTES_PER_SAMPLE:
        return "payload length disagrees with shape"
    return None


def hello_mismatch(hello: SenderHello, expected: dict[str, float | int | None]) -> list[str]:
    """What in `hello` differs from `expected` (field name -> value; None: anything goes).

    Floats compare within a relative 1e-6, so a value that went through MATLAB's double
    arithmetic (fs from MHz, pitch from wavelengths) still matches what the lab wrote down.
    """
    problems = []
    for name, want in expected.items():
        if want is None:
            continue
        got = getattr(hello, name)
        if isinstance(want, float) or isinstance(got, float):
            same = math.isclose(float(got), float(want), rel_tol=1e-6, abs_tol=0.0)
        else:
            same = got == want
        if not same:
            problems.append(f"{name} {got!r} (expected {want!r})")
    return problems
