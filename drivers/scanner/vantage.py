"""The real Vantage link: a TCP client of the Vantage host, which runs `matlab/hilSendFrame.m`.

A reader thread owns the socket so that frames keep arriving while the orchestrator is busy, and a
bounded queue sits between it and `next_frame`. When the queue is full the reader stops reading,
the kernel's receive window closes and the Vantage's `write` blocks: a slow consumer slows the
sender down instead of growing this process's memory without bound.

A dropped connection is survived for `reconnect_grace_s` by reconnecting in the background (the
Vantage keeps acquiring; the frames sent while nobody listened show up as gaps in the frame
counter, i.e. dropped frames). Past the grace the stream is declared broken and `next_frame`
raises `ScannerError`, which the orchestrator treats as a fault.

Every connection opens with the sender's hello (wire version 2). `connect` waits for it, so that
a sender of another wire version, or none at all, is named before anything moves; a later hello
that describes other frames than the first (the sequence was changed mid-run) breaks the stream.
"""

from __future__ import annotations

import contextlib
import queue
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Final

from drivers.interfaces import (
    ChannelFrame,
    DeviceError,
    DeviceTimeout,
    ScannerError,
    ScannerMismatch,
    ScannerStats,
)
from drivers.scanner.wire import VERSION, FrameDecoder, SenderHello, UnsupportedSender

_RECV_BYTES: Final = 1 << 16
# How often blocked waits look up to see whether the link was closed or declared broken.
_POLL_S: Final = 0.05
_RECONNECT_INTERVAL_S: Final = 0.05


