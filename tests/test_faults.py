"""Every injectable fault on the sim rig: exit code, events, stop order, a readable recording, and
no laser pulse after the abort."""

from __future__ import annotations

from pathlib import Path

import pytest
from conftest import run_sim_sweep
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
cli = CliRunner()


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def events(rec) -> list:
    return [m for _, _, m in rec["/events"]]


def assert_safe_abort(result, rec, cause_part: str) -> None:
    assert result.exit_code == 1, result.output
    evs = events(rec)
    abort = [e for e in evs if e.code == "abort"]
    assert len(abort) == 1 and cause_part in abort[0].text, [e.text for e in abort]
    steps = [e.text for e in evs if e.code == "safe_stop"]
    assert [s.split(" ")[0] for s in steps] == ["stop_emission", "stop_robot", "disarm_laser"]
    states = [e.text for e in evs if e.code == "state"]
    assert states[-2].startswith("emitting -> stopping")
    assert states[-1].startswith("stopping -> safe")
    t_abort = _stamp(abort[0].header)
    assert all(_stamp(m.header) <= t_abort for _, _, m in rec["/laser/pulse"])
    assert "aborted" in " ".join(result.output.split())


@pytest.mark.parametrize(
    ("fault", "cause"),
    [
        ({"kind": "laser_fault", "at_s": 1.0}, "LaserFault"),
        ({"kind": "laser_fault", "at_s": 1.0, "interlock": True}, "interlock open"),
        ({"kind": "laser_serial_timeout", "at_s": 1.0}, "DeviceTimeout"),
        ({"kind": "robot_protective_stop", "at_s": 1.0}, "protective stop: the arm met"),
        ({"kind": "robot_pose_stall", "at_s": 1.0, "duration_s": 0.3}, "pose stream stalled"),
        ({"kind": "scanner_disconnect", "at_s": 1.0, "duration_s": 4.0}, "no frame from the scanner"),
    ],
    ids=["laser_fault", "laser_interlock", "laser_serial_timeout", "robot_protective_stop", "robot_pose_stall",
         "scanner_disconnect_long"],
)
def test_fault_aborts_safely(tmp_path, read_mcap, fault, cause):
    result, mcap = run_sim_sweep(tmp_path, [fault])
    rec = read_mcap(mcap)
    assert_safe_abort(result, rec, cause)
    # the abort came soon after the fault (within the watchdogs), not at the end of the sweep
    first_pulse = _stamp(rec["/laser/pulse"][0][2].header)
    t_abort = _stamp(next(e for e in events(rec) if e.code == "abort").header)
    assert (t_abort - first_pulse) / 1e9 < fault["at_s"] + 2.5


def test_dropped_frames_over_the_limit_abort(tmp_path, read_mcap):
    drops = [{"kind": "frame_drop", "at_s": 0.5 + 0.8 * i, "count": 7} for i in range(5)]  # 35 > 30
    result, mcap = run_sim_sweep(tmp_path, drops)
    assert_safe_abort(result, read_mcap(mcap), "35 frames dropped, over the protocol's limit (30)")


def test_short_scanner_disconnect_is_ridden_out(tmp_path, read_mcap):
    result, mcap = run_sim_sweep(tmp_path, [{"kind": "scanner_disconnect", "at_s": 1.0, "duration_s": 0.5}])
    assert result.exit_code == 0, result.output
    rec = read_mcap(mcap)
    codes = [e.code for e in events(rec)]
    assert "scanner_reconnect" in codes and codes[-1] == "run_complete"
    dropped = [e.text for e in events(rec) if e.code == "frames_dropped"]
    assert dropped and dropped[0].startswith("5 frame(s) missing")
    counters = [m.frame_counter for _, _, m in rec["/scanner/frame_info"]]
    assert len(counters) == counters[-1] - counters[0] + 1 - 5


@pytest.mark.parametrize("corruption", ["bad_magic", "wrong_length", "truncated"])
def test_corrupt_frame_is_rejected_and_the_stream_resynchronises(tmp_path, read_mcap, corruption):
    result, mcap = run_sim_sweep(tmp_path, [{"kind": "scanner_corrupt_frame", "at_s": 1.0,
                                               "corruption": corruption}])
    assert result.exit_code == 0, result.output
    rec = read_mcap(mcap)
    codes = [e.code for e in events(rec)]
    assert "scanner_corrupt_frame" in codes and "frames_dropped" in codes and codes[-1] == "run_complete"


def test_a_few_dropped_frames_are_counted(tmp_path, read_mcap):
    result, mcap = run_sim_sweep(tmp_path, [{"kind": "frame_drop", "at_s": 1.0, "count": 3}])
    assert result.exit_code == 0, result.output
    rec = read_mcap(mcap)
    assert next(e.text for e in events(rec) if e.code == "frames_dropped").startswith("3 frame(s) missing")


def test_same_faults_same_recording(tmp_path, read_mcap):
    fault = [{"kind": "scanner_disconnect", "at_s": 0.7, "duration_s": 0.4}]
    a_dir, b_dir = tmp_path / "a", tmp_path / "b"
    a_dir.mkdir()
    b_dir.mkdir()
    _, a = run_sim_sweep(a_dir, fault, length_mm=8.0)
    _, b = run_sim_sweep(b_dir, fault, length_mm=8.0)
    ra, rb = read_mcap(a, deserialize=False), read_mcap(b, deserialize=False)
    for topic in ("/scanner/channel_data", "/tracking/tip", "/laser/pulse", "/tf"):
        assert [raw for _, raw, _ in ra[topic]] == [raw for _, raw, _ in rb[topic]], topic


@pytest.mark.parametrize("speed", [float("nan"), 900.0])
def test_a_frame_whose_header_speed_is_impossible_is_recorded_not_tracked(tmp_path, read_mcap, speed):
    """A misconfigured sequence's header (NaN, 900 m/s): each such frame is recorded and its tip not
    tracked, with a warning; the run goes on and the frames after it are tracked again."""
    result, mcap = run_sim_sweep(tmp_path, [{"kind": "scanner_bad_header", "at_s": 1.0, "count": 3,
                                               "sound_speed_m_s": speed}])
    assert result.exit_code == 0, result.output
    rec = read_mcap(mcap)
    warned = [e for e in events(rec) if e.code == "frame_not_tracked"]
    assert len(warned) == 3 and all(e.level == "warning" and "header sound speed" in e.text for e in warned)
    infos = [m for _, _, m in rec["/scanner/frame_info"]]
    bad = [i for i in infos if not 1300.0 <= i.sound_speed_m_s <= 1800.0]
    assert len(bad) == 3                                   # the frames are recorded, headers as received
    tips = {(t.header.stamp.sec, t.header.stamp.nanosec): t for _, _, t in rec["/tracking/tip"]}
    for info in bad:
        assert not tips[(info.header.stamp.sec, info.header.stamp.nanosec)].detected
    assert len(rec["/scanner/channel_data"]) == len(infos) == len(tips)
    assert events(rec)[-1].code == "run_complete"
    # tracking resumes: invalid are the first window (4), the bad frames (3) and the window refilling (4)
    assert sum(t.valid for t in tips.values()) >= len(tips) - 4 - 3 - 4 - 1
