"""Whole runs on the simulated rig, read back with rosbags."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from hil.config import load_protocol, load_rig
from hil.session import RunRequest, execute_run, prepare_run

ROOT = Path(__file__).resolve().parents[1]
SIM_RIG = ROOT / "protocols" / "sim_rig.yaml"


def short_protocol(tmp_path: Path, cycles: int = 1, length_mm: float = 6.0) -> Path:
    data = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    data["sweep"].update(cycles=cycles, length_mm=length_mm)
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def run_once(protocol_path: Path, out: Path, seed: int = 0, realtime: bool = False, rig_path: Path = SIM_RIG):
    req = RunRequest(protocol_path, load_protocol(protocol_path), rig_path, load_rig(rig_path), None, out, seed,
                     realtime)
    return execute_run(prepare_run(req))


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    return run_once(short_protocol(tmp, cycles=2, length_mm=10.0), tmp / "out")


def test_recording_follows_the_contract(short_run, read_mcap):
    assert short_run.cause is None
    rec = read_mcap(short_run.out_dir / "recording.mcap")
    types = {topic: items[0][0] for topic, items in rec.items()}
    assert types == {
        "/tf": "tf2_msgs/msg/TFMessage", "/tf_static": "tf2_msgs/msg/TFMessage",
        "/scanner/channel_data": "sensor_msgs/msg/Image", "/scanner/frame_info": "hil_msgs/msg/FrameInfo",
        "/laser/pulse": "hil_msgs/msg/LaserPulse", "/detection/detections": "hil_msgs/msg/DetectionArray",
        "/tracking/tip": "hil_msgs/msg/TipEstimate", "/events": "hil_msgs/msg/Event",
        "/sim/truth": "geometry_msgs/msg/PointStamped",
    }
    images = [m for _, _, m in rec["/scanner/channel_data"]]
    assert all(m.encoding == "16SC1" and m.width == 64 and m.height == 1024 and m.step == 128 for m in images)
    assert all(m.header.frame_id == "probe" for m in images)
    # one stamp per pulse, shared by the frame, its info, its pulse, its tip and the truth
    frame_t = [_stamp(m.header) for m in images]
    for topic in ("/scanner/frame_info", "/laser/pulse", "/tracking/tip", "/sim/truth", "/detection/detections"):
        assert [_stamp(m.header) for _, _, m in rec[topic]] == frame_t, topic
    assert np.allclose(np.diff(frame_t), 100_000_000)             # 10 Hz
    pulse_ids = [m.pulse_id for _, _, m in rec["/laser/pulse"]]
    assert pulse_ids == [m.pulse_id for _, _, m in rec["/scanner/frame_info"]]
    assert pulse_ids == list(range(pulse_ids[0], pulse_ids[0] + len(pulse_ids)))
    tf_t = np.array([_stamp(m.transforms[0].header) for _, _, m in rec["/tf"]])
    assert np.allclose(np.diff(tf_t), 2_000_000)                  # 500 Hz, no gap
    tf = rec["/tf"][0][2].transforms[0]
    assert (tf.header.frame_id, tf.child_frame_id) == ("base", "tool_tip")
    static = rec["/tf_static"][0][2].transforms[0]
    assert (static.header.frame_id, static.child_frame_id) == ("base", "probe")
    codes = [m.code for _, _, m in rec["/events"]]
    assert codes.index("emission_on") < codes.index("sweep_start") < codes.index("sweep_end")
    assert codes[-1] == "run_complete"


def test_pulses_only_while_sweeping(short_run, read_mcap):
    rec = read_mcap(short_run.out_dir / "recording.mcap")
    events = {m.code: _stamp(m.header) for _, _, m in rec["/events"]}
    pulse_t = [_stamp(m.header) for _, _, m in rec["/laser/pulse"]]
    assert events["emission_on"] <= pulse_t[0] and pulse_t[-1] <= events["sweep_end"]


def test_report_is_scored_from_the_recording(short_run):
    r = short_run.report
    for key in ("mae_axial_mm", "mae_lateral_mm", "sd_axial_mm", "sd_lateral_mm", "rejection_rate", "n_frames",
                "frame_rate_hz", "detector", "truth_mae_axial_mm", "truth_mae_lateral_mm"):
        assert key in r, key
    assert r["n_frames"] == short_run.stats.frames
    assert r["frame_rate_hz"] == pytest.approx(10.0, abs=0.01)
    assert (short_run.out_dir / "report.json").is_file()


def test_same_seed_same_data_and_another_seed_differs(tmp_path, read_mcap):
    protocol = short_protocol(tmp_path)
    a = read_mcap(run_once(protocol, tmp_path / "a", seed=3).out_dir / "recording.mcap", deserialize=False)
    b = read_mcap(run_once(protocol, tmp_path / "b", seed=3).out_dir / "recording.mcap", deserialize=False)
    c = read_mcap(run_once(protocol, tmp_path / "c", seed=4).out_dir / "recording.mcap", deserialize=False)
    assert a.keys() == b.keys()
    for topic in a:
        assert [raw for _, raw, _ in a[topic]] == [raw for _, raw, _ in b[topic]], topic
    assert [raw for _, raw, _ in a["/scanner/channel_data"]] != [raw for _, raw, _ in c["/scanner/channel_data"]]


@pytest.mark.slow
def test_realtime_gives_the_same_data_as_fast(tmp_path, read_mcap):
    protocol = short_protocol(tmp_path, cycles=1, length_mm=4.0)
    fast = read_mcap(run_once(protocol, tmp_path / "fast").out_dir / "recording.mcap", deserialize=False)
    real = run_once(protocol, tmp_path / "real", realtime=True)
    paced = read_mcap(real.out_dir / "recording.mcap", deserialize=False)
    assert real.wall_s > 1.5  # it really was paced (about 2 s of experiment time)
    for topic in fast:
        assert [raw for _, raw, _ in fast[topic]] == [raw for _, raw, _ in paced[topic]], topic


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_the_protocols_precision_reaches_the_detector(tmp_path, precision):
    path = short_protocol(tmp_path)
    data = yaml.safe_load(path.read_text())
    data["tracking"]["precision"] = precision
    path.write_text(yaml.safe_dump(data))
    for detector in ("amplitude_aware", "point_source_proximal"):
        data["tracking"]["detector"] = detector
        path.write_text(yaml.safe_dump(data))
        req = RunRequest(path, load_protocol(path), SIM_RIG, load_rig(SIM_RIG), None, tmp_path / "out", 0, False)
        det = prepare_run(req).detector
        assert getattr(det, "precision", None) == precision, detector
        assert len(getattr(det, "checksum", "")) == 64, detector      # the recording's model_checksum


def test_every_tip_field_is_what_the_tracker_produced(short_run, read_mcap):
    """/tracking/tip read back with rosbags, field by field (every field its schema has), against the
    tracker run again on the recorded frames with the recorded detector and tracking settings."""
    import dataclasses

    from drivers.interfaces import ChannelFrame
    from hil.replay import read_metadata, recorded_protocol
    from hil.tracking.registry import make_detector
    from hil.tracking.tracker import Tracker

    path = short_run.out_dir / "recording.mcap"
    rec = read_mcap(path)
    meta = read_metadata(path)["hil.run"]
    tracking = recorded_protocol(read_metadata(path), path).tracking
    tracker = Tracker(make_detector(meta["detector"], precision=meta["detector_precision"]), tracking)
    infos = [m for _, _, m in rec["/scanner/frame_info"]]
    tips = [m for _, _, m in rec["/tracking/tip"]]
    assert len(tips) == len(infos) > 20
    fields = [f.name for f in dataclasses.fields(tips[0]) if f.name != "header" and not f.name.startswith("_")]
    assert {"frame_sequence", "detected", "valid", "lateral_m", "axial_m", "score", "amplitude", "detector"} <= set(
        fields)
    float32 = {"score", "amplitude"}
    seen = {name: set() for name in fields}
    for (_, _, image), info, msg in zip(rec["/scanner/channel_data"], infos, tips, strict=True):
        samples = np.frombuffer(image.data.tobytes(), dtype="<i2").reshape(image.height, image.width)
        frame = ChannelFrame(samples.copy(), info.fs_hz, info.sound_speed_m_s, info.element_pitch_m, info.t0_s,
                             info.frame_counter, info.pulse_id, info.scanner_stamp_ns)
        tip = tracker.track(frame).tip
        assert (_stamp(msg.header), msg.header.frame_id) == (_stamp(info.header), "probe")
        for name in fields:
            assert hasattr(tip, name), f"TipEstimate has no {name}: what fills /tracking/tip's {name}?"
            expected = np.float32(getattr(tip, name)) if name in float32 else getattr(tip, name)
            assert getattr(msg, name) == expected, (name, info.frame_counter)
            seen[name].add(getattr(msg, name))
    # the comparison could tell a field from another: the values differ between fields and frames
    assert seen["detected"] == {True} and seen["valid"] == {False, True}
    assert all(len(seen[name]) > 10 for name in ("lateral_m", "axial_m", "score", "amplitude", "frame_sequence"))


def test_the_calibrated_lag_puts_the_scanner_stamps_on_the_robots_clock(tmp_path, read_mcap):
    """Scanner stamps 30 ms late, no trigger box: with `lag_ms` 30 the pulse stamps are the true
    pulse times, and the error against the robot is as small as without any lag."""
    import json

    rig_path = ROOT / "protocols" / "sim_rig_misaligned_lag.yaml"
    rig = load_rig(rig_path)
    assert rig.sim is not None and rig.sim.scanner_lag_ms == 30
    assert rig.trigger is not None and rig.trigger.kind == "scanner"
    truth = rig.sim.probe_pose_in_base.transform()
    calibration = tmp_path / "cal.json"
    calibration.write_text(json.dumps({"rig": rig.name, "probe_pose_in_base": {},
                                       "matrix": truth.matrix().tolist(), "rms_residual_mm": 0.01, "lag_ms": 30.0}))
    protocol = short_protocol(tmp_path, cycles=1, length_mm=12.0)
    req = RunRequest(protocol, load_protocol(protocol), rig_path, rig, calibration, tmp_path / "out", 0, False)
    result = execute_run(prepare_run(req))
    assert result.cause is None
    rec = read_mcap(result.out_dir / "recording.mcap")
    for _, _, info in rec["/scanner/frame_info"]:
        assert _stamp(info.header) - info.scanner_stamp_ns == 30_000_000
    # 30 ms at 9 mm/s would be 0.27 mm of lateral error, alternating with the direction of the sweep
    r = result.report
    assert r["n_valid"] > 15
    assert r["mae_lateral_mm"] < 0.05 and r["truth_mae_lateral_mm"] < 0.05, r
