"""The Vantage link: wire format, decoder robustness, and the real client against the sim server."""

from __future__ import annotations

import dataclasses
import socket
import struct
import threading
import time
import zlib
from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.interfaces import ChannelFrame, DeviceError, DeviceTimeout, Scanner, ScannerError
from drivers.scanner import wire
from drivers.scanner.vantage import VantageScanner
from sim_backends.scanner import SimVantageServer, damage


def make_frame(
    samples: np.ndarray,
    frame_counter: int = 0,
    pulse_id: int = 0,
    t_ns: int = 0,
) -> ChannelFrame:
    return ChannelFrame(
        samples=samples,
        fs_hz=20.8e6,
        sound_speed_m_s=1540.0,
        element_pitch_m=0.3e-3,
        t0_s=1.5e-6,
        frame_counter=frame_counter,
        pulse_id=pulse_id,
        t_ns=t_ns,
    )


def pattern(n_samples: int, n_channels: int, offset: int = 0) -> np.ndarray:
    i, j = np.meshgrid(np.arange(n_samples), np.arange(n_channels), indexing="ij")
    return ((i * 1000 + j + offset) % 65536 - 32768).astype(np.int16)


def assert_same(a: ChannelFrame, b: ChannelFrame) -> None:
    assert a.samples.dtype == np.int16 and b.samples.dtype == np.int16
    assert a.samples.shape == b.samples.shape
    assert np.array_equal(a.samples, b.samples)
    for name in ("fs_hz", "sound_speed_m_s", "element_pitch_m", "t0_s", "frame_counter", "pulse_id", "t_ns"):
        assert getattr(a, name) == getattr(b, name), name


def render(pulse_id: int, t_ns: int) -> ChannelFrame:
    return make_frame(pattern(64, 8, offset=pulse_id), pulse_id=pulse_id, t_ns=t_ns)


def messages(n: int, n_samples: int = 16, n_channels: int = 4) -> list[tuple[ChannelFrame, bytes]]:
    out = []
    for k in range(n):
        f = make_frame(pattern(n_samples, n_channels, offset=k), frame_counter=k, pulse_id=100 + k, t_ns=k)
        out.append((f, wire.encode_frame(f)))
    return out


# ---------------------------------------------------------------------------------------------
# wire format
# ---------------------------------------------------------------------------------------------


def test_header_is_76_bytes_little_endian() -> None:
    f = make_frame(pattern(3, 2), frame_counter=7, pulse_id=9, t_ns=-5)
    msg = wire.encode_frame(f)
    assert wire.HEADER_LEN == 76
    assert len(msg) == wire.message_len(3, 2) == 76 + 3 * 2 * 2 + 4
    assert msg[:4] == b"HILV"
    assert struct.unpack_from("<HH", msg, 4) == (1, 76)
    assert struct.unpack_from("<QQq", msg, 8) == (7, 9, -5)
    assert struct.unpack_from("<II", msg, wire.OFFSET_N_SAMPLES) == (3, 2)
    assert struct.unpack_from("<d", msg, wire.OFFSET_FS_HZ) == (20.8e6,)
    assert struct.unpack_from("<d", msg, wire.OFFSET_T0_S) == (1.5e-6,)
    assert struct.unpack_from("<I", msg, wire.OFFSET_PAYLOAD_LEN) == (12,)
    assert struct.unpack_from("<I", msg, len(msg) - 4) == (zlib.crc32(msg[:-4]),)


def test_payload_is_column_major() -> None:
    n_samples, n_channels = 30, 7
    samples = np.fromfunction(lambda i, j: i * 1000 + j, (n_samples, n_channels), dtype=np.int64)
    f = make_frame(samples.astype(np.int16))
    msg = wire.encode_frame(f)
    payload = np.frombuffer(msg[wire.HEADER_LEN : -4], dtype="<i2")
    # All samples of element 0 first, then element 1, ... as MATLAB's RcvData(:).
    assert list(payload[:n_samples]) == [i * 1000 for i in range(n_samples)]
    assert payload[n_samples] == 1
    (decoded,) = wire.FrameDecoder().feed(msg)
    assert decoded.samples.shape == (n_samples, n_channels)
    assert all(decoded.samples[i, j] == i * 1000 + j for i in range(n_samples) for j in range(n_channels))
    assert_same(decoded, f)


