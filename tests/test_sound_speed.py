"""The medium's speed of sound: measured from the data, pooled by the tracker, never read from a header.

The frames here carry the scanner's assumed 1540 m/s while the medium is slower or faster, as on a
real rig (a water bath is about 1480 m/s); the estimator must recover the medium's speed from the
arrival times alone.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from drivers.interfaces import ChannelFrame
from hil.cli import app
from hil.config import ConfigError, TrackingSpec, load_protocol
from hil.tracking.coherent import baseband, matched_band
from hil.tracking.das import DelayAndSumDetector
from hil.tracking.detection import Detection
from hil.tracking.sound_speed import SPEED_FIT, fit_speed, for_tip, place_at_speed
from hil.tracking.tracker import Tracker
from sim_backends.acoustics import ProbeGeometry, ReflectionArtifact, Sphere, render_frame

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = ROOT / "protocols" / "lateral_sweep.yaml"

GEOMETRY = ProbeGeometry()
ASSUMED = 1540.0
XE = (np.arange(GEOMETRY.n_elements) - (GEOMETRY.n_elements - 1) / 2) * GEOMETRY.pitch_m


def _frame(medium_m_s: float, lateral_m: float, axial_m: float, seed: int, snr_db: float | None = 0.0,
           header_m_s: float = ASSUMED) -> ChannelFrame:
    rng = np.random.default_rng(seed)
    data = render_frame(GEOMETRY, [Sphere(lateral_m, axial_m, 1.5e-3, 1.0)], medium_m_s, snr_db, rng)
    return ChannelFrame(data, GEOMETRY.fs_hz, header_m_s, GEOMETRY.pitch_m, 0.0, seed, seed, 0)


def _apex_at_assumed_speed(medium_m_s: float, lateral_m: float, axial_m: float) -> tuple[float, float]:
    """Where a detector placing with the header's speed puts the source (its arrival curve read at 1540)."""
    return place_at_speed(lateral_m, axial_m, medium_m_s, ASSUMED, XE)


@pytest.mark.parametrize(("medium", "lateral_mm", "axial_mm"), [
    (1440.0, 0.0, 40.0), (1482.0, -5.0, 30.0), (1540.0, 3.0, 60.0), (1620.0, 6.0, 45.0),
    (1482.0, 25.0, 40.0), (1600.0, -40.0, 50.0),
])
def test_the_estimator_recovers_the_medium_speed_from_a_1540_header(medium, lateral_mm, axial_mm):
    x, z = lateral_mm * 1e-3, axial_mm * 1e-3
    errors = []
    for seed in range(4):
        frame = _frame(medium, x, z, seed)
        band = matched_band(frame.n_samples, frame.fs_hz, 2.7e6, 0.74)
        x0, z0 = _apex_at_assumed_speed(medium, x, z)
        fit = fit_speed(baseband(frame, band), frame, band, x0 + 0.2e-3, z0 - 0.2e-3)
        assert fit is not None
        errors.append(fit.speed_m_s - medium)
        inside = abs(x) < GEOMETRY.n_elements * GEOMETRY.pitch_m / 2
        # the README claims a median |error| of a few m/s; 10 m/s is the bound
        assert abs(fit.speed_m_s - medium) < (10.0 if inside else 25.0)
        assert math.hypot(fit.lateral_m - x, fit.axial_m - z) < (0.3e-3 if inside else 2e-3)
    assert abs(float(np.median(errors))) < (5.0 if abs(x) < 10e-3 else 15.0)


def test_a_noiseless_source_is_fitted_to_a_fraction_of_a_metre_per_second():
    frame = _frame(1482.0, 2e-3, 35e-3, 0, snr_db=None)
    band = matched_band(frame.n_samples, frame.fs_hz, 2.7e6, 0.74)
    x0, z0 = _apex_at_assumed_speed(1482.0, 2e-3, 35e-3)
    fit = fit_speed(baseband(frame, band), frame, band, x0, z0)
    assert fit is not None
    assert abs(fit.speed_m_s - 1482.0) < 1.0
    assert abs(fit.lateral_m - 2e-3) < 20e-6 and abs(fit.axial_m - 35e-3) < 30e-6


