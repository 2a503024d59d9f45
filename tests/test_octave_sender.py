"""The MATLAB sender, `drivers/scanner/matlab/hilSendFrame.m`, run as shipped under GNU Octave
(`octave-cli` with the instrument-control package) against the real `VantageScanner`: its self
test, the hello, frames bit-exact (rows and columns picked as hilCfg says), a reconnect of hil, and
the time of one 1024 x 64 frame (CRC32 included) without a JVM."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.scanner import wire
from drivers.scanner.vantage import VantageScanner

ROOT = Path(__file__).resolve().parents[1]
MATLAB_DIR = ROOT / "drivers" / "scanner" / "matlab"
OCTAVE = shutil.which("octave-cli")

# Skipped where Octave is absent; CI sets HIL_REQUIRE_OCTAVE=1, so there a missing Octave fails.
pytestmark = pytest.mark.skipif(OCTAVE is None and not os.environ.get("HIL_REQUIRE_OCTAVE"),
                                reason="octave-cli is not installed (Debian: apt-get install octave "
                                "octave-instrument-control; .ci/run installs both)")

N_ROWS, N_COLUMNS = 1100, 70          # RData as the Vantage hands it over: more than is sent
ROWS = np.arange(21, 21 + 1024)       # hilCfg.rows (1-based), as Receive.startSample:endSample
COLUMNS = np.arange(64, 0, -1)        # hilCfg.columns (1-based), as Trans.Connector: element order
FS_HZ, SOUND_SPEED, PITCH, T0_S, PULSE_ID_OFFSET = 11.88e6, 1540.0, 0.3e-3, 1.25e-6, 1000


def rdata(k: int) -> np.ndarray:
    """The k-th acquisition's RData, computed the same way in the Octave script below."""
    i, j = np.meshgrid(np.arange(N_ROWS), np.arange(N_COLUMNS), indexing="ij")
    x = (i * 31 + j * 7 + k * 13) % 65536 - 32768
    x[0, :], x[-1, :] = -32768, 32767
    return x.astype(np.int16)


def expected_samples(k: int) -> np.ndarray:
    return rdata(k)[np.ix_(ROWS - 1, COLUMNS - 1)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


SCRIPT = textwrap.dedent("""\
    addpath('{matlab_dir}');
    hilSendFrame('selftest');
    hilCfg = struct('port', {port}, 'address', '127.0.0.1', 'writeTimeout_s', 2, ...
                    'rows', {rows_first}:{rows_last}, 'columns', {columns_first}:-1:1, 'fs_hz', {fs}, ...
                    'sound_speed_m_s', {c}, 'element_pitch_m', {pitch}, 't0_s', {t0}, 'pulseIdOffset', {offset});
    hilSendFrame('start');
    fflush(stdout);
    [i, j] = ndgrid(0:{n_rows} - 1, 0:{n_columns} - 1);
    % no acquisition yet: hil connects and gets its hello from 'poll'
    t0 = tic;
    while ~hilSendFrame('poll') && toc(t0) < 20
        pause(0.01);
    end
    k = 0;
    calls = [];
    while ~exist('{stop}', 'file') && toc(t0) < 30
        x = mod(i * 31 + j * 7 + k * 13, 65536) - 32768;
        x(1, :) = -32768;
        x(end, :) = 32767;
        RData = int16(x);
        t = cputime();   % CPU time: what the call costs, however busy the machine is
        hilSendFrame(RData);
        if hilSendFrame('poll')
            calls(end + 1) = cputime() - t;   % a call that encoded and sent a frame
        end
        k = k + 1;
        pause(0.02);
    end
    printf('acquisitions=%d sent_calls=%d median_call_s=%.4f worst_call_s=%.4f\\n', k, numel(calls), ...
           median(calls), max(calls));
    hilSendFrame('close');
    """)


def test_octave_runs_the_sender_against_the_real_client(tmp_path):
    assert OCTAVE is not None, "HIL_REQUIRE_OCTAVE is set but octave-cli is not on PATH"
    port = _free_port()
    stop = tmp_path / "stop"
    script = tmp_path / "sequence.m"
    script.write_text(SCRIPT.format(
        matlab_dir=MATLAB_DIR, port=port, rows_first=ROWS[0], rows_last=ROWS[-1], columns_first=COLUMNS[0],
        fs=repr(FS_HZ), c=repr(SOUND_SPEED), pitch=repr(PITCH), t0=repr(T0_S), offset=PULSE_ID_OFFSET,
        n_rows=N_ROWS, n_columns=N_COLUMNS, stop=stop))
    # the sender uses no Java at all (its CRC32 is vectorised), so this is the -nojvm MATLAB case too
    proc = subprocess.Popen([OCTAVE, "--no-gui", "--norc", str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    scanners: list[VantageScanner] = []
    try:
        first_line = proc.stdout.readline() if proc.stdout else ""
        assert "self test passed" in first_line, first_line
        listening = proc.stdout.readline() if proc.stdout else ""
        assert f"listening on 127.0.0.1:{port}" in listening, listening

        def connect() -> VantageScanner:
            sc = VantageScanner("127.0.0.1", port, connect_timeout_s=5.0, hello_timeout_s=10.0,
                                reconnect_grace_s=0.5)
            scanners.append(sc)
            sc.connect()
            return sc

        def check(sc: VantageScanner, n: int) -> list[int]:
            counters = []
            for _ in range(n):
                f = sc.next_frame(5.0)
                k = f.frame_counter
                assert f.samples.dtype == np.int16 and np.array_equal(f.samples, expected_samples(k)), k
                assert (f.pulse_id, f.fs_hz, f.sound_speed_m_s, f.element_pitch_m, f.t0_s) == (
                    k + PULSE_ID_OFFSET, FS_HZ, SOUND_SPEED, PITCH, T0_S)
                counters.append(k)
            return counters

        a = connect()
        hello = a.hello
        assert hello is not None
        assert (hello.wire_version, hello.sender_version, hello.n_samples, hello.n_channels) == (
            wire.VERSION, "hilSendFrame 2.0", 1024, 64)
        assert (hello.fs_hz, hello.sound_speed_m_s, hello.element_pitch_m, hello.t0_s, hello.pulse_id_offset) == (
            FS_HZ, SOUND_SPEED, PITCH, T0_S, PULSE_ID_OFFSET)
        assert a.hello_clock_offset_ns is not None and abs(a.hello_clock_offset_ns) < 1e9   # the same host's clock
        first = check(a, 4)
        assert first == list(range(first[0], first[0] + 4))
        a.close()   # hil goes away (restarted, say) and comes back: the sender serves the new client
        time.sleep(0.3)
        b = connect()
        assert b.hello is not None and b.hello.n_samples == 1024
        again = check(b, 4)
        assert again[0] > first[-1] + 1   # acquisitions while nobody listened are counted, not sent
        assert b.stats().frames_corrupt == 0 and a.stats().frames_corrupt == 0
        stop.write_text("")
        out, _ = proc.communicate(timeout=20)
    finally:
        for sc in scanners:
            sc.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    m = re.search(r"acquisitions=(\d+) sent_calls=(\d+) median_call_s=([\d.]+) worst_call_s=([\d.]+)", out)
    assert m, out
    # the whole call (encode, CRC32 of 131 KB, write) costs well under the 100 ms between pulses; timed
    # on the calls made while hil listened (a loaded machine runs fewer of them in the test's time)
    assert int(m.group(2)) >= 5 and float(m.group(3)) < 0.05 and float(m.group(4)) < 0.1, out
    assert "hello sent to" in out and "disconnected" in out, out
