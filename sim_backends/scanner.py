"""A simulated Vantage host: a loopback TCP server speaking the real wire format.

It exists so that CI runs the real `VantageScanner` client, its decoder, reconnect logic and drop
counting, not a stand-in. Frames are produced synchronously in the simulation clock's thread
(`on_pulse`), so their content depends only on virtual time; the socket only carries them. The
send blocks when the client stops reading, which is the back-pressure the real link has too.

Like `hilSendFrame.m`, it opens every connection with its hello, counts its acquisitions itself
(`frame_counter`, +1 per acquisition whether or not a client listens) and forms each frame's
`pulse_id` from that count plus its pulse-id offset; it never learns the laser's own count. So a
skipped callback (`skip_callbacks`), where the Vantage does not count the acquisition, shifts every
later pulse id by one, as on the real rig, and the orchestrator's pairing has to notice.

Faults are injected here, at the bytes, because that is where the real ones happen.
"""

from __future__ import annotations

import contextlib
import dataclasses
import socket
import struct
import threading
import time
from collections.abc import Callable
from typing import Final, Literal

from drivers.interfaces import ChannelFrame
from drivers.scanner import wire

CorruptKind = Literal["bad_magic", "wrong_length", "truncated"]
CORRUPT_KINDS: Final[tuple[CorruptKind, ...]] = ("bad_magic", "wrong_length", "truncated")

_ACCEPT_POLL_S: Final = 0.05