class VantageScanner:
    """`Scanner` over TCP; see `WIRE.md` for the bytes and the connection rules."""

    def __init__(
        self,
        host: str,
        port: int,
        connect_timeout_s: float = 2.0,
        reconnect_grace_s: float = 2.0,
        queue_frames: int = 64,
        hello_timeout_s: float = 2.0,
        now_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if queue_frames < 1:
            raise ValueError("queue_frames must be at least 1")
        self.host = host
        self.port = port
        self.connect_timeout_s = connect_timeout_s
        self.reconnect_grace_s = reconnect_grace_s
        self.hello_timeout_s = hello_timeout_s
        self._now_ns = now_ns
        self._hello: SenderHello | None = None
        self._hello_offset_ns: int | None = None
        self._unsupported: UnsupportedSender | None = None
        self._hello_seen = threading.Event()
        self._frames: queue.Queue[ChannelFrame] = queue.Queue(maxsize=queue_frames)
        self._decoder = FrameDecoder()
        self._lock = threading.Lock()
        self._stats = ScannerStats()
        self._last_counter: int | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._closed = False
        self._failure: str | None = None  # why the stream is broken, once it is

    @property
    def _where(self) -> str:
        return f"{self.host}:{self.port}"

    # -- Scanner ------------------------------------------------------------------------------

    def connect(self) -> None:
        if self._closed:
            raise DeviceError(f"Vantage scanner at {self._where}: closed; create a new one")
        if self._thread is not None:
            return
        try:
            sock = self._open(self.connect_timeout_s)
        except OSError as exc:
            raise DeviceError(f"Vantage scanner at {self._where}: cannot connect: {exc}") from exc
        self._sock = sock
        self._thread = threading.Thread(target=self._run, name=f"vantage-reader-{self._where}", daemon=True)
        self._thread.start()
        try:
            self._await_hello()
        except DeviceError:
            self.close()
            raise

    @property
    def hello(self) -> SenderHello | None:
        """The sender's hello of the first connection; None before it arrived."""
        return self._hello

    @property
    def hello_clock_offset_ns(self) -> int | None:
        """Sender clock minus this host's clock, from the hello's stamp against its arrival.

        An upper bound of the true offset by the link's one-way delay (well under a millisecond on
        the rig's direct Ethernet), which is what a check of the two clocks needs."""
        return self._hello_offset_ns

    def _await_hello(self) -> None:
        if not self._hello_seen.wait(self.hello_timeout_s):
            raise DeviceTimeout(
                f"Vantage scanner at {self._where}: connected, but no hello within {self.hello_timeout_s:g} s: "
                f"is hilSendFrame.m of wire version {VERSION} running there (hilSendFrame('start'))?"
            )
        if self._unsupported is not None:
            raise ScannerMismatch(
                f"Vantage scanner at {self._where}: the sender speaks wire version "
                f"{self._unsupported.wire_version}, this hil speaks {VERSION}: install the "
                "drivers/scanner/matlab/hilSendFrame.m of this hil on the Vantage host"
            )

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._closing.set()
        with self._lock:
            sock = self._sock
        if sock is not None:
            # Wakes a reader blocked in recv; the reader itself closes the socket.
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        if self._thread is not None:
            self._thread.join()
        elif sock is not None:
            sock.close()

    def next_frame(self, timeout_s: float) -> ChannelFrame:
        if self._thread is None:
            raise ScannerError(f"Vantage scanner at {self._where}: not connected")
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_s = deadline - time.monotonic()
            try:
                # Frames that arrived before a failure are still good: hand them out first.
                return self._frames.get(timeout=max(0.0, min(remaining_s, _POLL_S)))
            except queue.Empty:
                pass
            if self._failure is not None:
                raise ScannerError(self._failure)
            if self._closed:
                raise ScannerError(f"Vantage scanner at {self._where}: closed")
            if remaining_s <= 0:
                raise DeviceTimeout(f"Vantage scanner at {self._where}: no frame within {timeout_s:.3f} s")

    def stats(self) -> ScannerStats:
        with self._lock:
            s = self._stats
            reasons = dict(self._decoder.reject_reasons)  # a copy: the reader updates it unlocked
            notes = list(s.notes)
            if reasons:
                notes.append("rejected frames: " + ", ".join(f"{k} x{n}" for k, n in sorted(reasons.items())))
            return ScannerStats(
                frames_received=s.frames_received,
                frames_dropped=s.frames_dropped,
                frames_corrupt=self._decoder.corrupt_count,
                reconnects=s.reconnects,
                notes=notes,
            )

    # -- reader thread ------------------------------------------------------------------------

    def _open(self, timeout_s: float) -> socket.socket:
        sock = socket.create_connection((self.host, self.port), timeout=timeout_s)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
            # A finite recv timeout lets the reader notice `close` even if shutdown raced it.
            sock.settimeout(_POLL_S * 4)
        except OSError:
            sock.close()
            raise
        return sock

    def _note(self, text: str) -> None:
        with self._lock:
            self._stats.notes.append(text)

    def _run(self) -> None:
        try:
            while not self._closing.is_set():
                with self._lock:
                    sock = self._sock
                if sock is None:
                    if not self._reconnect():
                        return
                    continue
                try:
                    data = sock.recv(_RECV_BYTES)
                except TimeoutError:
                    continue
                except OSError as exc:
                    self._lost(sock, f"receive failed: {exc}")
                    continue
                if not data:
                    self._lost(sock, "closed by the Vantage host")
                    continue
                for message in self._decoder.feed(data):
                    if isinstance(message, ChannelFrame):
                        self._count(message)
                        if not self._put(message):
                            return
                    elif isinstance(message, SenderHello):
                        self._on_hello(message)
                    else:
                        self._unsupported = message
                        self._note(f"sender speaks wire version {message.wire_version} (expected {VERSION})")
                        self._hello_seen.set()
        except Exception as exc:  # a bug here must surface as a fault, not as a silent stall
            self._failure = f"Vantage scanner at {self._where}: reader thread failed: {exc!r}"
            self._note(self._failure)
        finally:
            with self._lock:
                sock, self._sock = self._sock, None
            if sock is not None:
                sock.close()

    def _on_hello(self, hello: SenderHello) -> None:
        first = self._hello
        if first is None:
            self._hello_offset_ns = hello.t_ns - self._now_ns()
            self._hello = hello
            self._hello_seen.set()
            return
        if replace(hello, t_ns=first.t_ns) != first:
            # Frames of another shape or stamped otherwise would be tracked as if nothing changed.
            self._failure = (f"Vantage scanner at {self._where}: the sender changed after a reconnect: "
                             f"{hello.describe()} (first: {first.describe()})")
            self._note(self._failure)

    def _count(self, frame: ChannelFrame) -> None:
        with self._lock:
            self._stats.frames_received += 1
            last = self._last_counter
            if last is not None:
                if frame.frame_counter > last + 1:
                    self._stats.frames_dropped += frame.frame_counter - last - 1
                elif frame.frame_counter <= last:
                    # The sequence was restarted on the Vantage: not a loss, but worth a trace.
                    self._stats.notes.append(f"frame counter went back from {last} to {frame.frame_counter}")
            self._last_counter = frame.frame_counter

    def _put(self, frame: ChannelFrame) -> bool:
        """Block until the consumer makes room (this is the back-pressure); False once closing."""
        while not self._closing.is_set():
            try:
                self._frames.put(frame, timeout=_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def _lost(self, sock: socket.socket, why: str) -> None:
        with self._lock:
            self._sock = None
            # A partial message from the old connection can never be completed; its loss shows as
            # a counter gap, not as corruption.
            self._decoder.reset()
            self._stats.notes.append(f"connection lost: {why}")
        sock.close()

    def _reconnect(self) -> bool:
        """Retry until connected (True) or the grace is spent or the link is closed (False)."""
        started = time.monotonic()
        last_error = "no attempt"
        while not self._closing.is_set():
            remaining_s = self.reconnect_grace_s - (time.monotonic() - started)
            if remaining_s <= 0:
                break
            try:
                sock = self._open(max(_RECONNECT_INTERVAL_S, min(self.connect_timeout_s, remaining_s)))
            except OSError as exc:
                last_error = str(exc)
                self._closing.wait(_RECONNECT_INTERVAL_S)
                continue
            with self._lock:
                self._sock = sock
                self._stats.reconnects += 1
            # close() may have missed this socket; then the caller's `finally` closes it.
            return not self._closing.is_set()
        if not self._closing.is_set():
            message = (
                f"Vantage scanner at {self._where}: connection lost and not re-established within "
                f"{self.reconnect_grace_s:.2f} s (last error: {last_error})"
            )
            self._note(message)
            self._failure = message
        return False
