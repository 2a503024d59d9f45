"""Ctrl-C, SIGTERM and SIGKILL on a real `hil run` process (the sim rig, paced to the wall clock)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from hil.cli import app

ROOT = Path(__file__).resolve().parents[1]


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # as a non-interactive shell's background job inherits it


def start_run(tmp_path: Path, sigint_ignored: bool = False) -> tuple[subprocess.Popen, Path]:
    protocol = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    protocol["sweep"].update(cycles=1, length_mm=30.0)
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(protocol))
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil.cli", "run", str(tmp_path / "p.yaml"), "--out", str(out), "--realtime",
         "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        preexec_fn=_ignore_sigint if sigint_ignored else None)
    mcap = out / "recording.mcap"
    deadline = time.monotonic() + 60
    while not mcap.exists():
        assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
        assert time.monotonic() < deadline, "the run never started recording"
        time.sleep(0.02)
    return proc, mcap


@pytest.mark.parametrize(("sig", "inherited_ignored"),
                         [(signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGINT, True)],
                         ids=["SIGINT", "SIGTERM", "SIGINT-inherited-ignored"])
def test_signal_is_a_clean_abort(tmp_path, read_mcap, sig, inherited_ignored):
    proc, mcap = start_run(tmp_path, sigint_ignored=inherited_ignored)
    time.sleep(2.5)  # into the sweep: approach and lead-in take about 1 s
    signalled = time.monotonic()
    proc.send_signal(sig)
    proc.wait(timeout=30)
    exit_s = time.monotonic() - signalled
    out = proc.stdout.read() if proc.stdout else b""
    assert proc.returncode == 1, out.decode()
    # the prompt is back within 1 s of the signal, the recording finished and readable
    assert exit_s <= 1.0, f"the process exited {exit_s:.2f} s after {sig.name}"
    summary = " ".join(out.decode().split())
    assert "rerun not written (interrupted): hil view" in summary
    report = json.loads((mcap.parent / "report.json").read_text())
    assert report["outcome"] == "aborted" and report["rerun_recording"] is None and "rerun_deferred" in report
    assert not (mcap.parent / "recording.rrd").exists()
    rec = read_mcap(mcap)
    evs = [m for _, _, m in rec["/events"]]
    abort = [e for e in evs if e.code == "abort"]
    assert len(abort) == 1 and "interrupted by the operator" in abort[0].text
    assert [e.text.split(" ")[0] for e in evs if e.code == "safe_stop"] == ["stop_emission", "stop_robot",
                                                                            "disarm_laser"]
    pulses = [_stamp(m.header) for _, _, m in rec["/laser/pulse"]]
    assert pulses, "the signal came before any pulse"
    # the clean stop came within 0.5 s of the last pulse taken before the signal (10 Hz)
    assert 0 <= (_stamp(abort[0].header) - pulses[-1]) / 1e9 < 0.5
    if sig == signal.SIGINT and not inherited_ignored:  # the deferred work: `hil view` converts it later
        from hil.cli import _rrd_for

        assert _rrd_for(mcap.parent) == mcap.parent / "recording.rrd" and (mcap.parent / "recording.rrd").is_file()


def test_sigkill_leaves_a_recoverable_recording(tmp_path, read_mcap):
    proc, mcap = start_run(tmp_path)
    time.sleep(3.0)
    proc.kill()
    proc.communicate(timeout=30)
    result = CliRunner().invoke(app, ["recover", str(mcap)])
    assert result.exit_code == 0, result.output
    recovered = mcap.with_name("recording.recovered.mcap")
    rec = read_mcap(recovered)
    start = _stamp(next(m for _, _, m in rec["/events"] if m.code == "run_start").header)
    last_tf = max(_stamp(m.transforms[0].header) for _, _, m in rec["/tf"])
    # 3 s of wall clock were recorded before the kill; at most the last second may be lost
    assert (last_tf - start) / 1e9 > 3.0 - 1.0 - 0.5  # 0.5 s: the process's own start-up before run_start
    assert rec["/scanner/channel_data"], "no frame survived"
