"""Inspecting runs: the Rerun recording, `hil report`, `hil replay` and the Foxglove previews.

One short simulated run (previews on) serves every test; recordings are read back with rosbags
and the .rrd with rerun's own chunk reader and `rerun rrd verify`.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from hil.cli import app
from hil.config import load_protocol, load_rig
from hil.session import RunRequest, execute_run, prepare_run

os.environ.setdefault("RERUN_ANALYTICS", "0")   # no first-run analytics banner from the rerun CLI

ROOT = Path(__file__).resolve().parents[1]
SIM_RIG = ROOT / "protocols" / "sim_rig.yaml"
RERUN_CLI = Path(sys.executable).with_name("rerun")

ENTITIES = {
    # entity: sent on the pulse_time timeline (else static only)
    "/channel_data/image": True, "/channel_data/detections": True,
    "/beamformed/image": True, "/beamformed/tracked": True, "/beamformed/robot": True,
    "/world/base": False, "/world/probe": False, "/world/robot_path": False, "/world/tracked_path": False,
    "/world/robot_tip": True, "/world/tracked_tip": True,
    "/series/lateral/tracked": True, "/series/lateral/robot": True, "/series/axial/tracked": True,
    "/series/axial/robot": True, "/series/error/lateral": True, "/series/error/axial": True,
    "/series/score": True, "/series/amplitude": True, "/series/valid": True, "/events": True,
}


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("viz")
    data = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    data["sweep"].update(cycles=1, length_mm=6.0)
    data["recording"] = {"previews": True}
    protocol = tmp / "short.yaml"
    protocol.write_text(yaml.safe_dump(data))
    req = RunRequest(protocol, load_protocol(protocol), SIM_RIG, load_rig(SIM_RIG), None, tmp / "run", 0, False)
    result = execute_run(prepare_run(req))
    assert result.cause is None
    return result


def _rrd_entities(path: Path) -> dict[str, tuple[int, set[str]]]:
    from rerun.chunk import RrdReader

    out: dict[str, tuple[int, set[str]]] = {}
    for chunk in RrdReader(path).store().stream():
        rows, timelines = out.get(chunk.entity_path, (0, set()))
        out[chunk.entity_path] = (rows + (0 if chunk.is_static else chunk.num_rows),
                                  timelines | set(chunk.timeline_names))
    return out


def test_run_writes_an_rrd_that_rerun_verifies(run):
    rrd = run.out_dir / "recording.rrd"
    assert run.report["rerun_recording"] == str(rrd) and rrd.is_file()
    assert run.report["rerun_write_s"] > 0
    done = subprocess.run([str(RERUN_CLI), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


def test_rrd_holds_the_entities_on_the_pulse_time_timeline(run, read_mcap):
    from rerun.chunk import RrdReader

    entities = _rrd_entities(run.out_dir / "recording.rrd")
    for entity, temporal in ENTITIES.items():
        assert entity in entities, entity
        rows, timelines = entities[entity]
        if temporal:
            assert timelines == {"pulse_time"} and rows > 0, (entity, rows, timelines)
    assert RrdReader(run.out_dir / "recording.rrd").blueprints(), "no default blueprint"
    rec = read_mcap(run.out_dir / "recording.mcap")
    n_frames, n_tf = len(rec["/scanner/channel_data"]), len(rec["/tf"])
    assert entities["/channel_data/image"][0] == n_frames
    assert entities["/beamformed/image"][0] == n_frames
    assert entities["/world/robot_tip"][0] == n_tf            # every 500 Hz pose, sent in columns
    assert entities["/series/lateral/robot"][0] == n_tf
    assert entities["/events"][0] == len(rec["/events"])
    n_valid = sum(bool(m.valid) for _, _, m in rec["/tracking/tip"])
    assert entities["/series/error/lateral"][0] == n_valid


def test_previews_decode_with_rosbags(run, read_mcap):
    rec = read_mcap(run.out_dir / "recording.mcap")
    frames = [m for _, _, m in rec["/scanner/channel_data"]]
    for topic in ("/scanner/channel_preview", "/tracking/beamformed"):
        msgs = rec[topic]
        assert {t for t, _, _ in msgs} == {"sensor_msgs/msg/Image"}, topic
        assert [_stamp(m.header) for _, _, m in msgs] == [_stamp(f.header) for f in frames], topic
        for _, _, m in msgs:
            assert m.encoding == "mono8" and m.step == m.width and len(m.data) == m.width * m.height
            assert m.header.frame_id == "probe"
    preview = rec["/scanner/channel_preview"][0][2]
    assert (preview.height, preview.width) == (frames[0].height, frames[0].width)
    beam = rec["/tracking/beamformed"][0][2]
    assert (beam.height, beam.width) == (111, 91)   # 10..120 mm by -45..45 mm at 1 mm
    assert np.asarray(beam.data).max() == 255


@pytest.mark.parametrize("speed", [float("nan"), 900.0])
def test_the_beamformed_preview_of_a_frame_with_an_impossible_header_is_black(speed, recwarn):
    """Such a frame is recorded, not tracked: its preview is black, the size of every other one,
    and no delay is computed from the header (a NaN one warned in numpy's cast to sample indices)."""
    import dataclasses

    from drivers.interfaces import ChannelFrame
    from hil.recording.previews import BeamformedDisplay
    from sim_backends.acoustics import ProbeGeometry, Sphere, render_frame

    g = ProbeGeometry()
    samples = render_frame(g, [Sphere(0.0, 40e-3)], 1540.0, 20.0, np.random.default_rng(0))
    good = ChannelFrame(samples, g.fs_hz, 1540.0, g.pitch_m, 0.0, 0, 0, 0)
    display = BeamformedDisplay()
    img, lat, ax = display.image(good)
    black, lat_b, ax_b = display.image(dataclasses.replace(good, sound_speed_m_s=speed))
    assert img.max() == 255 and black.shape == img.shape == (111, 91)
    assert not black.any()
    assert np.array_equal(lat, lat_b) and np.array_equal(ax, ax_b)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_previews_are_off_by_default():
    assert load_protocol(ROOT / "protocols" / "lateral_sweep.yaml").recording.previews is False


def test_report_writes_markdown_and_figures(run, tmp_path):
    out = tmp_path / "rep"
    result = CliRunner().invoke(app, ["report", str(run.out_dir), str(run.out_dir / "recording.mcap"), "--out",
                                      str(out)])
    assert result.exit_code == 0, result.output
    text = (out / "report.md").read_text()
    assert "| run | detector | validity rule |" in text
    assert text.count("| amplitude_aware | with |") == 2 and text.count("| amplitude_aware | without |") == 2
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 6
    for png in pngs:
        assert f"]({png.name})" in text
        width, height = _png_size(png)
        assert width == 1100 and height in (300, 600), png.name


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()[:24]
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", path
    return struct.unpack(">II", data[16:24])


def test_report_figures_draw_what_the_recording_holds(run):
    from hil.report import displacement_figure, error_figure, run_series, score_validity_figure
    from hil.scoring import read_run, score_run

    recording = read_run(run.out_dir / "recording.mcap")
    s = run_series(recording)
    valid = s.valid
    assert 5 < valid.sum() < len(valid)
    fig = displacement_figure(s)
    assert [(ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes] == [("time (s)", "lateral (mm)"),
                                                                       ("time (s)", "axial (mm)")]
    for i, ax in enumerate(fig.axes):
        lines = {line.get_label(): line for line in ax.get_lines()}
        assert set(lines) == {"tracked", "robot"}
        tracked_y = lines["tracked"].get_ydata()
        assert len(tracked_y) == valid.sum()                    # valid frames only
        assert np.allclose(tracked_y, s.tracked_mm[valid, i] - s.tracked_mm[valid, i].mean())
        assert len(lines["robot"].get_ydata()) == len(valid)
        assert ax.get_legend() is not None
    fig = error_figure(s)
    over_time, lateral_hist, axial_hist = fig.axes
    assert over_time.get_ylabel() == "error (mm)"
    assert [line.get_label() for line in over_time.get_lines()] == ["lateral", "axial"]
    score = score_run(recording)
    for ax, axis in ((lateral_hist, "lateral"), (axial_hist, "axial")):
        assert (ax.get_xlabel(), ax.get_ylabel()) == (f"{axis} error (mm)", "frames")
        label = ax.get_legend().get_texts()[0].get_text()
        mae, sd = (float(v) for v in label.removeprefix("MAE ").split(" mm")[0].split(" ± "))
        assert (mae, sd) == pytest.approx((score[f"mae_{axis}_mm"], score[f"sd_{axis}_mm"]), abs=0.00051)
        drawn = sum(p.get_height() for p in ax.patches)
        assert 0.9 * valid.sum() <= drawn <= valid.sum()
    fig = score_validity_figure(s)
    (ax,) = fig.axes
    assert ax.get_ylabel() == "score, valid (0..1)" and ax.get_ylim() == (-0.05, 1.1)
    assert [line.get_label() for line in ax.get_lines()] == ["score"]


def test_report_and_replay_refuse_bad_input(tmp_path):
    runner = CliRunner()
    for args in (["report", str(tmp_path / "nothing")], ["replay", str(tmp_path / "nothing")],
                 ["view", str(tmp_path / "nothing")]):
        result = runner.invoke(app, args)
        assert result.exit_code == 2, (args, result.output)
        assert "no such" in result.output


def test_replay_with_the_same_detector_reproduces_the_tracking(run, read_mcap, tmp_path):
    from hil.replay import replay_run

    report = replay_run(run.out_dir / "recording.mcap", tmp_path / "replay")
    original = read_mcap(run.out_dir / "recording.mcap", deserialize=False)
    replayed = read_mcap(tmp_path / "replay" / "recording.mcap", deserialize=False)
    for topic in ("/tracking/tip", "/detection/detections", "/scanner/channel_data", "/tf", "/sim/truth"):
        assert [raw for _, raw, _ in replayed[topic]] == [raw for _, raw, _ in original[topic]], topic
    assert "/scanner/channel_preview" not in replayed
    for key in ("mae_lateral_mm", "mae_axial_mm", "rejection_rate", "n_valid", "n_frames"):
        assert report[key] == run.report[key], key
    assert (tmp_path / "replay" / "report.json").is_file() and (tmp_path / "replay" / "recording.rrd").is_file()


def test_replay_computes_in_the_precision_the_run_recorded(run, read_mcap, tmp_path, monkeypatch):
    from hil.replay import read_metadata, replay_run
    from hil.tracking.learned import model

    source = run.out_dir / "recording.mcap"
    recorded = read_metadata(source)["hil.run"]["detector_precision"]
    assert recorded == model.resolve_precision("auto")
    other = "float32" if recorded == "bfloat16" else "bfloat16"
    monkeypatch.setattr(model, "native_bfloat16", lambda: other == "bfloat16")   # a machine that would choose `other`
    replay_run(source, tmp_path / "same")
    assert read_metadata(tmp_path / "same" / "recording.mcap")["hil.run"]["detector_precision"] == recorded
    original, same = read_mcap(source, deserialize=False), read_mcap(tmp_path / "same" / "recording.mcap",
                                                                      deserialize=False)
    for topic in ("/tracking/tip", "/detection/detections"):
        assert [raw for _, raw, _ in same[topic]] == [raw for _, raw, _ in original[topic]], topic
    replay_run(source, tmp_path / "other", precision=other)
    assert read_metadata(tmp_path / "other" / "recording.mcap")["hil.run"]["detector_precision"] == other


def test_replay_with_other_thresholds_changes_the_validity(run, tmp_path):
    result = CliRunner().invoke(app, ["replay", str(run.out_dir), "--out", str(tmp_path / "strict"),
                                      "--min-score", "1.0"])
    assert result.exit_code == 0, result.output
    import json

    report = json.loads((tmp_path / "strict" / "report.json").read_text())
    assert report["n_valid"] == 0 and report["tracking"]["validity"]["min_score"] == 1.0


@pytest.mark.slow
def test_replay_with_another_detector_gives_its_figures(run, read_mcap, tmp_path):
    from hil.replay import replay_run

    report = replay_run(run.out_dir / "recording.mcap", tmp_path / "proximal", detector="proximal")
    assert report["detector"] == "proximal"
    rec = read_mcap(tmp_path / "proximal" / "recording.mcap")
    assert {m.detector for _, _, m in rec["/tracking/tip"]} == {"proximal"}


def test_live_listener_streams_frames(run, tmp_path):
    import rerun as rr

    from drivers.interfaces import LaserPulse
    from hil.acquisition import FrameRecord
    from hil.replay import RecordedScanner
    from hil.rerun_log import live_listener
    from hil.tracking.registry import make_detector
    from hil.tracking.tracker import Tracker

    stream = rr.RecordingStream("hil-test", send_properties=False)
    stream.save(tmp_path / "live.rrd")
    listener = live_listener(None, stream=stream, beamform=True)
    tracker = Tracker(make_detector("das"), load_protocol(ROOT / "protocols" / "lateral_sweep.yaml").tracking)
    scanner = RecordedScanner(run.out_dir / "recording.mcap")
    scanner.connect()
    for k, rec in enumerate(scanner):
        listener(FrameRecord(rec.frame, LaserPulse(rec.frame.pulse_id, rec.pulse_t_ns), tracker.track(rec.frame),
                             None))
        if k == 4:
            break
    scanner.close()
    listener.close()
    stream.disconnect()
    entities = _rrd_entities(tmp_path / "live.rrd")
    assert entities["/channel_data/image"][0] == 5 and entities["/beamformed/image"][0] == 5
    assert entities["/series/score"][0] == 5 and "pulse_time" in entities["/series/score"][1]