def damage(message: bytes, kind: CorruptKind) -> bytes:
    """`message` damaged the way a faulty sender or link would."""
    if kind == "bad_magic":
        return b"XXXX" + message[len(wire.MAGIC) :]
    if kind == "wrong_length":
        # The header's payload length disagrees with its shape (an off-by-one sample in the sender).
        (payload_len,) = struct.unpack_from("<I", message, wire.OFFSET_PAYLOAD_LEN)
        damaged = bytearray(message)
        struct.pack_into("<I", damaged, wire.OFFSET_PAYLOAD_LEN, payload_len + wire.BYTES_PER_SAMPLE)
        return bytes(damaged)
    if kind == "truncated":
        return message[: len(message) // 2]
    raise ValueError(f"unknown corruption {kind!r}; one of {CORRUPT_KINDS}")


class SimVantageServer:
    """One client at a time; a new connection replaces the old, as a restarted hil would expect."""

    def __init__(
        self,
        render: Callable[[int, int], ChannelFrame],
        host: str = "127.0.0.1",
        port: int = 0,
        send_timeout_s: float = 10.0,
        hello: wire.SenderHello | None = None,
        now_ns: Callable[[], int] = time.time_ns,
        pulse_id_offset: int = 0,
    ) -> None:
        self._render = render
        # The hello's constants; its stamp is taken from `now_ns` (the sender's clock) at each accept.
        self._hello = hello
        self._now_ns = now_ns
        self.pulse_id_offset = pulse_id_offset
        self._host = host
        self._port = port
        # Bounds how long a client that stopped reading (but did not disconnect) can stall the
        # simulation clock; past it the client is dropped like on a real network.
        self._send_timeout_s = send_timeout_s
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()  # one message on the wire at a time
        self._client_ready = threading.Condition(self._lock)
        self._conn: socket.socket | None = None
        self._listener: socket.socket | None = None
        self._accept_thread: threading.Thread | None = None
        self._stop_accepting = threading.Event()
        self._started = False
        self._stopped = False
        self.frame_counter = 0  # the next frame's number; counts every pulse, client or not
        self.frames_sent = 0
        self.connections_accepted = 0
        self._refuse_pulses = 0
        self._corrupt_next: CorruptKind | None = None
        self._skip_pulses = 0
        self._skip_callbacks = 0
        self._bad_header: tuple[int, float] = (0, 0.0)   # frames left, the sound speed their headers say
        self.callbacks_skipped = 0
        self.frames_sent_intact = 0  # what a client can decode: the sim's count of frames in flight

    # -- lifecycle ----------------------------------------------------------------------------

    def start(self) -> None:
        if self._started:
            return
        if self._hello is None:  # a sender describes the frames it makes
            self._hello = wire.hello_for(self._render(0, 0), "sim-vantage", self.pulse_id_offset)
        self._started = True
        self._listen()

    def stop(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        self._unlisten()
        self.drop_client()

    @property
    def address(self) -> tuple[str, int]:
        if not self._started:
            raise RuntimeError("SimVantageServer not started")
        return (self._host, self._port)

    @property
    def client_connected(self) -> bool:
        with self._lock:
            return self._conn is not None

    def wait_for_client(self, timeout_s: float) -> bool:
        """True once a client is connected; for tests that must not send into the void."""
        with self._client_ready:
            return self._client_ready.wait_for(lambda: self._conn is not None, timeout=timeout_s)

    # -- the acquisition ----------------------------------------------------------------------

    def on_pulse(self, pulse_id: int, t_ns: int) -> None:
        """Acquire and send the frame of one laser pulse (called in the sim clock's thread).

        `render` makes the frame of laser pulse `pulse_id` and decides its `t_ns` (so a world can
        give the scanner its own clock offset); the frame counter and the frame's pulse id are the
        server's own count, like the Vantage's.
        """
        with self._lock:
            if self._skip_callbacks > 0:  # the acquisition happened, the callback never ran: not counted
                self._skip_callbacks -= 1
                self.callbacks_skipped += 1
                return
        frame = self._render(pulse_id, t_ns)
        with self._lock:
            counter = self.frame_counter
            self.frame_counter += 1
            if self._refuse_pulses > 0:
                self._refuse_pulses -= 1
                if self._refuse_pulses == 0 and not self._stopped:
                    try:
                        self._listen()
                    except OSError:
                        self._refuse_pulses = 1  # the port is busy: try again at the next pulse
            conn = self._conn
            if self._skip_pulses > 0:  # the acquisition is lost inside the scanner: a counter gap
                self._skip_pulses -= 1
                conn = None
            kind = self._corrupt_next if conn is not None else None
            if kind is not None:
                self._corrupt_next = None
            header_speed = frame.sound_speed_m_s
            if self._bad_header[0] > 0:
                header_speed = self._bad_header[1]
                self._bad_header = (self._bad_header[0] - 1, header_speed)
        if conn is None:
            return
        message = wire.encode_frame(dataclasses.replace(
            frame, frame_counter=counter, pulse_id=counter + self.pulse_id_offset, sound_speed_m_s=header_speed))
        if kind is not None:
            message = damage(message, kind)
        with self._send_lock:
            try:
                conn.sendall(message)
            except OSError:
                self._discard(conn)
                return
        with self._lock:
            self.frames_sent += 1
            if kind is None:
                self.frames_sent_intact += 1

    # -- faults -------------------------------------------------------------------------------

    def drop_client(self) -> None:
        """Close the current connection, as if the network dropped it."""
        with self._lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            self._close_conn(conn)

    def refuse_connections_for(self, n_pulses: int) -> None:
        """Drop the client and stop listening (connects are refused) for the next `n_pulses` pulses."""
        if n_pulses < 1:
            return
        self._unlisten()
        with self._lock:
            self._refuse_pulses = n_pulses
        self.drop_client()

    def skip_next(self, n_pulses: int) -> None:
        """Lose the next `n_pulses` acquisitions (their frame numbers are used, nothing is sent)."""
        with self._lock:
            self._skip_pulses += max(0, n_pulses)

    def bad_header_speed(self, n_frames: int, sound_speed_m_s: float) -> None:
        """The next `n_frames` frames' headers say `sound_speed_m_s` (NaN, 0, ...): a misconfigured sequence."""
        with self._lock:
            self._bad_header = (max(0, n_frames), sound_speed_m_s)

    def skip_callbacks(self, n_pulses: int) -> None:
        """The next `n_pulses` acquisitions never reach the sender's callback: nothing is sent and
        nothing counted, so the frame counter shows no gap and later pulse ids are `n_pulses` short."""
        with self._lock:
            self._skip_callbacks += max(0, n_pulses)

    @property
    def listening(self) -> bool:
        with self._lock:
            return self._listener is not None and self._refuse_pulses == 0

    def settle(self, timeout_s: float = 5.0) -> None:
        """A sim clock settle hook: once a client has connected, a listening server waits for it to
        come back before virtual time moves on, so a reconnect lands at the same pulse every run."""
        if self.connections_accepted > 0 and not self._stopped and self.listening:
            self.wait_for_client(timeout_s)

    def corrupt_next(self, kind: CorruptKind) -> None:
        """Send the next frame that reaches a client damaged in this way, then carry on normally."""
        if kind not in CORRUPT_KINDS:
            raise ValueError(f"unknown corruption {kind!r}; one of {CORRUPT_KINDS}")
        with self._lock:
            self._corrupt_next = kind

    # -- internals ----------------------------------------------------------------------------

    def _close_conn(self, conn: socket.socket) -> None:
        # Shut down first so a send blocked on back-pressure fails at once and frees the lock.
        with contextlib.suppress(OSError):
            conn.shutdown(socket.SHUT_RDWR)
        with self._send_lock:
            conn.close()

    def _discard(self, conn: socket.socket) -> None:
        """Forget `conn` after a failed send (called with `_send_lock` held)."""
        with self._lock:
            if self._conn is conn:
                self._conn = None
        conn.close()

    def _listen(self) -> None:
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            # The port is reused after `refuse_connections_for`, while old connections sit in TIME_WAIT.
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((self._host, self._port))
            listener.listen(1)
            listener.settimeout(_ACCEPT_POLL_S)
        except OSError:
            listener.close()
            raise
        self._port = listener.getsockname()[1]
        stop = threading.Event()
        thread = threading.Thread(
            target=self._accept_loop, args=(listener, stop), name="sim-vantage-accept", daemon=True
        )
        self._listener, self._stop_accepting, self._accept_thread = listener, stop, thread
        thread.start()

    def _unlisten(self) -> None:
        listener, thread = self._listener, self._accept_thread
        self._listener = self._accept_thread = None
        self._stop_accepting.set()
        if thread is not None and thread is not threading.current_thread():
            thread.join()
        if listener is not None:
            listener.close()

    def _accept_loop(self, listener: socket.socket, stop: threading.Event) -> None:
        while not stop.is_set():
            try:
                conn, _peer = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(self._send_timeout_s)
            assert self._hello is not None  # set in start()
            try:  # the hello goes first on every connection, before any frame can
                conn.sendall(wire.encode_hello(dataclasses.replace(self._hello, t_ns=self._now_ns())))
            except OSError:
                conn.close()
                continue
            with self._lock:
                if stop.is_set():
                    old: socket.socket | None = conn
                else:
                    old, self._conn = self._conn, conn
                    self.connections_accepted += 1
                    self._client_ready.notify_all()
            if old is not None:
                self._close_conn(old)
