"""Why the point-source + proximal baseline fails on the bench rig, seen in rendered bench frames,
and the attribution of a recording's selected detections (`hil/sim_attribution.py`).

The frames are the bench world's own (`protocols/sim_rig_bench.yaml`, every effect on), with the
tool tip where the bench sweep puts it (41.9 mm deep in the true probe frame) at twelve lateral
places; the detector is the shipped `point_source_proximal` in float32.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from hil.config import load_protocol, load_rig
from hil.session import RunRequest, execute_run, prepare_run
from hil.sim_attribution import (
    MATCH_MM,
    attribute_recording,
    category_of,
    pickup_duration_s,
    summarise,
    world_of_recording,
)
from sim_backends.settings import SimSettings

ROOT = Path(__file__).resolve().parents[1]
BENCH_RIG = ROOT / "protocols" / "sim_rig_bench.yaml"
TIP_DEPTH_M = 41.9e-3
LATERALS_M = np.linspace(-18e-3, 18e-3, 12)


def bench_world(settings: SimSettings, seed: int = 0):
    from drivers.geometry import rotation_from_euler_xyz_deg, rotation_vector_from_rotation
    from sim_backends.clock import SimClock
    from sim_backends.robot import SimRobot
    from sim_backends.world import SimWorld

    rig = load_rig(BENCH_RIG)
    rotvec = rotation_vector_from_rotation(rotation_from_euler_xyz_deg(rig.tool_rotation_deg))
    return SimWorld(settings, SimRobot(SimClock(), [0.0, 0.0, 0.0], rotvec), seed)


@pytest.fixture(scope="module")
def baseline():
    from hil.tracking.registry import make_detector

    # as the bench's runs build it: float32, and the speed fit for the rig's lit tip
    return make_detector("point_source_proximal", precision="float32",
                         tip_lit_length_m=1e-3 * load_rig(BENCH_RIG).tip_lit_length_mm)


def rule_on_frames(settings: SimSettings, detector) -> list[dict]:
    """Per frame: each candidate's attribution and depth, and which one the proximal rule made the source."""
    world = bench_world(settings)
    pickup_m = pickup_duration_s(bench_world(load_rig(BENCH_RIG).sim)) * 1540.0   # the bench's, at the header's speed
    out = []
    for k, x in enumerate(LATERALS_M):
        tip = (float(x), 0.0, TIP_DEPTH_M)
        pulse_id = 100 + k
        frame = world.frame_at(tip, pulse_id, pulse_id * 100_000_000)
        absorbers, _ = world.scene_at(tip, pulse_id)
        found = detector.detect(frame)
        cats = [category_of(d.lateral_m, d.axial_m, absorbers, MATCH_MM, pickup_m) for d in found]
        picked = [c for d, c in zip(found, cats, strict=True) if d.label == "source"]
        tip_depths = [d.axial_m for d, c in zip(found, cats, strict=True) if c == "tip"]
        source_depth = next((d.axial_m for d in found if d.label == "source"), math.nan)
        out.append({"cats": cats, "picked": picked[0] if picked else None, "tip_depths": tip_depths,
                    "source_depth": source_depth, "absorbers": absorbers})
    return out


def test_the_proximal_rule_picks_the_q_switch_pickup_over_the_tip(baseline):
    bench = load_rig(BENCH_RIG).sim
    frames = rule_on_frames(bench, baseline)
    fooled = [f for f in frames if f["picked"] == "pickup" and f["tip_depths"]]
    # the tip is a candidate, yet the rule's "most proximal waveform" is the pickup, some 40 mm shallower
    assert len(fooled) >= 6, [f["cats"] for f in frames]
    for f in fooled:
        assert f["source_depth"] < 3e-3 < min(f["tip_depths"]) - 30e-3
    # the holder waveform is in every frame's scene, 5 mm proximal, but never among the candidates
    assert all(any(getattr(a, "kind", "") == "holder" for a in f["absorbers"]) for f in frames)
    assert not any("holder" in f["cats"] for f in frames)


def test_without_the_pickup_the_same_frames_give_the_tip(baseline):
    bench = load_rig(BENCH_RIG).sim
    assert bench is not None and bench.pickup.amplitude_counts > 0
    quiet = bench.model_copy(update={"pickup": bench.pickup.model_copy(update={"amplitude_counts": 0.0})})
    with_pickup = rule_on_frames(bench, baseline)
    frames = rule_on_frames(quiet, baseline)
    assert not any("pickup" in f["cats"] for f in frames)
    picked = [f["picked"] for f in frames if f["picked"] is not None]
    assert picked and all(p == "tip" for p in picked)
    # every frame the pickup fooled is one whose tip the rule takes once the pickup is gone
    for a, b in zip(with_pickup, frames, strict=True):
        if a["picked"] == "pickup" and a["tip_depths"]:
            assert b["picked"] == "tip"


def short_bench_run(tmp_path: Path) -> Path:
    data = yaml.safe_load((ROOT / "protocols" / "lateral_sweep_point_source_proximal.yaml").read_text())
    data["sweep"].update(cycles=1, length_mm=6.0)
    data["tracking"]["precision"] = "float32"
    protocol = tmp_path / "short.yaml"
    protocol.write_text(yaml.safe_dump(data))
    req = RunRequest(protocol, load_protocol(protocol), BENCH_RIG, load_rig(BENCH_RIG), None, tmp_path / "out", 3,
                     False)
    result = execute_run(prepare_run(req))
    assert result.cause is None
    return result.out_dir / "recording.mcap"


@pytest.fixture(scope="module")
def bench_recording(tmp_path_factory) -> Path:
    return short_bench_run(tmp_path_factory.mktemp("bench"))


def test_a_recordings_attribution_agrees_with_its_detections_read_with_rosbags(bench_recording, read_mcap):
    frames = attribute_recording(bench_recording)
    rec = read_mcap(bench_recording)
    truth = {(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec): m.point for _, _, m in rec["/sim/truth"]}
    dets = {(m.header.stamp.sec * 10**9 + m.header.stamp.nanosec): m for _, _, m in rec["/detection/detections"]}
    assert len(frames) == len(rec["/tracking/tip"]) == len(truth) > 20
    seen = set()
    for f in frames:
        msg, tip = dets[f.t_ns], truth[f.t_ns]
        seen.add(f.category)
        if f.category == "nothing_selected":
            assert msg.chosen == -1
            continue
        d = msg.detections[msg.chosen]
        assert math.isclose(f.axial_offset_mm, 1e3 * (d.axial_m - tip.z), abs_tol=1e-9)
        if f.category == "pickup":                 # the pickup rings 8.2 us: 12.6 mm at the header's 1540 m/s
            assert d.axial_m < 12.6e-3
        if f.category == "tip":                    # the lit tip: from the geometric tip 3 mm up the (vertical) tool
            along = min(max(tip.z - d.axial_m, 0.0), 3e-3)
            assert math.hypot(d.lateral_m - tip.x, d.axial_m - (tip.z - along)) <= 1e-3 * MATCH_MM + 0.2e-3
    assert {"pickup", "tip"} <= seen
    s = summarise(frames, min_score=0.7)
    assert math.isclose(sum(s["selected"].values()), 1.0, abs_tol=1e-3)
    assert s["selected"]["pickup"] > 0.2 and s["selected"]["holder"] == 0.0


def test_a_world_that_does_not_render_the_recording_is_refused(bench_recording):
    with pytest.raises(ValueError, match="rendered again differs"):
        attribute_recording(bench_recording, world=world_of_recording(bench_recording, seed=4))
