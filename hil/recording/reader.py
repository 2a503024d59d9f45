"""Reading a recording back: the one module that opens an MCAP file for `hil replay`, the scores,
`hil report` and the Rerun conversion.

Messages are decoded with mcap-ros2-support, the library that wrote them, except the robot's
500 Hz `/tf`: its decoder takes about 90 us a message, 2.6 s for the 30,200 messages of the
default sweep, where reading them as one numpy array takes 0.05-0.07 s (the same stamps and
positions, bit for bit). Every robot message has one layout (one transform, the same frame
names), so only its stamp and its values change from message to message; `_tool_tip_samples`
reads those columns and parses any message of another layout on its own (`_parse_tf`).

Stamps are the header's (`stamp_ns`): the pulse time for the frame, its info, tip, detections
and truth, the robot's sample time for `/tf`.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from drivers.geometry import RigidTransform
from drivers.interfaces import ChannelFrame

__all__ = [
    "ChannelData", "DecodedMessage", "RecordedEvent", "RecordedFrame", "Recording", "TipSeries", "channel_frame",
    "frame_of", "iter_decoded", "iter_frames", "message_count", "nearest_index", "read_metadata", "read_recording",
    "stamp_ns",
]

Float = npt.NDArray[np.float64]
Int64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]

BASE_TO_TOOL_TIP = ("base", "tool_tip")
BASE_TO_PROBE = ("base", "probe")


def stamp_ns(header: Any) -> int:
    """A `std_msgs/Header`'s stamp in nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def read_metadata(path: Path) -> dict[str, dict[str, str]]:
    """The recording's metadata records, by name (`hil.run`, `hil.calibration`, ...)."""
    with Path(path).open("rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


def message_count(path: Path, topic: str) -> int:
    """How many messages the summary counts on `topic` (0 when the file has no statistics)."""
    with Path(path).open("rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        return 0
    ids = [c.id for c in summary.channels.values() if c.topic == topic]
    return sum(summary.statistics.channel_message_counts.get(i, 0) for i in ids)


@dataclass(frozen=True)
class DecodedMessage:
    topic: str
    message: Any            # the decoded ROS 2 message (attributes as in its .msg definition)
    log_time_ns: int        # when the host logged it


def iter_decoded(path: Path, topics: Iterable[str] | None = None) -> Iterator[DecodedMessage]:
    """Every message on `topics` (all when None), decoded, in log-time order."""
    with Path(path).open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
                topics=list(topics) if topics is not None else None, log_time_order=True):
            yield DecodedMessage(channel.topic, decoded, int(message.log_time))


def channel_frame(image: Any, info: Any, source: Path | str = "recording") -> ChannelFrame:
    """The `ChannelFrame` a `/scanner/channel_data` image and its `/scanner/frame_info` recorded."""
    if image.encoding != "16SC1":
        raise ValueError(f"{source}: channel data encoded {image.encoding!r}, expected 16SC1")
    dtype = ">i2" if image.is_bigendian else "<i2"
    samples = np.frombuffer(bytes(image.data), dtype=dtype).reshape(image.height, image.width)
    return frame_of(samples.astype(np.int16), info)


def frame_of(samples: npt.NDArray[np.int16], info: Any) -> ChannelFrame:
    """Channel data (samples x channels) with the acquisition settings of its `/scanner/frame_info`."""
    return ChannelFrame(samples, float(info.fs_hz), float(info.sound_speed_m_s), float(info.element_pitch_m),
                        float(info.t0_s), int(info.frame_counter), int(info.pulse_id), int(info.scanner_stamp_ns))


@dataclass(frozen=True)
class RecordedFrame:
    frame: ChannelFrame
    pulse_t_ns: int           # the recorded header stamp: the laser pulse time
    log_time_ns: int          # when the host received the frame


def iter_frames(path: Path) -> Iterator[RecordedFrame]:
    """The recorded frames in log-time order, each channel-data image paired with its frame info."""
    pending_data: dict[int, tuple[Any, int]] = {}
    pending_info: dict[int, Any] = {}
    for m in iter_decoded(path, ["/scanner/channel_data", "/scanner/frame_info"]):
        t = stamp_ns(m.message.header)
        if m.topic == "/scanner/channel_data":
            pending_data[t] = (m.message, m.log_time_ns)
        else:
            pending_info[t] = m.message
        if t in pending_data and t in pending_info:
            image, log_time = pending_data.pop(t)
            yield RecordedFrame(channel_frame(image, pending_info.pop(t), path), t, log_time)


# ---------------------------------------------------------------------------------------------
# The series of one run
# ---------------------------------------------------------------------------------------------


@dataclass
class TipSeries:
    """`/tracking/tip`, one entry per frame, in stamp order."""

    t_ns: Int64
    frame_sequence: Int64
    detected: Bool
    valid: Bool
    lateral_m: Float
    axial_m: Float
    score: Float
    amplitude: Float
    detector: str             # the first message's
    sound_speed_m_s: Float = field(default_factory=lambda: np.zeros(0))   # the speed each tip was placed with
    # (NaN in recordings made before the field)

    @property
    def lateral_axial_m(self) -> Float:
        return np.stack([self.lateral_m, self.axial_m], axis=1).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass(frozen=True)
class RecordedEvent:
    t_ns: int
    level: str
    code: str
    text: str


@dataclass
class ChannelData:
    """The raw `/scanner/channel_data` payloads (little-endian int16, `shape` = samples x channels)."""

    t_ns: list[int] = field(default_factory=list)
    data: list[bytes] = field(default_factory=list)
    shape: tuple[int, int] = (0, 0)


@dataclass
class Recording:
    """What replay, scoring, the report and the Rerun conversion read of one recording."""

    path: Path
    n_frames: int                                  # /scanner/frame_info messages
    probe_in_base: RigidTransform | None           # /tf_static base -> probe (the pose the run used)
    tool_tip_t_ns: Int64                           # /tf base -> tool_tip, sorted by stamp
    tool_tip_in_base_m: Float                      # (n, 3)
    tips: TipSeries
    truth_t_ns: Int64                              # /sim/truth (simulation only), sorted
    truth_in_probe_m: Float                        # (n, 3)
    events: list[RecordedEvent]
    frame_info: dict[int, Any] = field(default_factory=dict)        # pulse stamp -> FrameInfo
    detections: dict[int, list[Any]] = field(default_factory=dict)  # pulse stamp -> its detections
    chosen: dict[int, int] = field(default_factory=dict)            # pulse stamp -> index of the tip's detection
    channel_data: ChannelData | None = None

    def robot_tip_in_probe_m(self, t_ns: npt.ArrayLike) -> Float:
        """The robot's tool tip in `probe` at the `/tf` sample nearest each time; NaN without poses."""
        t = np.asarray(t_ns, dtype=np.int64)
        if self.probe_in_base is None or len(self.tool_tip_t_ns) < 2 or not len(t):
            return np.full((len(t), 3), np.nan)
        idx = nearest_index(self.tool_tip_t_ns, t)
        return self.probe_in_base.inverse().apply(self.tool_tip_in_base_m[idx])


def nearest_index(t_ref: Int64, t: Int64) -> npt.NDArray[np.intp]:
    """Index into sorted `t_ref` (two samples or more) of the sample nearest each of `t`."""
    i = np.clip(np.searchsorted(t_ref, t), 1, len(t_ref) - 1)
    left_closer = (t - t_ref[i - 1]) <= (t_ref[i] - t)
    return np.where(left_closer, i - 1, i)


_SKIPPED = {"/laser/pulse", "/scanner/channel_preview", "/tracking/beamformed"}


def read_recording(path: Path, *, channel_data: bool = False, detections: bool = False) -> Recording:
    """One pass over the file; the channel data and the detections only when asked (they are the bulk)."""
    path = Path(path)
    frames = ChannelData() if channel_data else None
    info: dict[int, Any] = {}
    dets: dict[int, list[Any]] = {}
    tips: list[tuple[int, int, bool, bool, float, float, float, float, str, float]] = []
    chosen: dict[int, int] = {}
    probe: RigidTransform | None = None
    truth: list[tuple[int, float, float, float]] = []
    events: list[RecordedEvent] = []
    tf_raw: list[bytes] = []
    n_frames = 0
    skipped = set(_SKIPPED)
    if not channel_data:
        skipped.add("/scanner/channel_data")
    if not detections:
        skipped.add("/detection/detections")
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    with path.open("rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            topic = channel.topic
            if topic == "/tf":
                tf_raw.append(message.data)
                continue
            if topic in skipped or schema is None:
                continue
            decoder = decoders.get(channel.id)
            if decoder is None:
                decoder = factory.decoder_for(channel.message_encoding, schema)
                if decoder is None:
                    continue
                decoders[channel.id] = decoder
            msg = decoder(message.data)
            if topic == "/scanner/frame_info":
                n_frames += 1
                info[stamp_ns(msg.header)] = msg
            elif topic == "/tracking/tip":
                tips.append((stamp_ns(msg.header), int(msg.frame_sequence), bool(msg.detected), bool(msg.valid),
                             float(msg.lateral_m), float(msg.axial_m), float(msg.score), float(msg.amplitude),
                             str(msg.detector), float(getattr(msg, "sound_speed_m_s", math.nan))))
            elif topic == "/tf_static":
                for tr in msg.transforms:
                    if (tr.header.frame_id, tr.child_frame_id) == BASE_TO_PROBE:
                        probe = RigidTransform.from_ros(tr.transform.translation, tr.transform.rotation)
            elif topic == "/sim/truth":
                truth.append((stamp_ns(msg.header), msg.point.x, msg.point.y, msg.point.z))
            elif topic == "/events":
                events.append(RecordedEvent(stamp_ns(msg.header), str(msg.level), str(msg.code), str(msg.text)))
            elif topic == "/detection/detections":
                dets[stamp_ns(msg.header)] = list(msg.detections)
                chosen[stamp_ns(msg.header)] = int(getattr(msg, "chosen", -1))
            elif topic == "/scanner/channel_data" and frames is not None:
                frames.t_ns.append(stamp_ns(msg.header))
                frames.data.append(bytes(msg.data))
                frames.shape = (int(msg.height), int(msg.width))
    tf_t, tf_xyz = _tool_tip_samples(tf_raw)
    order = np.argsort(tf_t, kind="stable")
    tips.sort(key=lambda tip: tip[0])
    truth.sort(key=lambda x: x[0])
    events.sort(key=lambda e: e.t_ns)

    def column(i: int, dtype: Any) -> Any:
        return np.asarray([tip[i] for tip in tips], dtype=dtype)

    return Recording(
        path=path, n_frames=n_frames, probe_in_base=probe,
        tool_tip_t_ns=tf_t[order], tool_tip_in_base_m=tf_xyz[order],
        tips=TipSeries(column(0, np.int64), column(1, np.int64), column(2, bool), column(3, bool),
                       column(4, np.float64), column(5, np.float64), column(6, np.float64), column(7, np.float64),
                       tips[0][8] if tips else "", column(9, np.float64)),
        truth_t_ns=np.asarray([t[0] for t in truth], dtype=np.int64),
        truth_in_probe_m=np.asarray([t[1:] for t in truth], dtype=np.float64).reshape(-1, 3),
        events=events, frame_info=info, detections=dets, chosen=chosen, channel_data=frames,
    )


# ---------------------------------------------------------------------------------------------
# /tf, read straight from its CDR bytes
# ---------------------------------------------------------------------------------------------


def _parse_tf(data: bytes) -> Iterator[tuple[int, str, str, tuple[float, ...]]]:
    """A `tf2_msgs/TFMessage` from its CDR bytes: (stamp, parent, child, xyz + xyzw) per transform."""
    little = data[1] in (1, 3)
    e = "<" if little else ">"
    body = memoryview(data)[4:]
    pos = 0

    def align(n: int) -> None:
        nonlocal pos
        pos += (-pos) % n

    def string() -> str:
        nonlocal pos
        align(4)
        (n,) = struct.unpack_from(e + "I", body, pos)
        pos += 4
        text = bytes(body[pos:pos + max(n - 1, 0)]).decode()
        pos += n
        return text

    (count,) = struct.unpack_from(e + "I", body, pos)
    pos += 4
    for _ in range(count):
        align(4)
        sec, nanosec = struct.unpack_from(e + "iI", body, pos)
        pos += 8
        parent = string()
        child = string()
        align(8)
        values = struct.unpack_from(e + "7d", body, pos)
        pos += 56
        yield sec * 1_000_000_000 + nanosec, parent, child, values


def _single_layout(data: bytes) -> int | None:
    """Byte offset of the translation in a one-transform base -> tool_tip message, else None."""
    try:
        parsed = list(_parse_tf(data))
    except (struct.error, UnicodeDecodeError, IndexError):
        return None
    if len(parsed) != 1 or parsed[0][1:3] != BASE_TO_TOOL_TIP:
        return None
    return len(data) - 56


def _tool_tip_samples(raw: list[bytes]) -> tuple[Int64, Float]:
    """Stamps and positions of every base -> tool_tip transform in the /tf messages (unsorted)."""
    t_out: list[Int64] = []
    p_out: list[Float] = []
    rest: list[bytes] = []
    if raw:
        first = raw[0]
        layout = _single_layout(first)
        same = [b for b in raw if len(b) == len(first)] if layout is not None else []
        if layout is not None and same:
            arr = np.frombuffer(b"".join(same), dtype=np.uint8).reshape(len(same), len(first))
            fixed = np.r_[0:8, 16:layout]               # everything but the stamp and the values
            ok = (arr[:, fixed] == arr[0, fixed]).all(axis=1)
            good = arr[ok]
            e = "<" if first[1] in (1, 3) else ">"
            sec = good[:, 8:12].copy().view(e + "i4")[:, 0].astype(np.int64)
            nsec = good[:, 12:16].copy().view(e + "u4")[:, 0].astype(np.int64)
            t_out.append(sec * 1_000_000_000 + nsec)
            p_out.append(good[:, layout:layout + 24].copy().view(e + "f8").astype(np.float64))
            rest = [b for b, keep in zip(same, ok, strict=True) if not keep]
            rest += [b for b in raw if len(b) != len(first)]
        else:
            rest = raw
    pts: list[tuple[int, tuple[float, ...]]] = []
    for b in rest:
        pts += [(t, v[:3]) for t, parent, child, v in _parse_tf(b) if (parent, child) == BASE_TO_TOOL_TIP]
    if pts:
        t_out.append(np.asarray([p[0] for p in pts], dtype=np.int64))
        p_out.append(np.asarray([p[1] for p in pts], dtype=np.float64))
    if not t_out:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    return np.concatenate(t_out), np.concatenate(p_out).reshape(-1, 3)