def test_known_answer_shared_with_the_matlab_self_test() -> None:
    # hilSendFrame('selftest') encodes this frame and checks the same CRC: keep the two in step.
    i, j = np.meshgrid(np.arange(3), np.arange(2), indexing="ij")
    f = make_frame((i * 1000 + j).astype(np.int16), frame_counter=7, pulse_id=9, t_ns=-5)
    msg = wire.encode_frame(f)
    assert len(msg) == 92
    assert struct.unpack("<I", msg[-4:]) == (2244104235,)
    assert zlib.crc32(b"123456789") == 3421780262


def test_round_trip_random_shapes() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        n_samples, n_channels = int(rng.integers(1, 300)), int(rng.integers(1, 70))
        samples = rng.integers(-32768, 32768, size=(n_samples, n_channels)).astype(np.int16)
        samples[0, 0], samples[-1, -1] = -32768, 32767
        f = make_frame(
            samples,
            frame_counter=int(rng.integers(0, 2**63)),
            pulse_id=2**64 - 1,
            t_ns=-(2**63),
        )
        dec = wire.FrameDecoder()
        (decoded,) = dec.feed(wire.encode_frame(f))
        assert_same(decoded, f)
        assert dec.corrupt_count == 0 and dec.buffered_len == 0


def test_non_contiguous_samples_encode_by_value() -> None:
    base = pattern(40, 10)
    f = make_frame(base[::2, 1::3])  # a strided view
    (decoded,) = wire.FrameDecoder().feed(wire.encode_frame(f))
    assert_same(decoded, f)


@pytest.mark.parametrize(
    "samples",
    [np.zeros((4, 2), dtype=np.float32), np.zeros(8, dtype=np.int16), np.zeros((0, 3), dtype=np.int16)],
)
def test_encode_refuses_what_the_decoder_would_reject(samples: np.ndarray) -> None:
    with pytest.raises(ValueError):
        wire.encode_frame(make_frame(samples))


def test_encode_refuses_counter_out_of_range() -> None:
    with pytest.raises(ValueError):
        wire.encode_frame(make_frame(pattern(2, 2), frame_counter=-1))


# ---------------------------------------------------------------------------------------------
# decoder robustness
# ---------------------------------------------------------------------------------------------


def decode_all(stream: bytes, chunk: int | None = None, max_samples: int = wire.DEFAULT_MAX_SAMPLES):
    dec = wire.FrameDecoder(max_samples)
    step = chunk or max(1, len(stream))
    frames = []
    for k in range(0, len(stream), step):
        frames += dec.feed(stream[k : k + step])
    return dec, frames


def test_garbage_before_and_between_frames() -> None:
    ma, mb = (m for _, m in messages(2))
    dec, frames = decode_all(b"\x00garbage HIL" + ma + b"HI" + b"\xff" * 300 + mb)
    assert [f.frame_counter for f in frames] == [0, 1]
    assert dec.corrupt_count == 2
    assert dec.buffered_len == 0


@pytest.mark.parametrize("kind", ["bad_magic", "wrong_length", "truncated"])
def test_damaged_frame_is_skipped_and_counted(kind: str) -> None:
    (_, ma), (_, mb), (c, mc) = messages(3)
    dec, frames = decode_all(ma + damage(mb, kind) + mc)  # type: ignore[arg-type]
    assert [f.frame_counter for f in frames] == [0, 2]
    assert_same(frames[1], c)
    assert dec.corrupt_count == 1


