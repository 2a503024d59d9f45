"""`hil recover`: rewrite a torn MCAP (a killed process, a power cut) into a complete file.

The writer closes a chunk every few hundred kilobytes, so everything up to the last complete
chunk is on disk; only the summary and index at the end are missing. Reading the file as a
stream up to the first damaged record and writing those records again gives a file every reader
accepts, missing at most the last chunk (well under a second of a 10 Hz run).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from hil.recording.writer import DEFAULT_CHUNK_BYTES


@dataclass(frozen=True)
class RecoveryResult:
    out_path: Path
    messages: int
    last_log_time_ns: int | None
    torn: bool                # the input ended inside a record (it needed recovering)
    error: str | None         # what stopped the read, for the operator


def recover(path: Path, out_path: Path | None = None) -> RecoveryResult:
    path = Path(path)
    out_path = Path(out_path) if out_path else path.with_name(path.stem + ".recovered.mcap")
    if out_path.resolve() == path.resolve():
        raise ValueError("the recovered file must not overwrite the original")
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    messages = 0
    last_log: int | None = None
    error: str | None = None
    profile = "ros2"
    with path.open("rb") as src, out_path.open("wb") as dst:
        writer = Writer(dst, chunk_size=DEFAULT_CHUNK_BYTES, compression=CompressionType.ZSTD)
        started = False
        try:
            for record in StreamReader(src, validate_crcs=True).records:
                if not started:
                    profile = getattr(record, "profile", profile)
                    writer.start(profile=profile, library="hil recover")
                    started = True
                if isinstance(record, Schema):
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
                elif isinstance(record, Channel):
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0),
                        dict(record.metadata))
                elif isinstance(record, Message) and record.channel_id in channel_ids:
                    writer.add_message(channel_ids[record.channel_id], record.log_time, record.data,
                                       record.publish_time, record.sequence)
                    messages += 1
                    last_log = record.log_time if last_log is None else max(last_log, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
        except Exception as exc:  # the torn end: whatever the reader trips on, keep what came before
            error = f"{type(exc).__name__}: {exc}"
        if not started:
            writer.start(profile=profile, library="hil recover")
        writer.finish()  # type: ignore[no-untyped-call]
    return RecoveryResult(out_path, messages, last_log, error is not None, error)
