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

from drivers.interfaces import ChannelFrame, DeviceError, DeviceTimeout, Scanner, ScannerError, ScannerMismatch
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
    assert struct.unpack_from("<HH", msg, 4) == (2, 76)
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
    assert struct.unpack("<I", msg[-4:]) == (1808183674,)
    assert zlib.crc32(b"123456789") == 3421780262
    hello = wire.encode_hello(SELFTEST_HELLO)
    assert len(hello) == 100 and hello[:4] == b"HILO"
    assert struct.unpack("<I", hello[-4:]) == (2201775503,)


# hilSendFrame('selftest') encodes this hello too
SELFTEST_HELLO = wire.SenderHello(2, "selftest", 3, 2, 20.8e6, 1540.0, 0.3e-3, 1.5e-6, 4, -5)


def test_hello_layout_and_round_trip() -> None:
    msg = wire.encode_hello(SELFTEST_HELLO)
    assert struct.unpack_from("<4sHH", msg, 0) == (b"HILO", 2, 96)
    assert msg[8:16] == b"selftest" and msg[16:40] == bytes(24)
    assert struct.unpack_from("<IIddddqq", msg, 40) == (3, 2, 20.8e6, 1540.0, 0.3e-3, 1.5e-6, 4, -5)
    assert struct.unpack_from("<I", msg, 96) == (zlib.crc32(msg[:96]),)
    (_, frame_msg), = messages(1)
    dec = wire.FrameDecoder()
    got = dec.feed(msg + frame_msg)
    assert got[0] == SELFTEST_HELLO and isinstance(got[1], ChannelFrame)
    assert dec.hellos_decoded == 1 and dec.corrupt_count == 0


def test_hello_of_another_wire_version_is_named() -> None:
    # a future sender: its hello is longer, but the first 8 bytes and the trailing CRC keep their place
    body = struct.pack("<4sHH", b"HILO", 3, 120) + bytes(112)
    (_, frame_msg), = messages(1)
    dec = wire.FrameDecoder()
    got = dec.feed(body + struct.pack("<I", zlib.crc32(body)) + frame_msg)
    assert got[0] == wire.UnsupportedSender(3) and isinstance(got[1], ChannelFrame)
    assert dec.reject_reasons == {"wire version 3 (expected 2)": 1}


def test_hello_mismatch_names_each_field() -> None:
    expected = {"n_samples": 3, "n_channels": 64, "fs_hz": 20.8e6 * (1 + 1e-9), "sound_speed_m_s": None}
    assert wire.hello_mismatch(SELFTEST_HELLO, expected) == ["n_channels 2 (expected 64)"]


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
        (wire.OFFSET_VERSION, "<H", 1),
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
    struct.pack_into("<H", bad, wire.OFFSET_VERSION, 1)
    dec, _ = decode_all(bytes(bad) + b"\x00" * 100 + mb)
    assert dec.reject_reasons == {"wire version 1 (expected 2)": 1}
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


# ---------------------------------------------------------------------------------------------
# the decoder's promise, as a property: any mix of good messages, consistent-CRC messages of every
# wrong length, hellos of this and other versions and garbage decodes to exactly the good ones
# ---------------------------------------------------------------------------------------------


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<I", zlib.crc32(body))


def _frame_piece(draw, k: int) -> tuple[bytes, object]:
    n_samples, n_channels = draw(st.integers(1, 40)), draw(st.integers(1, 8))
    f = make_frame(pattern(n_samples, n_channels, offset=k), frame_counter=k, pulse_id=k + 1, t_ns=-k)
    return wire.encode_frame(f), f


def _wrong_length_frame(draw, k: int) -> bytes:
    """A header for one shape, a payload of another length, and a CRC that is right for both."""
    n_samples, n_channels = draw(st.integers(1, 40)), draw(st.integers(1, 8))
    declared = n_samples * n_channels * 2
    actual = draw(st.integers(0, declared + 64).filter(lambda n: n != declared))
    # the header's payload_len either follows the shape (the bytes disagree) or the bytes (the shape disagrees)
    payload_len = draw(st.sampled_from([declared, actual]))
    header = wire.HEADER_STRUCT.pack(wire.MAGIC, wire.VERSION, wire.HEADER_LEN, k, k, 0, n_samples, n_channels,
                                     1.0, 1540.0, 3e-4, 0.0, payload_len)
    return _with_crc(header + draw(st.binary(min_size=actual, max_size=actual)))