def test_crc_mismatch_is_rejected() -> None:
    ma, mb, mc = (m for _, m in messages(3))
    bad = bytearray(mb)
    bad[wire.HEADER_LEN + 5] ^= 0x01
    dec, frames = decode_all(ma + bytes(bad) + mc)
    assert [f.frame_counter for f in frames] == [0, 2]
    assert dec.corrupt_count == 1
    bad_crc = mb[:-1] + bytes([mb[-1] ^ 0x80])
    dec, frames = decode_all(bad_crc + mc)
    assert [f.frame_counter for f in frames] == [2]
    assert dec.corrupt_count == 1


@pytest.mark.parametrize(
    ("offset", "fmt", "value"),
    [
        (wire.OFFSET_VERSION, "<H", 2),
        (wire.OFFSET_HEADER_LEN, "<H", 80),
        (wire.OFFSET_N_SAMPLES, "<I", 0),
        (wire.OFFSET_N_CHANNELS, "<I", 2**31),
    ],
)
def test_bad_header_fields_are_rejected(offset: int, fmt: str, value: int) -> None:
    ma, mb = (m for _, m in messages(2))
    bad = bytearray(ma)
    struct.pack_into(fmt, bad, offset, value)
    dec, frames = decode_all(bytes(bad) + mb)
    assert [f.frame_counter for f in frames] == [1]
    assert dec.corrupt_count == 1


def test_reject_reasons_name_a_version_mismatch() -> None:
    ma, mb = (m for _, m in messages(2))
    bad = bytearray(ma)
    struct.pack_into("<H", bad, wire.OFFSET_VERSION, 2)
    dec, _ = decode_all(bytes(bad) + b"\x00" * 100 + mb)
    assert dec.reject_reasons == {"wire version 2 (expected 1)": 1}
    dec, _ = decode_all(mb[:-1] + b"\x00" + mb)
    assert dec.reject_reasons == {"crc mismatch": 1}


def test_absurd_size_is_rejected_without_waiting_for_it() -> None:
    big = wire.encode_frame(make_frame(pattern(100, 4)))
    (b, mb) = messages(1)[0]
    dec = wire.FrameDecoder(max_samples=256)
    # Only the header of the oversized frame arrives: a decoder that believed it would wait forever.
    (got,) = dec.feed(big[: wire.HEADER_LEN] + mb)
    assert_same(got, b)
    assert dec.corrupt_count == 1


def test_byte_by_byte_feeding() -> None:
    msgs = messages(3, n_samples=10, n_channels=3)
    stream = b"\x01\x02" + msgs[0][1] + msgs[1][1] + b"zz" + msgs[2][1]
    dec, frames = decode_all(stream, chunk=1)
    assert len(frames) == 3
    for (orig, _), got in zip(msgs, frames, strict=True):
        assert_same(got, orig)
    assert dec.corrupt_count == 2


def test_magic_split_across_feeds() -> None:
    (a, ma) = messages(1)[0]
    dec = wire.FrameDecoder()
    assert dec.feed(b"junk" * 30 + ma[:2]) == []
    assert dec.buffered_len <= 3
    (got,) = dec.feed(ma[2:])
    assert_same(got, a)


FUZZ_MAX_SAMPLES = 4096
FUZZ_MESSAGES = messages(4, n_samples=12, n_channels=3)


def _assert_bounded(dec: wire.FrameDecoder) -> None:
    assert dec.buffered_len < dec.max_message_len


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=4000), chunk=st.integers(1, 600))
def test_fuzz_random_bytes_never_raise(data: bytes, chunk: int) -> None:
    dec = wire.FrameDecoder(FUZZ_MAX_SAMPLES)
    for k in range(0, len(data), chunk):
        dec.feed(data[k : k + chunk])
        _assert_bounded(dec)


