"""`hil replay`: a recording's frames played back through the tracking, with another detector or
other thresholds, into a new recording and report.

`RecordedScanner` is a scanner backend (the `drivers.interfaces.Scanner` protocol) that reads
the frames of an MCAP file, from the sim or from the real rig alike. `replay_run` copies every
recorded stream except the tracking (`/detection/detections`, `/tracking/tip`) into a new file,
then re-tracks each frame and writes the new tracking with the original pulse stamps. Replayed
with the same detector and thresholds it reproduces the original `/tracking/tip` byte for byte.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import yaml

from drivers.interfaces import ChannelFrame, DeviceTimeout, ScannerError, ScannerStats
from hil.checksums import sha256_file
from hil.config import ConfigError, Protocol, Rig
from hil.recording.reader import RecordedFrame, iter_decoded, iter_frames, message_count, read_metadata

TRACKING_TOPICS = ("/detection/detections", "/tracking/tip")
PREVIEW_TOPICS = ("/scanner/channel_preview", "/tracking/beamformed")


class RecordedScanner:
    """Plays back `/scanner/channel_data` + `/scanner/frame_info` of a recording as a `Scanner`.

    `next_frame` raises `DeviceTimeout` once the recording is exhausted; `last` is the latest
    frame with its pulse stamp and log time.
    """

    def __init__(self, mcap_path: Path) -> None:
        self.path = Path(mcap_path)
        self._iter: Iterator[RecordedFrame] | None = None
        self._stats = ScannerStats()
        self._last_counter: int | None = None
        self.last: RecordedFrame | None = None

    def connect(self) -> None:
        if not self.path.is_file():
            raise ScannerError(f"{self.path}: no such recording")
        self._iter = self._frames()

    def close(self) -> None:
        if self._iter is not None:
            close = getattr(self._iter, "close", None)
            if close is not None:
                close()
        self._iter = None

    def next_frame(self, timeout_s: float) -> ChannelFrame:
        if self._iter is None:
            raise ScannerError("recorded scanner: not connected")
        try:
            rec = next(self._iter)
        except StopIteration:
            raise DeviceTimeout(f"{self.path}: end of the recording") from None
        counter = rec.frame.frame_counter
        if self._last_counter is not None and counter != self._last_counter + 1:
            self._stats.frames_dropped += max(counter - self._last_counter - 1, 0)
        self._last_counter = counter
        self._stats.frames_received += 1
        self.last = rec
        return rec.frame

    def stats(self) -> ScannerStats:
        return self._stats

    def __iter__(self) -> Iterator[RecordedFrame]:
        while True:
            try:
                self.next_frame(0.0)
            except DeviceTimeout:
                return
            assert self.last is not None
            yield self.last

    def _frames(self) -> Iterator[RecordedFrame]:
        try:
            yield from iter_frames(self.path)
        except ValueError as exc:        # a frame the scanner interface cannot carry
            raise ScannerError(str(exc)) from exc


def recorded_protocol(metadata: dict[str, dict[str, str]], source: Path) -> Protocol:
    """The protocol a recording was made with, from its `hil.run` metadata record."""
    text = metadata.get("hil.run", {}).get("protocol")
    if not text:
        raise ConfigError(f"{source}: no hil.run metadata with the protocol: not a hil recording")
    try:
        return Protocol.model_validate(yaml.safe_load(text))
    except Exception as exc:
        raise ConfigError(f"{source}: the recorded protocol does not load: {exc}") from exc


def recorded_tip_lit_length_mm(metadata: dict[str, dict[str, str]], source: Path) -> float:
    """The recorded rig's `tip_lit_length_mm` (0 for a recording whose rig does not give one)."""
    text = metadata.get("hil.run", {}).get("rig")
    if not text:
        return 0.0
    try:
        return Rig.model_validate(yaml.safe_load(text)).tip_lit_length_mm
    except Exception as exc:
        raise ConfigError(f"{source}: the recorded rig does not load: {exc}") from exc


def _to_dict(obj: Any) -> Any:
    """A decoded ROS 2 message back into the plain-dict shape the writer takes."""
    slots = getattr(obj, "__slots__", None)
    if slots is not None and not isinstance(obj, (bytes, str)):
        return {k: _to_dict(getattr(obj, k)) for k in slots}
    if isinstance(obj, list):
        return [_to_dict(v) for v in obj]
    return obj