@pytest.mark.parametrize(("medium", "lateral_mm", "axial_mm"), [
    (1446.0, -64.0, 25.0), (1446.0, -64.0, 30.0), (1446.0, -60.0, 25.0), (1610.0, 66.0, 24.0),
])
def test_a_shallow_source_far_outside_is_fitted_from_its_placement_at_the_header_speed(medium, lateral_mm, axial_mm):
    """Far outside, shallow: the arrival curve barely bends, and placed at 1540 the apex sits 8-17 mm away.

    A linearised step on (x, z, c) from there overshot by a cycle or more and the fit failed for the
    three slow media here; the parabola in t^2 reproduces the times read and lands within a fraction
    of a cycle. Noiseless, the fit comes out within 0.5 m/s and 0.06 mm; the bounds are 1 m/s and
    0.1 mm.
    """
    x, z = lateral_mm * 1e-3, axial_mm * 1e-3
    frame = _frame(medium, x, z, 0, snr_db=None)
    band = matched_band(frame.n_samples, frame.fs_hz, 2.7e6, 0.74)
    x0, z0 = _apex_at_assumed_speed(medium, x, z)
    assert math.hypot(x0 - x, z0 - z) > 7e-3
    fit = fit_speed(baseband(frame, band), frame, band, x0, z0)
    assert fit is not None
    assert abs(fit.speed_m_s - medium) < 1.0
    assert math.hypot(fit.lateral_m - x, fit.axial_m - z) < 0.1e-3


FULL_ONLY = dataclasses.replace(SPEED_FIT, leading_switch_ns=math.inf)
LEADING_ONLY = dataclasses.replace(SPEED_FIT, leading_switch_ns=-1.0)


def _fits(absorbers: list, medium: float, apex_m: tuple[float, float], snr_db: float | None, seed: int,
          settings: tuple = (FULL_ONLY, LEADING_ONLY, SPEED_FIT)) -> tuple:
    """A rendered frame's fit with each of `settings` (default: full window only, leading part only, the
    default choice), each from the apex at 1540."""
    data = render_frame(GEOMETRY, absorbers, medium, snr_db, np.random.default_rng(seed))
    frame = ChannelFrame(data, GEOMETRY.fs_hz, ASSUMED, GEOMETRY.pitch_m, 0.0, seed, seed, 0)
    band = matched_band(frame.n_samples, frame.fs_hz, 2.7e6, 0.74)
    iq = baseband(frame, band)
    x0, z0 = _apex_at_assumed_speed(medium, *apex_m)
    return tuple(fit_speed(iq, frame, band, x0, z0, s) for s in settings)


OVERLAPPED_SCENES = [   # medium m/s, source (lateral, axial, diameter) mm, reflector (lateral, axial) mm, amplitudes
    (1464.0, (-61.9, 47.2, 1.72), (-62.17, 41.98), (1.02, 0.98)),    # a bright reflector 5 mm above
    (1530.0, (66.7, 79.2, 1.61), (60.72, 77.27), (1.05, 0.32)),
    (1452.0, (-63.1, 65.4, 1.82), (-56.99, 64.11), (0.79, 0.34)),
]


def test_a_reflection_overlapping_a_source_far_outside_is_read_from_the_leading_part():
    """Three Table I scenes the full window alone got 20-60 m/s and 2-6 mm wrong (misses of the dev seed).

    The reflection arrives 0.3-1 us behind the source on every element, inside the window, and
    bends the phases smoothly; the leading part of the window reads the source alone. Noiseless
    and at -4 dB channel SNR (3 draws), measured: the full window 17.6-59.7 m/s off in all 12
    draws; the default took the leading part in all 12, within 4.7 m/s and 0.42 mm in 9 of them,
    7.3-10.4 m/s and 0.67-0.90 mm in the other three, and never further off than the full window.
    Bounds: 8 m/s and 0.6 mm in at least 8 of 12, the leading part in at least 11 (one draw of
    margin each); the full window over 15 m/s off in every draw.
    """
    good = leads = 0
    for medium, source_mm, reflector_mm, amplitudes in OVERLAPPED_SCENES:
        x, z, diameter = (v * 1e-3 for v in source_mm)
        source = Sphere(x, z, diameter, amplitudes[0])
        reflection = ReflectionArtifact.from_reflector(source, reflector_mm[0] * 1e-3, reflector_mm[1] * 1e-3,
                                                       amplitudes[1])
        for snr_db, seed in [(None, 0), (-4.0, 1), (-4.0, 2), (-4.0, 3)]:
            full, leading, chosen = _fits([source, reflection], medium, (x, z), snr_db, seed)
            assert full is not None and chosen is not None
            leads += chosen == leading
            assert abs(full.speed_m_s - medium) > 15.0
            assert abs(chosen.speed_m_s - medium) <= abs(full.speed_m_s - medium) + 1.0
            good += abs(chosen.speed_m_s - medium) < 8.0 and math.hypot(chosen.lateral_m - x,
                                                                         chosen.axial_m - z) < 0.6e-3
    assert good >= 8
    assert leads >= 11