@settings(max_examples=200, deadline=None)
@given(
    edits=st.lists(
        st.tuples(
            st.sampled_from(["flip", "insert", "delete"]),
            st.integers(0, 10_000),
            st.binary(min_size=1, max_size=8),
        ),
        max_size=6,
    ),
    chunk=st.integers(1, 300),
    prefix=st.binary(max_size=100),
)
def test_fuzz_mutated_messages_never_raise(
    edits: list[tuple[str, int, bytes]], chunk: int, prefix: bytes
) -> None:
    stream = bytearray(prefix + b"".join(m for _, m in FUZZ_MESSAGES))
    for op, pos, blob in edits:
        pos %= len(stream) + 1
        if op == "flip":
            stream[pos : pos + len(blob)] = bytes(
                x ^ (y or 1) for x, y in zip(stream[pos : pos + len(blob)], blob, strict=False)
            )
        elif op == "insert":
            stream[pos:pos] = blob
        else:
            del stream[pos : pos + len(blob)]
    dec = wire.FrameDecoder(FUZZ_MAX_SAMPLES)
    got: list[ChannelFrame] = []
    for k in range(0, len(stream), chunk):
        got += dec.feed(bytes(stream[k : k + chunk]))
        _assert_bounded(dec)
    originals = {f.frame_counter: f for f, _ in FUZZ_MESSAGES}
    for f in got:  # whatever gets through the CRC is one of the frames that was sent, intact
        assert_same(f, originals[f.frame_counter])
    if not edits:
        assert len(got) == len(FUZZ_MESSAGES)


# ---------------------------------------------------------------------------------------------
# client + simulated Vantage over loopback
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def server() -> Iterator[SimVantageServer]:
    srv = SimVantageServer(render)
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture
def scanners() -> Iterator[list[VantageScanner]]:
    made: list[VantageScanner] = []
    yield made
    for s in made:
        s.close()


def connect(server: SimVantageServer, scanners: list[VantageScanner], **kw: float) -> VantageScanner:
    host, port = server.address
    sc = VantageScanner(host, port, **kw)  # type: ignore[arg-type]
    scanners.append(sc)
    sc.connect()
    assert server.wait_for_client(1.0)
    return sc


def test_frames_arrive_in_order_with_exact_content(server: SimVantageServer, scanners) -> None:
    sc = connect(server, scanners)
    assert isinstance(sc, Scanner)
    for k in range(20):
        server.on_pulse(k, 1_000_000 * k)
    for k in range(20):
        f = sc.next_frame(1.0)
        assert_same(f, dataclasses.replace(render(k, 1_000_000 * k), frame_counter=k))
    st_ = sc.stats()
    assert (st_.frames_received, st_.frames_dropped, st_.frames_corrupt, st_.reconnects) == (20, 0, 0, 0)


def test_counter_gaps_count_as_dropped(server: SimVantageServer, scanners) -> None:
    sc = connect(server, scanners)
    server.on_pulse(0, 0)
    server.frame_counter += 3  # three acquisitions the host never sent
    server.on_pulse(1, 1)
    server.on_pulse(2, 2)
    assert [sc.next_frame(1.0).frame_counter for _ in range(3)] == [0, 4, 5]
    assert sc.stats().frames_dropped == 3


def test_reconnects_after_the_network_drops(server: SimVantageServer, scanners) -> None:
    sc = connect(server, scanners)
    server.on_pulse(0, 0)
    assert sc.next_frame(1.0).frame_counter == 0
    server.drop_client()
    assert server.wait_for_client(1.0)
    server.on_pulse(1, 1)
    f = sc.next_frame(1.0)
    assert (f.frame_counter, f.pulse_id) == (1, 1)
    st_ = sc.stats()
    assert st_.reconnects == 1 and st_.frames_dropped == 0
    assert server.connections_accepted == 2


def test_pulses_while_refused_show_as_dropped(server: SimVantageServer, scanners) -> None:
    sc = connect(server, scanners)
    server.on_pulse(0, 0)
    server.refuse_connections_for(3)
    for k in range(1, 4):
        server.on_pulse(k, k)  # nobody to send to; the counter still advances
    assert server.wait_for_client(1.5)
    server.on_pulse(4, 4)
    assert [sc.next_frame(1.0).frame_counter for _ in range(2)] == [0, 4]
    st_ = sc.stats()
    assert st_.reconnects == 1 and st_.frames_dropped == 3


