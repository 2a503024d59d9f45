"""Frames pair with trigger-box pulses by time, not by trusting two independent counts; the
scanner's hello is checked before anything moves. Recordings are read back with rosbags."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import run_sim_sweep
from typer.testing import CliRunner

from drivers.interfaces import ChannelFrame, DeviceTimeout, LaserPulse
from hil.cli import app
from hil.config import ConfigError, load_protocol
from hil.pairing import PulsePairing

ROOT = Path(__file__).resolve().parents[1]
cli = CliRunner()
PERIOD_NS = 100_000_000


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def events(rec, code: str) -> list:
    return [m for _, _, m in rec.get("/events", []) if m.code == code]


# ---------------------------------------------------------------------------------------------
# the whole run, on the simulated rig
# ---------------------------------------------------------------------------------------------


def test_a_skipped_vantage_callback_is_caught_and_no_frame_gets_the_wrong_pulse(tmp_path, read_mcap):
    result, mcap = run_sim_sweep(tmp_path, [{"kind": "scanner_skip_callback", "at_s": 1.0, "count": 1}],
                           watchdog={"clock_resync_s": 1.0})
    assert result.exit_code == 0, result.output
    rec = read_mcap(mcap)
    aligned = events(rec, "pulse_ids_aligned")
    assert len(aligned) == 1 and "box pulse id = scanner pulse id +1" in aligned[0].text
    mismatch = events(rec, "pairing_mismatch")
    assert len(mismatch) == 1 and "slipped by +1" in mismatch[0].text, [e.text for e in mismatch]
    infos = [m for _, _, m in rec["/scanner/frame_info"]]
    # every frame is paired, and with the pulse of its own instant: in the simulation the scanner's
    # stamp is the true pulse time (to the box's microsecond), so a neighbour would be 100 ms off
    assert all(i.pulse_paired for i in infos)
    assert all(abs(_stamp(i.header) - i.scanner_stamp_ns) < 1000 for i in infos)
    # the scanner's count fell one behind at the skip; trusting its ids would have shifted every later frame
    offsets = [i.pulse_id - i.scanner_pulse_id for i in infos]
    slip = offsets.index(2)
    assert offsets[:slip] == [1] * slip and offsets[slip:] == [2] * (len(offsets) - slip) and slip > 5
    # a skipped callback leaves no gap in the frame counter, only a pulse without a frame
    counters = [i.frame_counter for i in infos]
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    pulse_ids = [m.pulse_id for _, _, m in rec["/laser/pulse"]]
    assert pulse_ids == [i.pulse_id for i in infos]
    assert pulse_ids[slip] - pulse_ids[slip - 1] == 2
    # the box's clock is measured at connect and again while emitting, and each offset recorded
    syncs = [e.text for e in events(rec, "clock_sync")]
    assert syncs[0].startswith("trigger box clock - host = 123.456 ms at connect")
    assert len(syncs) >= 3 and all("while emitting" in t and "since the last" in t for t in syncs[1:])
    assert events(rec, "scanner_hello") and events(rec, "run_complete")


def test_mismatches_over_the_limit_abort(tmp_path, read_mcap):
    skips = [{"kind": "scanner_skip_callback", "at_s": 0.5 + 0.3 * k, "count": 1} for k in range(4)]
    result, mcap = run_sim_sweep(tmp_path, skips, watchdog={"max_pairing_mismatches": 3})
    assert result.exit_code == 1, result.output
    rec = read_mcap(mcap)
    assert len(events(rec, "pairing_mismatch")) == 4
    (abort,) = events(rec, "abort")
    assert "4 frames did not pair with their trigger pulse, over the protocol's limit (3)" in abort.text
    assert [e.text.split(" ")[0] for e in events(rec, "safe_stop")] == ["stop_emission", "stop_robot", "disarm_laser"]


def test_a_scanner_clock_off_by_more_than_the_tolerance_pairs_nothing(tmp_path, read_mcap):
    # the Vantage host's clock 45 ms behind, no calibrated lag: no box pulse agrees with any frame
    result, mcap = run_sim_sweep(tmp_path, watchdog={"pairing_tolerance_ms": 30, "max_pairing_mismatches": 5},
                           sim_changes={"scanner_lag_ms": 45})
    assert result.exit_code == 1, result.output
    rec = read_mcap(mcap)
    missing = events(rec, "pulse_missing")
    assert len(missing) == 6 and "nearest box pulse" in missing[0].text and "+45.0 ms away" in missing[0].text
    assert all(not m.pulse_paired for _, _, m in rec["/scanner/frame_info"])
    assert "/laser/pulse" not in rec   # a pulse the box did not report is not recorded as one
    assert "check the Vantage host's clock" in events(rec, "abort")[0].text


@pytest.mark.parametrize(("rig_changes", "sim_changes", "message"), [
    ({"scanner_expect": {"n_channels": 128, "fs_hz": 11.88e6}}, {}, "n_channels 64 (expected 128)"),
    ({}, {"sender": {"wire_version": 3}}, "the sender speaks wire version 3, this hil speaks 2"),
], ids=["shape", "wire_version"])
def test_run_refuses_an_unexpected_sender_before_anything_moves(tmp_path, read_mcap, rig_changes, sim_changes,
                                                                 message):
    result, mcap = run_sim_sweep(tmp_path, rig_changes=rig_changes, sim_changes=sim_changes)
    assert result.exit_code == 2, result.output
    assert message in " ".join(result.output.split())
    rec = read_mcap(mcap)
    assert "/laser/pulse" not in rec and "/scanner/frame_info" not in rec
    codes = [m.code for _, _, m in rec["/events"]]
    assert "approach" not in codes and "emission_on" not in codes and codes[-1] == "abort"


def test_pairing_tolerance_must_be_under_half_a_period(tmp_path):
    protocol = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    protocol["watchdog"]["pairing_tolerance_ms"] = 50
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(protocol))
    with pytest.raises(ConfigError, match=r"pairing_tolerance_ms \(50\) must be under half the laser period \(50 ms"):
        load_protocol(tmp_path / "p.yaml")


# ---------------------------------------------------------------------------------------------
# the pairing rule alone
# ---------------------------------------------------------------------------------------------


def _frame(counter: int, scanner_pulse_id: int, t_ns: int) -> ChannelFrame:
    import numpy as np

    return ChannelFrame(np.zeros((2, 2), dtype=np.int16), 1.0, 1540.0, 3e-4, 0.0, counter, scanner_pulse_id, t_ns)


class _Box:
    def __init__(self, pulses: list[LaserPulse]) -> None:
        self.pulses = list(pulses)

    def next_pulse(self, timeout_s: float) -> LaserPulse:
        if not self.pulses:
            raise DeviceTimeout("no pulse")
        return self.pulses.pop(0)


def test_pairing_by_time_survives_lost_frames_and_lost_box_lines():
    box = _Box([LaserPulse(100 + k, k * PERIOD_NS + 7_000) for k in range(10) if k != 6])  # the box missed pulse 106
    pairing = PulsePairing(box.next_pulse, 30_000_000, 0.1)
    kinds = []
    for k in (0, 1, 3, 4, 6, 7):   # frames 2 and 5 lost on the link (counter gaps), 6 has no box line
        outcome = pairing.pair(_frame(k, k, k * PERIOD_NS))
        kinds.append((outcome.kind, None if outcome.pulse is None else outcome.pulse.pulse_id))
    assert kinds == [("aligned", 100), ("paired", 101), ("paired", 103), ("paired", 104), ("missing", None),
                     ("paired", 107)]
    assert pairing.pulses_without_frame == 2   # pulses 102 and 105


# ---------------------------------------------------------------------------------------------
# hil doctor shows the hello and checks the Vantage host's clock
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("sim_changes", "rig_changes", "ready", "text"), [
    ({}, {}, True, "hello: sender 'sim-vantage', wire version 2, 1024 samples x 64 channels at 11.88 MHz"),
    ({"scanner_lag_ms": 40}, {}, False, "Vantage clock - hil clock = -40.0 ms"),
    ({}, {"scanner_expect": {"n_samples": 2048}}, False, "n_samples 1024 (expected 2048)"),
], ids=["ready", "clock_off", "unexpected_shape"])
def test_doctor_shows_the_hello_and_checks_the_scanner_clock(tmp_path, sim_changes, rig_changes, ready, text):
    rig = yaml.safe_load((ROOT / "protocols" / "sim_rig.yaml").read_text())
    rig["sim"].update(sim_changes)
    rig.update(rig_changes)
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(rig))
    result = cli.invoke(app, ["doctor", "--rig", str(tmp_path / "rig.yaml")], env={"COLUMNS": "400"})
    assert result.exit_code == (0 if ready else 1), result.output
    line = next(ln for ln in result.output.splitlines() if "scanner" in ln)
    status = "ready" if ready else "not ready"   # it answers; a run on it would be refused or could not pair
    assert text in line and f"│ {status} " in line, line