@pytest.mark.parametrize("lateral_mm", [-15.0, 5.0, 15.0])
def test_a_tip_lit_along_3_mm_is_read_over_the_full_window(lateral_mm):
    """The bench's tip: four 1 mm spheres along 3 mm of a tool pointing down, one waveform 2 us long.

    A window cut through it reads 12-19 m/s slow (its spread varies across the array), more than
    timing scatter explains, so a point source's settings take the leading part; a rig that says
    its tip is lit along 3 mm (`for_tip`) reads the full window. Measured: full within 3 m/s,
    leading 12-19 m/s slow; the bounds are 5 m/s and 10 m/s.
    """
    x = lateral_mm * 1e-3
    tip = [Sphere(x, z, 1.0e-3, 1.0) for z in (40e-3, 39e-3, 38e-3, 37e-3)]
    full, leading, chosen = _fits(tip, 1482.0, (x, 38.5e-3), 0.0, 0)
    assert full is not None and leading is not None and chosen is not None
    assert abs(full.speed_m_s - 1482.0) < 5.0
    assert leading.speed_m_s < 1482.0 - 10.0
    assert chosen == leading                                   # a point source's reading: the wrong one here
    (lit,) = _fits(tip, 1482.0, (x, 38.5e-3), 0.0, 0, (for_tip(SPEED_FIT, 3e-3),))
    assert lit == full
    assert for_tip(SPEED_FIT, 2.0e-3) == SPEED_FIT            # Table I's spheres reach 2.1 mm: still a point


def test_the_rigs_tip_sets_how_every_detector_reads_the_speed(tmp_path):
    """`tip_lit_length_mm` reaches the speed fit of each detector kind, in a run, a calibration and
    a replay; bad values are refused naming the field or option."""
    from hil.calibrate_session import CalibrationRequest, prepare_calibration
    from hil.config import load_rig
    from hil.replay import recorded_tip_lit_length_mm
    from hil.session import RunRequest, prepare_run
    from hil.tracking.registry import make_detector

    def switch_ns(detector) -> float:
        inner = getattr(detector, "inner", detector)
        config = getattr(inner, "detector_config", None)
        return (inner.speed_fit if config is None else config.speed_fit).leading_switch_ns

    assert SPEED_FIT.leading_switch_ns == 6.0
    for name in ("amplitude_aware", "das", "point_source_proximal"):
        assert switch_ns(make_detector(name, precision="float32")) == 6.0, name
        assert switch_ns(make_detector(name, precision="float32", tip_lit_length_m=3e-3)) == math.inf, name
    bench_path = ROOT / "protocols" / "sim_rig_bench.yaml"
    bench = load_rig(bench_path)
    assert bench.tip_lit_length_mm == 3.0
    run = prepare_run(RunRequest(PROTOCOL, load_protocol(PROTOCOL), bench_path, bench, None, tmp_path / "r", 0, False))
    assert switch_ns(run.detector) == math.inf
    sim_path = ROOT / "protocols" / "sim_rig.yaml"
    run = prepare_run(RunRequest(PROTOCOL, load_protocol(PROTOCOL), sim_path, load_rig(sim_path), None,
                                 tmp_path / "s", 0, False))
    assert switch_ns(run.detector) == 6.0
    cal = prepare_calibration(CalibrationRequest(PROTOCOL, load_protocol(PROTOCOL), bench_path, bench,
                                                 tmp_path / "c.json", 0, False))
    assert switch_ns(cal.detector) == math.inf
    assert recorded_tip_lit_length_mm({"hil.run": {"rig": bench_path.read_text()}}, tmp_path) == 3.0
    assert recorded_tip_lit_length_mm({"hil.run": {}}, tmp_path) == 0.0          # a rig that does not say
    with pytest.raises(ConfigError, match="recorded rig"):
        recorded_tip_lit_length_mm({"hil.run": {"rig": "name: x\ntip_lit_length_mm: -1\n"}}, tmp_path)
    bad = tmp_path / "bad_rig.yaml"
    bad.write_text(bench_path.read_text().replace("tip_lit_length_mm: 3.0", "tip_lit_length_mm: 25"))
    with pytest.raises(ConfigError, match=r"tip_lit_length_mm: .*less than or equal to 20"):
        load_rig(bad)
    result = CliRunner().invoke(app, ["detect", str(tmp_path / "f.npz"), "--out", str(tmp_path / "o.jsonl"),
                                      "--tip-lit-length-mm", "30"])
    assert result.exit_code == 2 and "--tip-lit-length-mm" in result.output
    assert not (tmp_path / "o.jsonl").exists()