def test_server_down_beyond_grace_raises_scanner_error(server: SimVantageServer, scanners) -> None:
    sc = connect(server, scanners, reconnect_grace_s=0.3)
    server.on_pulse(0, 0)
    time.sleep(0.05)
    server.stop()
    # A frame that arrived before the failure is still handed out.
    assert sc.next_frame(1.0).frame_counter == 0
    t0 = time.monotonic()
    with pytest.raises(ScannerError, match=f"{server.address[0]}:{server.address[1]}"):
        sc.next_frame(2.0)
    assert time.monotonic() - t0 < 1.0
    with pytest.raises(ScannerError):
        sc.next_frame(0.1)
    assert sc.stats().reconnects == 0


def test_next_frame_times_out(server: SimVantageServer, scanners) -> None:
    sc = connect(server, scanners)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        sc.next_frame(0.12)
    assert 0.1 <= time.monotonic() - t0 < 0.5


@pytest.mark.parametrize("kind", ["bad_magic", "wrong_length", "truncated"])
def test_corrupt_frame_over_the_link(server: SimVantageServer, scanners, kind: str) -> None:
    sc = connect(server, scanners)
    server.on_pulse(0, 0)
    server.corrupt_next(kind)  # type: ignore[arg-type]
    for k in range(1, 4):
        server.on_pulse(k, k)
    assert [sc.next_frame(1.0).frame_counter for _ in range(3)] == [0, 2, 3]
    st_ = sc.stats()
    assert st_.frames_corrupt == 1 and st_.frames_dropped == 1 and st_.reconnects == 0
    assert any(n.startswith("rejected frames:") for n in st_.notes)


def test_slow_consumer_applies_back_pressure_and_loses_nothing(scanners) -> None:
    n_frames, shape = 60, (4096, 128)  # 60 MiB: more than the kernel's socket buffers hold

    def big(pulse_id: int, t_ns: int) -> ChannelFrame:
        samples = np.full(shape, pulse_id, dtype=np.int16)
        samples[-1, -1] = -pulse_id
        return make_frame(samples, pulse_id=pulse_id, t_ns=t_ns)

    srv = SimVantageServer(big)
    srv.start()
    try:
        host, port = srv.address
        sc = VantageScanner(host, port, queue_frames=2)
        scanners.append(sc)
        sc.connect()
        assert srv.wait_for_client(1.0)
        producer = threading.Thread(target=lambda: [srv.on_pulse(k, k) for k in range(n_frames)])
        producer.start()
        time.sleep(0.2)
        # The consumer has not read anything: the sender is held back instead of memory growing.
        assert producer.is_alive() and srv.frames_sent < n_frames
        assert sc._frames.qsize() <= 2
        got = [sc.next_frame(2.0) for _ in range(n_frames)]
        producer.join(2.0)
        assert [f.pulse_id for f in got] == list(range(n_frames))
        assert all(f.samples[0, 0] == k and f.samples[-1, -1] == -k for k, f in enumerate(got))
        assert sc.stats().frames_dropped == 0
    finally:
        srv.stop()


def test_connect_failure_names_the_address() -> None:
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nothing listens there now
    sc = VantageScanner("127.0.0.1", port, connect_timeout_s=0.5)
    with pytest.raises(DeviceError, match=f"127.0.0.1:{port}"):
        sc.connect()
    sc.close()


def test_close_is_idempotent_and_joins(server: SimVantageServer, scanners) -> None:
    sc = connect(server, scanners)
    thread = sc._thread
    sc.close()
    sc.close()
    assert thread is not None and not thread.is_alive()
    with pytest.raises(ScannerError):
        sc.next_frame(0.1)


def test_server_counts_pulses_without_a_client() -> None:
    srv = SimVantageServer(render)
    srv.start()
    srv.on_pulse(0, 0)
    srv.on_pulse(1, 1)
    assert srv.frame_counter == 2 and srv.frames_sent == 0
    srv.stop()
    srv.stop()