def replay_run(source: Path, out_dir: Path, detector: str | None = None,
               validity: dict[str, Any] | None = None,
               progress: Callable[[int, int], None] | None = None, precision: str | None = None) -> dict[str, Any]:
    """Re-track a recording into OUT/recording.mcap (+ report.json, recording.rrd); the report.

    `detector` names a registered detector or a `.pt` / `.pt2` file (default: the recorded one); `validity` overrides
    fields of `tracking.validity` (window_frames, min_score, max_motion_mm). `precision`: the
    learned network's arithmetic; by default the one the run recorded (the recorded detector on
    another machine then computes as the run did), else the protocol's.
    """
    from hil.recording import messages as msg
    from hil.recording.schemas import TOPIC_TYPES
    from hil.recording.writer import Recorder
    from hil.rerun_log import write_rrd_beside
    from hil.scoring import score_recording, write_report
    from hil.tracking.registry import is_detector_file, make_detector
    from hil.tracking.tracker import Tracker

    source = Path(source)
    if not source.is_file():
        raise ConfigError(f"{source}: no such recording")
    metadata = read_metadata(source)
    protocol = recorded_protocol(metadata, source)
    tracking = protocol.tracking
    if detector is not None:
        tracking = tracking.model_copy(update={"detector": detector})
    elif is_detector_file(tracking.detector):
        # the protocol names the program relative to a protocol file the recording does not hold;
        # the run recorded where it was
        tracking = tracking.model_copy(update={"detector": metadata.get("hil.run", {}).get("detector", "")})
    if validity:
        unknown = set(validity) - set(type(tracking.validity).model_fields)
        if unknown:
            raise ConfigError(f"validity: unknown field(s) {', '.join(sorted(unknown))}")
        tracking = tracking.model_copy(update={"validity": tracking.validity.model_validate(
            {**tracking.validity.model_dump(), **validity})})
    recorded_precision = metadata.get("hil.run", {}).get("detector_precision", "")
    if precision is None:
        precision = recorded_precision if detector is None and recorded_precision else tracking.precision
    tracking = tracking.model_copy(update={"precision": precision})
    det = make_detector(tracking.detector, precision=precision,
                        tip_lit_length_m=1e-3 * recorded_tip_lit_length_mm(metadata, source))
    out_dir = Path(out_dir)
    mcap_path = out_dir / "recording.mcap"
    if mcap_path.exists():
        raise ConfigError(f"{mcap_path}: already exists; choose another --out (nothing is overwritten)")
    out_dir.mkdir(parents=True, exist_ok=True)

    recorder = Recorder(mcap_path)
    try:
        run_meta = dict(metadata.get("hil.run", {}))
        run_meta.update(detector=det.name, model_checksum=str(getattr(det, "checksum", "")),
                        detector_precision=str(getattr(det, "precision", "")))
        recorder.add_metadata("hil.run", run_meta)
        for name, data in metadata.items():
            if name != "hil.run":
                recorder.add_metadata(name, data)
        recorder.add_metadata("hil.replay", {
            "source": str(source.resolve()), "source_sha256": sha256_file(source),
            "source_detector": metadata.get("hil.run", {}).get("detector", ""),
            "tracking": json.dumps(tracking.model_dump()),
        })
        # every recorded stream but the tracking (and the previews, which followed the old tracking)
        skip = set(TRACKING_TOPICS) | set(PREVIEW_TOPICS)
        for m in iter_decoded(source, [t for t in TOPIC_TYPES if t not in skip]):
            recorder.write(m.topic, _to_dict(m.message), m.log_time_ns)
        # the tracking, re-run frame by frame on the recorded frames
        tracker = Tracker(det, tracking)
        scanner = RecordedScanner(source)
        scanner.connect()
        total = message_count(source, "/scanner/channel_data")
        last_counter: int | None = None
        try:
            for k, rec in enumerate(scanner):
                counter = rec.frame.frame_counter
                if last_counter is not None and counter != last_counter + 1:
                    tracker.reset()        # as the acquisition does after a gap
                last_counter = counter
                result = tracker.track(rec.frame)
                t = rec.pulse_t_ns
                recorder.write("/detection/detections",
                               msg.detections(t, counter, result.tip.detector, result.detections, result.chosen),
                               rec.log_time_ns)
                recorder.write("/tracking/tip", msg.tip_estimate(t, result.tip), rec.log_time_ns)
                if progress is not None:
                    progress(k + 1, total)
        finally:
            scanner.close()
    finally:
        recorder.close()
    report = score_recording(mcap_path)
    report.update({"outcome": "complete", "cause": None, "protocol": protocol.name, "replay_of": str(source),
                   "recording": str(mcap_path), "recording_sha256": sha256_file(mcap_path),
                   "tracking": tracking.model_dump()})
    report.update(write_rrd_beside(mcap_path))
    write_report(out_dir / "report.json", report)
    return report