def test_placing_at_another_speed_keeps_the_arrival_times():
    """The arrival curve read at another speed: the same times, up to the curvature no apex can match."""
    for x, z in ((0.0, 0.04), (0.03, 0.05), (-0.06, 0.08)):
        x2, z2 = place_at_speed(x, z, 1540.0, 1482.0, XE)
        t1 = np.hypot(x - XE, z) / 1540.0
        t2 = np.hypot(x2 - XE, z2) / 1482.0
        assert abs(float(np.mean(t1 - t2))) < 1e-9        # least squares: no offset left
        assert np.max(np.abs(t1 - t2)) < 40e-9            # the 4 % speed's curvature: under half a sample
        assert (x2, z2) != (x, z)
        assert place_at_speed(x2, z2, 1482.0, 1540.0, XE) == pytest.approx((x, z), abs=1e-6)


def test_delay_and_sum_reports_the_measured_speed_and_places_with_it():
    frame = _frame(1482.0, 1e-3, 40e-3, 3)
    found = DelayAndSumDetector().detect(frame)
    assert found
    best = min(found, key=lambda d: math.hypot(d.lateral_m - 1e-3, d.axial_m - 40e-3))
    assert abs(best.sound_speed_m_s - 1482.0) < 10.0
    assert abs(best.axial_m - 40e-3) < 0.15e-3            # at 1540 it would be 1.6 mm deeper


class _Fixed:
    name = "fixed"

    def __init__(self, found: list[Detection]) -> None:
        self.found = found

    def detect(self, frame: ChannelFrame) -> list[Detection]:
        return self.found


def _tracked(spec: TrackingSpec, speeds: list[float], header: float = ASSUMED) -> list:
    frame = ChannelFrame(np.zeros((1024, 64), np.int16), GEOMETRY.fs_hz, header, GEOMETRY.pitch_m, 0.0, 0, 0, 0)
    tracker = Tracker(_Fixed([]), spec)
    tips = []
    for s in speeds:
        tracker.detector = _Fixed([Detection("source", 0.01, 0.04, 0.95, 0.8, s)])   # type: ignore[assignment]
        tips.append(tracker.track(frame).tip)
    return tips


def test_the_tracker_pools_the_valid_frames_and_places_every_tip_with_the_pool():
    speeds = [1470.0] * 4 + [1481.0, 1600.0, 1483.0, 1482.0, 1478.0, 1490.0, 1484.0, 1482.0]
    tips = _tracked(TrackingSpec(), speeds)
    # frames 0-3 fill the validity window, 4-8 fill the pool (5 valid frames): each placed with its own speed
    assert [t.valid for t in tips] == [False] * 4 + [True] * 8
    assert [t.sound_speed_m_s for t in tips[:9]] == speeds[:9]
    # then the median of the valid tips' own speeds so far: the 1600 outlier does not move it
    assert tips[9].sound_speed_m_s == 1482.0
    assert tips[11].sound_speed_m_s == float(np.median(speeds[4:11]))
    # the tip detected at 1482 and placed with a pool of 1483 moves by the difference only
    x, z = place_at_speed(0.01, 0.04, 1482.0, tips[11].sound_speed_m_s, XE)
    assert (tips[11].lateral_m, tips[11].axial_m) == pytest.approx((x, z), abs=1e-9)
    assert tips[11].axial_m == pytest.approx(0.04, abs=60e-6)


