"""The Vantage frame message: the single definition both ends of the link are written against.

The MATLAB sender (`matlab/hilSendFrame.m`), the simulated Vantage (`sim_backends.scanner`) and the
real client (`vantage.py`) must agree byte for byte; keeping the layout here, and the prose in
`WIRE.md`, means a change is made once and the tests catch the other ends.

A message is a fixed little-endian header, the int16 payload in MATLAB's column-major order, and a
CRC32 of both. The decoder is incremental and never raises on input, because it sits behind a TCP
socket whose contents a buggy sender or a torn connection can make arbitrary: it resynchronises on
the magic, rejects what does not check out, and counts the rejects for the scanner's stats.
"""

from __future__ import annotations

import struct
import zlib
from typing import Final

import numpy as np

from drivers.interfaces import ChannelFrame

MAGIC: Final = b"HILV"
VERSION: Final = 1

# magic, version, header_len, frame_counter, pulse_id, t_ns, n_samples, n_channels,
# fs_hz, sound_speed_m_s, element_pitch_m, t0_s, payload_len
HEADER_STRUCT: Final = struct.Struct("<4sHHQQqIIddddI")
HEADER_LEN: Final = HEADER_STRUCT.size  # 76 bytes
CRC_STRUCT: Final = struct.Struct("<I")
CRC_LEN: Final = CRC_STRUCT.size
BYTES_PER_SAMPLE: Final = 2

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
    """Turns a byte stream into frames, one `feed` at a time, whatever the stream contains.

    Bytes are kept only while they may still belong to a message: at most one maximal message
    (plus the chunk being fed), so memory stays bounded even when the stream is garbage.

    `corrupt_count` counts damage episodes rather than bytes: a run of garbage between two good
    frames is one reject, and so is each candidate message whose CRC does not match. Header
    candidates found while already resynchronising are not counted again, since a stray "HILV"
    inside skipped bytes is part of the same damage.
    """

    def __init__(self, max_samples: int = DEFAULT_MAX_SAMPLES) -> None:
        if max_samples < 1:
            raise ValueError("max_samples must be positive")
        self.max_samples = max_samples
        self.max_message_len = message_len(max_samples, 1)
        self.corrupt_count = 0
        self.frames_decoded = 0
        self.bytes_discarded = 0
        # Why frames were rejected, so that "everything is corrupt" can be told apart from a
        # sender of another wire version; a handful of keys, never unbounded.
        self.reject_reasons: dict[str, int] = {}
        self._buf = bytearray()
        self._in_sync = True
        # Bytes the message at the head of the buffer needs; saves re-parsing the header on every
        # small feed while a large payload trickles in.
        self._need = HEADER_LEN

    @property
    def buffered_len(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[ChannelFrame]:
        self._buf += data
        frames: list[ChannelFrame] = []
        while len(self._buf) >= self._need:
            frame = self._step()
            if frame is not None:
                frames.append(frame)
        return frames

    def reset(self) -> None:
        """Drop any partial message, keeping the counts: after a reconnect the old stream's tail
        can never be completed, and its loss shows as a frame-counter gap, not as corruption."""
        self._buf.clear()
        self._in_sync = True
        self._need = HEADER_LEN

    # -- internals ----------------------------------------------------------------------------

    def _reject(self, reason: str, always_count: bool = False) -> None:
        if self._in_sync or always_count:
            self.corrupt_count += 1
            self.reject_reasons[reason] = self.reject_reasons.get(reason, 0) + 1
        self._in_sync = False

    def _discard(self, n: int) -> None:
        del self._buf[:n]
        self.bytes_discarded += n
        self._need = HEADER_LEN

    def _step(self) -> ChannelFrame | None:
        """Make progress on the head of the buffer; on return `_need` says when to call again."""
        buf = self._buf
        start = buf.find(MAGIC)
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

        (crc_sent,) = CRC_STRUCT.unpack_from(buf, HEADER_LEN + payload_len)
        payload = buf[HEADER_LEN : HEADER_LEN + payload_len]  # a copy, so the buffer can move on
        if zlib.crc32(payload, zlib.crc32(buf[:HEADER_LEN])) != crc_sent:
            # Only one byte is skipped: if this message was truncated, the next message's magic
            # lies inside the bytes it claimed, and resynchronising finds it.
            self._reject("crc mismatch", always_count=True)
            self._discard(1)
            return None

        self._discard(total)
        self._in_sync = True
        self.frames_decoded += 1
        column_major = np.frombuffer(payload, dtype="<i2").reshape(n_channels, n_samples)
        samples = np.ascontiguousarray(column_major.T, dtype=np.int16)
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
