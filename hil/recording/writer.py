"""The MCAP writer: one thread owns the file, a bounded queue in front of it.

Producers never touch the file, so a slow disk slows them down (the queue blocks) instead of
losing data or corrupting chunks. Chunks are small so that a crash loses well under a second of
a 10 Hz run; `close()` always finishes the file (summary, index), on a normal or an aborted exit.
"""

from __future__ import annotations

import queue
import threading
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from hil.recording.schemas import TOPIC_TYPES, ros_type_name, schema_text

# About 0.3 s of channel data at 10 Hz (64 x 1024 int16 frames are 128 KiB each).
DEFAULT_CHUNK_BYTES = 384 * 1024


class RecordingError(Exception):
    """The recording could not be written; the message names the file."""


_STOP = object()


class Recorder:
    """Writes ROS 2 CDR messages and metadata records to one MCAP file from a single thread."""

    def __init__(self, path: Path, chunk_bytes: int = DEFAULT_CHUNK_BYTES, queue_items: int = 4096) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("wb")
        self._writer = Ros2Writer(self._file, chunk_size=chunk_bytes, compression=CompressionType.ZSTD)
        self._schemas: dict[str, Any] = {}
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_items)
        self._error: BaseException | None = None
        self._closed = False
        self.messages_written = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def write(self, topic: str, message: dict[str, Any], log_time_ns: int) -> None:
        """Queue one message for `topic` (its type is fixed by the recording contract)."""
        self._check()
        self._queue.put(("msg", topic, message, log_time_ns))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._check()
        self._queue.put(("meta", name, data, 0))

    def close(self) -> None:
        """Drain the queue and finish the file; safe to call more than once."""
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        try:
            if self._error is None:
                self._writer.finish()  # type: ignore[no-untyped-call]
        finally:
            self._file.close()
        if self._error is not None:
            raise RecordingError(f"{self.path}: {self._error}") from self._error

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check(self) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: recording already closed")
        if self._error is not None:
            raise RecordingError(f"{self.path}: {self._error}") from self._error

    def _schema(self, topic: str) -> Any:
        schema = self._schemas.get(topic)
        if schema is None:
            msg_type = TOPIC_TYPES[topic]
            schema = self._writer.register_msgdef(ros_type_name(msg_type), schema_text(msg_type))
            self._schemas[topic] = schema
        return schema

    def _run(self) -> None:
        sequence: dict[str, int] = {}
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if self._error is not None:
                continue  # keep draining so producers never block on a dead writer
            kind, name, payload, log_time_ns = item
            try:
                if kind == "msg":
                    seq = sequence.get(name, 0)
                    sequence[name] = seq + 1
                    self._writer.write_message(
                        name, self._schema(name), payload, log_time=log_time_ns,
                        publish_time=log_time_ns, sequence=seq,
                    )
                    self.messages_written += 1
                else:
                    self._writer.add_metadata(name, payload)
            except BaseException as exc:  # surfaced to the producer on its next call
                self._error = exc