def test_assumed_and_fixed_speeds_place_the_tip_there():
    assumed = _tracked(TrackingSpec(sound_speed="assumed"), [1482.0] * 3)[-1]
    fixed = _tracked(TrackingSpec(sound_speed=1500.0), [1482.0] * 3)[-1]
    assert assumed.sound_speed_m_s == ASSUMED and fixed.sound_speed_m_s == 1500.0
    expected = place_at_speed(0.01, 0.04, 1482.0, ASSUMED, XE)
    assert (assumed.lateral_m, assumed.axial_m) == pytest.approx(expected, abs=1e-9)
    assert assumed.axial_m > 0.0405                        # 1540 reads the same times 1.5 mm deeper


@pytest.mark.parametrize("header", [math.nan, 1200.0, 1900.0])
def test_a_frame_with_an_impossible_header_speed_is_not_tracked(header):
    frame = ChannelFrame(np.zeros((1024, 64), np.int16), GEOMETRY.fs_hz, header, GEOMETRY.pitch_m, 0.0, 7, 7, 0)
    tracker = Tracker(_Fixed([Detection("source", 0.0, 0.04, 0.95, 0.8, 1482.0)]), TrackingSpec())
    result = tracker.track(frame)
    assert not result.tip.detected and result.detections == []
    assert "header sound speed" in result.warning and "frame 7" in result.warning


@pytest.mark.parametrize(("value", "ok"), [(1480, True), ("estimate", True), ("assumed", True), (1299.0, False),
                                           (1801, False), ("auto", False), (True, False)])
def test_tracking_sound_speed_is_validated(tmp_path, value, ok):
    data = yaml.safe_load(PROTOCOL.read_text())
    data["tracking"]["sound_speed"] = value
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    if ok:
        assert load_protocol(path).tracking.sound_speed == value
    else:
        with pytest.raises(ConfigError, match=r"tracking\.sound_speed"):
            load_protocol(path)


def test_a_protocol_speed_out_of_range_exits_2_before_anything_connects(tmp_path, monkeypatch):
    import hil.session

    def refuse(*args, **kwargs):
        raise AssertionError("devices were built for bad input")

    monkeypatch.setattr(hil.session, "build_devices", refuse)
    data = yaml.safe_load(PROTOCOL.read_text())
    data["tracking"]["sound_speed"] = 1200
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    result = CliRunner().invoke(app, ["run", str(path)])
    assert result.exit_code == 2
    assert "tracking.sound_speed" in result.output and "1300-1800" in result.output


def test_a_sweep_in_water_under_a_1540_header_is_tracked_at_the_measured_speed(tmp_path):
    """The lateral sweep (two cycles) on the default rig with the medium at 1480 m/s, the header at 1540.

    Claimed for the full sweep on the misaligned water rig (README): rejection 1.5 %, truth MAE
    0.010 / 0.010 mm, the run's estimate 1480.2 m/s. Margins: one lost tip (about 5 frames of the
    window) on 170 frames, so rejection <= 6 %; truth MAE within 0.01 mm of the claim; the estimate
    within 3 m/s (the issue's bound). At 1540 the tips would sit 1.6 mm deep at 40 mm.
    """
    import json

    from hil.config import load_rig
    from hil.session import RunRequest, execute_run, prepare_run

    rig_data = yaml.safe_load((ROOT / "protocols" / "sim_rig.yaml").read_text())
    rig_data["sim"]["sound_speed_m_s"] = 1480.0
    rig_data["sim"]["assumed_sound_speed_m_s"] = 1540.0
    rig_path = tmp_path / "water_rig.yaml"
    rig_path.write_text(yaml.safe_dump(rig_data))
    proto_data = yaml.safe_load(PROTOCOL.read_text())
    proto_data["sweep"]["cycles"] = 2
    proto_path = tmp_path / "sweep.yaml"
    proto_path.write_text(yaml.safe_dump(proto_data))
    out = tmp_path / "run"
    req = RunRequest(proto_path, load_protocol(proto_path), rig_path, load_rig(rig_path), None, out, 0, False)
    assert execute_run(prepare_run(req)).cause is None
    report = json.loads((out / "report.json").read_text())
    assert report["rejection_rate"] <= 0.06
    assert report["truth_mae_lateral_mm"] <= 0.02 and report["truth_mae_axial_mm"] <= 0.02
    speed = report["sound_speed"]
    assert speed["assumed_m_s"] == 1540.0
    assert abs(speed["estimated_m_s"] - 1480.0) <= 3.0
    assert speed["frames"] >= 150 and 0.5 < speed["sd_m_s"] < 20.0