@st.composite
def wire_streams(draw) -> tuple[list[bytes], list[object]]:
    pieces: list[bytes] = []
    expected: list[object] = []
    for k in range(draw(st.integers(0, 8))):
        kind = draw(st.sampled_from(["frame", "hello", "foreign_hello", "wrong_frame", "wrong_hello", "garbage"]))
        if kind == "frame":
            raw, f = _frame_piece(draw, k)
            pieces.append(raw)
            expected.append(f)
        elif kind == "hello":
            hello = wire.SenderHello(2, draw(st.text("abc-1.", max_size=32)), draw(st.integers(1, 2**32 - 1)),
                                     draw(st.integers(1, 2**32 - 1)), *draw(st.lists(st.floats(allow_nan=False),
                                                                                      min_size=4, max_size=4)),
                                     draw(st.integers(-(2**63), 2**63 - 1)), draw(st.integers(-(2**63), 2**63 - 1)))
            pieces.append(wire.encode_hello(hello))
            expected.append(hello)
        elif kind == "foreign_hello":
            version = draw(st.integers(0, 2**16 - 1).filter(lambda v: v != wire.VERSION))
            hello_len = draw(st.integers(8, 300))
            pieces.append(_with_crc(struct.pack("<4sHH", wire.HELLO_MAGIC, version, hello_len)
                                    + draw(st.binary(min_size=hello_len - 8, max_size=hello_len - 8))))
            expected.append(wire.UnsupportedSender(version))
        elif kind == "wrong_frame":
            pieces.append(_wrong_length_frame(draw, k))
        elif kind == "wrong_hello":
            good = wire.encode_hello(SELFTEST_HELLO)[:-4]
            hello_len = draw(st.integers(0, 300).filter(lambda n: n != wire.HELLO_LEN))
            body = good[:6] + struct.pack("<H", hello_len) + good[8:]
            pieces.append(_with_crc(body[: max(hello_len, 8)] if hello_len < len(body) else
                                    body + bytes(hello_len - len(body))))
        else:
            pieces.append(draw(st.binary(max_size=200).filter(lambda b: b"HIL" not in b)))
    return pieces, expected


@settings(max_examples=300, deadline=None)
@given(stream=wire_streams(), chunk=st.integers(1, 500))
def test_property_decoder_never_raises_and_keeps_exactly_the_good_messages(stream, chunk: int) -> None:
    pieces, expected = stream
    dec = wire.FrameDecoder(FUZZ_MAX_SAMPLES)
    # A message claiming more bytes than it has holds what follows until that many have arrived;
    # on a live link the next acquisitions bring them, here the zeros (no magic) do.
    data = b"".join(pieces) + bytes(dec.max_message_len)
    got: list[object] = []
    for k in range(0, len(data), chunk):
        got += dec.feed(data[k : k + chunk])
        _assert_bounded(dec)
    assert len(got) == len(expected)
    for g, e in zip(got, expected, strict=True):
        if isinstance(e, ChannelFrame):
            assert isinstance(g, ChannelFrame)
            assert_same(g, e)
        else:
            assert g == e


# ---------------------------------------------------------------------------------------------
# the hello at connect
# ---------------------------------------------------------------------------------------------


def _one_shot_server(first_bytes: bytes) -> tuple[socket.socket, threading.Thread]:
    """A listener that sends `first_bytes` to its first client and then keeps it open, silent."""
    listener = socket.create_server(("127.0.0.1", 0))
    held: list[socket.socket] = []

    def serve() -> None:
        conn, _ = listener.accept()
        held.append(conn)
        conn.sendall(first_bytes)
        time.sleep(1.5)
        conn.close()

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return listener, thread


def test_connect_reads_the_hello_and_the_sender_clock(server: SimVantageServer, scanners) -> None:
    sc = connect(server, scanners)
    hello = sc.hello
    assert hello is not None and hello.wire_version == wire.VERSION and hello.sender_version == "sim-vantage"
    assert (hello.n_samples, hello.n_channels, hello.fs_hz) == (64, 8, 20.8e6)
    assert sc.hello_clock_offset_ns is not None and abs(sc.hello_clock_offset_ns) < 1e9


@pytest.mark.parametrize(("first", "error", "match"), [
    (b"", DeviceTimeout, "no hello within 0.3 s"),
    (struct.pack("<4sHH", b"HILO", 3, 8) + struct.pack("<I", zlib.crc32(struct.pack("<4sHH", b"HILO", 3, 8))),
     ScannerMismatch, "wire version 3, this hil speaks 2"),
], ids=["silent", "wire_version_3"])
def test_connect_refuses_a_sender_without_a_hello_of_this_version(first: bytes, error: type, match: str) -> None:
    listener, _thread = _one_shot_server(first)
    host, port = listener.getsockname()
    sc = VantageScanner(host, port, hello_timeout_s=0.3)
    with pytest.raises(error, match=match):
        sc.connect()
    listener.close()


def test_a_changed_sender_after_a_reconnect_breaks_the_stream(scanners) -> None:
    srv = SimVantageServer(render)
    srv.start()
    try:
        sc = connect(srv, scanners)
        assert srv._hello is not None
        srv._hello = dataclasses.replace(srv._hello, n_channels=16)  # the sequence was edited and restarted
        srv.drop_client()
        assert srv.wait_for_client(1.0)
        with pytest.raises(ScannerError, match="sender changed after a reconnect"):
            sc.next_frame(1.0)
    finally:
        srv.stop()
