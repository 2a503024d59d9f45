"""The simulated world's bench effects (the rig file's `sim` keys), each seen in rendered frames or poses.

Every test builds a world from the default rig's `sim` section with one effect changed, puts the
tool tip at a known place in the true probe frame and looks at what the simulated Vantage sends
or what the simulated robot reports.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from drivers.scanner import wire
from sim_backends.acoustics import Sphere
from sim_backends.clock import SimClock
from sim_backends.robot import SimRobot
from sim_backends.settings import SimSettings
from sim_backends.world import SimWorld

ROOT = Path(__file__).resolve().parents[1]
FS_HZ = 11.88e6


def sim_settings(**changes: Any) -> SimSettings:
    """The default rig's `sim` section with `changes`, noiseless unless a change says otherwise."""
    data = yaml.safe_load((ROOT / "protocols" / "sim_rig.yaml").read_text())["sim"]
    data |= {"channel_snr_db": None, "reflection_artifacts": {"count": [0, 0]}, "tip_amplitude": [1.0, 1.0]}
    data |= changes
    return SimSettings.model_validate(data)


def world_with_tip(settings: SimSettings, tip_in_probe_mm: tuple[float, float, float] = (0.0, 0.0, 40.0),
                   seed: int = 0) -> SimWorld:
    """A world whose robot holds the tool tip still at `tip_in_probe_mm` in the true probe frame."""
    probe_in_base = settings.probe_pose_in_base.transform()
    start = probe_in_base.apply(np.asarray(tip_in_probe_mm) / 1000.0)
    robot = SimRobot(SimClock(), [float(v) for v in start])
    return SimWorld(settings, robot, seed)


def centre_arrival_sample(samples: np.ndarray, channels: slice = slice(31, 33), first: int = 0) -> float:
    """The energy centroid of the centre channels' strongest waveform, in samples: a sphere's two
    edge pulses lie symmetrically about its centre's arrival."""
    energy = np.square(samples[:, channels].astype(np.float64)).sum(axis=1)
    energy[:first] = 0.0
    k = int(np.argmax(energy))
    lo, hi = max(k - 25, 0), k + 25
    window = energy[lo:hi]
    return float(lo + (np.arange(window.size) * window).sum() / window.sum())


def test_the_frame_header_carries_the_assumed_speed_never_the_medium_s():
    settings = sim_settings(sound_speed_m_s=1482.0)          # water at 20 °C; the sequence assumes 1540
    world = world_with_tip(settings)
    frame = world.render_frame(1, 100_000_000)
    decoded = wire.FrameDecoder().feed(wire.encode_frame(frame))
    assert [f.sound_speed_m_s for f in decoded] == [1540.0]
    assert frame.sound_speed_m_s == 1540.0
    # the waveform itself travelled at the medium's speed: 40 mm at 1482 m/s, not at 1540
    peak = centre_arrival_sample(frame.samples)
    assert abs(peak - 0.040 / 1482.0 * FS_HZ) < 1.0
    assert abs(peak - 0.040 / 1540.0 * FS_HZ) > 10
    assumed = world_with_tip(sim_settings(sound_speed_m_s=1482.0, assumed_sound_speed_m_s=1500.0))
    assert assumed.render_frame(1, 100_000_000).sound_speed_m_s == 1500.0


def arrival_per_channel(samples: np.ndarray) -> np.ndarray:
    """Each channel's energy centroid (samples) of its strongest waveform."""
    e = np.square(samples.astype(np.float64))
    out = []
    for ch in range(e.shape[1]):
        k = int(np.argmax(e[:, ch]))
        lo = max(k - 25, 0)
        w = e[lo : k + 25, ch]
        out.append(lo + (np.arange(w.size) * w).sum() / w.sum())
    return np.asarray(out)


def test_a_layer_shifts_the_arrival_by_its_extra_time_of_flight():
    plain = world_with_tip(sim_settings()).render_frame(1, 0).samples
    layered = world_with_tip(sim_settings(layers=[{"thickness_mm": 10.0, "sound_speed_m_s": 1400.0}]))
    shift = centre_arrival_sample(layered.render_frame(1, 0).samples) - centre_arrival_sample(plain)
    expected = 10e-3 * (1 / 1400.0 - 1 / 1540.0) * FS_HZ             # 7.7 samples later
    assert abs(shift - expected) < 0.5
    # straight rays: an edge element's path crosses the layer over a longer length, so it is delayed more
    edge = arrival_per_channel(layered.render_frame(1, 0).samples)[0] - arrival_per_channel(plain)[0]
    assert edge > shift


def test_the_aberration_screen_is_correlated_fixed_per_run_and_drifts():
    spec = {"rms_ns": 40.0, "correlation_mm": 2.5, "drift_period_s": 100.0}
    world = world_with_tip(sim_settings(aberration=spec))
    d0 = world.aberration.delays_s(0)
    assert d0 is not None
    assert abs(np.sqrt(np.mean(d0**2)) * 1e9 - 40.0) < 0.5
    assert np.corrcoef(d0[:-1], d0[1:])[0, 1] > 0.8                  # neighbours 0.3 mm apart move together
    later = world.aberration.delays_s(25_000_000_000)                 # a quarter period on: the other screen
    assert later is not None and abs(np.corrcoef(d0, later)[0, 1]) < 0.9
    assert np.allclose(world_with_tip(sim_settings(aberration=spec)).aberration.delays_s(0), d0)   # same seed
    plain = arrival_per_channel(world_with_tip(sim_settings()).render_frame(1, 0).samples)
    shifted = arrival_per_channel(world.render_frame(1, 0).samples) - plain
    assert np.corrcoef(shifted, d0 * FS_HZ)[0, 1] > 0.95
    assert abs(np.sqrt(np.mean((shifted - d0 * FS_HZ) ** 2))) < 0.15


def test_the_holder_waveform_arrives_about_5_mm_before_the_tip_s():
    holder = {"offset_mm": 5.0, "amplitude": [0.5, 0.5], "diameter_mm": 1.5}
    world = world_with_tip(sim_settings(tool={"holder": holder}))
    samples = world.render_frame(1, 0).samples
    tip = centre_arrival_sample(samples)
    before = centre_arrival_sample(samples[: int(tip) - 20])            # the strongest waveform before the tip's
    assert abs((tip - before) - 5e-3 / 1540.0 * FS_HZ) < 1.0            # 38.6 samples: 5 mm proximal
    absorbers, _ = world.scene(1, 0)
    assert [a.kind for a in absorbers] == ["source", "holder"]
    # it rides with the tool: tip 6 mm lateral, holder 6 mm lateral too, 5 mm up the (vertical) tool axis
    moved, _ = world_with_tip(sim_settings(tool={"holder": holder}), (6.0, 0.0, 40.0)).scene(1, 0)
    assert np.allclose([moved[1].lateral_m, moved[1].axial_m], [moved[0].lateral_m, 35e-3], atol=1e-4)


def test_the_extended_tip_spreads_along_the_tool_axis_from_the_tip():
    long_tip = world_with_tip(sim_settings(tool={"tip": {"length_mm": 3.0, "spheres": 4}}))
    absorbers, _ = long_tip.scene(1, 0)
    axial = sorted(round(a.axial_m * 1e3, 3) for a in absorbers if isinstance(a, Sphere))
    assert axial == [37.0, 38.0, 39.0, 40.0]                           # from the tip 3 mm up the tool
    e = np.square(long_tip.render_frame(1, 0).samples[:, 31].astype(np.float64))
    point = np.square(world_with_tip(sim_settings()).render_frame(1, 0).samples[:, 31].astype(np.float64))
    def span(x: np.ndarray) -> int:
        return int(np.ptp(np.flatnonzero(x > 0.05 * x.max())))

    assert span(e) > span(point) + 0.8 * 3e-3 / 1540.0 * FS_HZ


def test_a_wall_gives_a_mirror_image_delayed_by_the_reflected_path():
    wall = {"point_mm": [20.0, 0.0, 40.0], "normal": [1.0, 0.0, 0.0], "coefficient": 0.79}
    with_wall = world_with_tip(sim_settings(reflectors=[wall]), (5.0, 0.0, 40.0))
    absorbers, _ = with_wall.scene(1, 0)
    image = [a for a in absorbers if a.kind == "image"]
    assert len(image) == 1 and abs(image[0].lateral_m - 35e-3) < 1e-9 and image[0].amplitude < absorbers[0].amplitude
    diff = (with_wall.render_frame(1, 0).samples.astype(np.float64)
            - world_with_tip(sim_settings(), (5.0, 0.0, 40.0)).render_frame(1, 0).samples)
    xe = (63 - 31.5) * 0.3e-3                                           # the element nearest the wall
    expected = np.hypot(35e-3 - xe, 40e-3) / 1540.0 * FS_HZ             # tip -> wall -> element
    e = np.square(diff[:, 63])
    k = int(np.argmax(e))
    assert abs(k - expected) < 12                                       # an edge of the image's waveform
    assert abs(centre_arrival_sample(diff, slice(63, 64)) - expected) < 1.5
    # a tool behind the wall has no image
    behind, _ = world_with_tip(sim_settings(reflectors=[wall]), (25.0, 0.0, 40.0)).scene(1, 0)
    assert not [a for a in behind if a.kind == "image"]


def test_the_noise_floor_is_band_passed_and_independent_of_the_signal():
    quiet = world_with_tip(sim_settings(noise_floor_counts=20.0, tip_amplitude=[0.1, 0.1]))
    loud = world_with_tip(sim_settings(noise_floor_counts=20.0, tip_amplitude=[1.0, 1.0]))
    tail = slice(700, 1024)                                             # after the tip's arrival
    rms_quiet = np.sqrt(np.mean(np.square(quiet.render_frame(1, 0).samples[tail].astype(np.float64))))
    rms_loud = np.sqrt(np.mean(np.square(loud.render_frame(1, 0).samples[tail].astype(np.float64))))
    assert 17 < rms_quiet < 23 and 17 < rms_loud < 23
    noise = np.vstack([quiet.render_frame(k, 0).samples[tail].astype(np.float64) for k in range(4)])
    power = np.abs(np.fft.rfft(noise, axis=0)) ** 2
    f = np.fft.rfftfreq(noise.shape[0], 1 / FS_HZ)
    in_band = power[(f > 1.8e6) & (f < 3.6e6)].mean()
    assert power[f > 4.5e6].mean() < 0.01 * in_band and power[f < 1.2e6].mean() < 0.01 * in_band
    channels = noise[:, :8]
    assert np.abs(np.corrcoef(channels.T)[np.triu_indices(8, 1)]).max() < 0.2   # independent per channel


def test_the_pickup_is_one_common_mode_burst_at_t0_on_every_channel():
    samples = world_with_tip(sim_settings(pickup={"amplitude_counts": 3000, "ring_us": 1.0})).render_frame(1, 0).samples
    head = samples[:12].astype(np.float64)
    assert np.abs(head).max() > 2500
    assert np.allclose(head, head[:, :1])                               # the same on all 64 channels
    assert np.abs(samples[150:250]).max() == 0                         # rung down long before the tip (at ~309)
    assert np.abs(world_with_tip(sim_settings()).render_frame(1, 0).samples[:12]).max() == 0


def test_element_gain_spread_and_dead_elements():
    plain = world_with_tip(sim_settings()).render_frame(1, 0).samples
    spread = world_with_tip(sim_settings(elements={"gain_sd_db": 1.5, "dead": [5, 40]})).render_frame(1, 0).samples
    assert np.abs(spread[:, [5, 40]]).max() == 0
    live = [c for c in range(64) if c not in (5, 40)]
    ratio_db = 20 * np.log10(np.abs(spread[:, live]).max(axis=0) / np.abs(plain[:, live]).max(axis=0))
    assert 1.0 < np.std(ratio_db) < 2.0 and abs(np.mean(ratio_db)) < 0.6


def test_the_pulse_energy_scales_the_signal_and_the_trigger_box_reports_it():
    world = world_with_tip(sim_settings(laser_energy_sd=0.05))
    factors = [world.energy_factor(k) for k in range(1, 200)]
    assert 0.04 < np.std(factors) < 0.06
    plain = world_with_tip(sim_settings()).render_frame(7, 0).samples.astype(np.float64)
    frame = world.render_frame(7, 0).samples.astype(np.float64)
    assert abs(np.abs(frame).max() / np.abs(plain).max() - factors[6]) < 2e-3
    from drivers.interfaces import LaserPulse
    from drivers.laser.trigger import BoxPulse, parse_box_line
    from sim_backends.laser import SimTriggerBox

    box = SimTriggerBox(SimClock(), report_energy=True)
    lines: list[bytes] = []
    box._write = lines.append  # type: ignore[method-assign]
    box.on_pulse(LaserPulse(7, 1_000_000, 12.0 * factors[6]))
    parsed = parse_box_line(lines[0].rstrip(b"\n"))
    assert isinstance(parsed, BoxPulse) and parsed.pulse_id == 7
    assert parsed.energy_uj is not None and abs(parsed.energy_uj / 1000 - 12.0 * factors[6]) < 1e-3
    assert parse_box_line(b"P 7 1000\r") == BoxPulse(7, 1000, None)
    assert parse_box_line(b"P 7 1000 x\r") is None


def test_the_robot_reports_a_lagging_pose_and_the_real_tip_differs():
    from drivers.interfaces import PathWaypoint, TcpPose
    from sim_backends.robot import MotionErrors

    clock = SimClock()
    errors = MotionErrors(repeatability_m=30e-6, path_error_m=50e-6, pose_lag_ns=3_000_000,
                          tcp_offset_error_m=(0.8e-3, -0.5e-3, 1.2e-3), seed=3)
    robot = SimRobot(clock, [0.4, 0.0, 0.06], (np.pi, 0.0, 0.0), errors)
    robot.connect()
    robot.drain_poses()
    robot.move_path([PathWaypoint(TcpPose(0.45, 0.0, 0.06, np.pi, 0, 0), 0.01, 0.5)], asynchronous=True)
    clock.sleep_s(2.0)
    samples = robot.drain_poses()
    mid = [s for s in samples if 1.0e9 < s.t_ns - samples[0].t_ns < 1.5e9]
    lags = [robot.position_at(s.t_ns)[0] - s.pose.x_m for s in mid]
    assert np.allclose(lags, 0.010 * 3e-3, atol=1e-7)                   # 3 ms behind at 10 mm/s: 30 um
    t = mid[0].t_ns
    offset = robot.true_position_at(t) - robot.position_at(t)
    # the tool points down (rx = 180°): its x is base x, its y and z are base -y and -z
    assert np.allclose(offset, [0.8e-3, 0.5e-3, -1.2e-3], atol=0.2e-3)
    wander = [robot.true_position_at(t + k * 10_000_000) - robot.position_at(t + k * 10_000_000) for k in range(50)]
    assert 1e-6 < np.std(np.asarray(wander)[:, 0]) < 0.1e-3
    still = SimRobot(SimClock(), [0.4, 0.0, 0.06], (np.pi, 0.0, 0.0), MotionErrors(pose_lag_ns=3_000_000))
    assert np.allclose(still.true_position_at(10**9), still.position_at(10**9))


@pytest.mark.parametrize(("change", "field"), [
    ({"layers": [{"thickness_mm": -1.0, "sound_speed_m_s": 1000}]}, "sim.layers.0.thickness_mm"),
    ({"elements": {"dead": [64]}}, "sim.elements.dead.0"),
    ({"aberration": {"rms_ns": 5.0, "correlation_mm": 0}}, "sim.aberration.correlation_mm"),
    ({"assumed_sound_speed_m_s": 1200}, "sim.assumed_sound_speed_m_s"),
    ({"tool": {"holder": {"offset_mm": 5, "amplitude": [0.3, 0.1]}}}, "sim.tool.holder"),
    ({"reflectors": [{"point_mm": [30, 0, 40], "normal": [0, 0, 0], "coefficient": 0.79}]}, "sim.reflectors.0"),
    ({"robot_errors": {"pose_lag_ms": -3}}, "sim.robot_errors.pose_lag_ms"),
])
def test_a_bad_bench_key_exits_2_naming_the_field(tmp_path, monkeypatch, change, field):
    from typer.testing import CliRunner

    import hil.session
    from hil.cli import app

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("devices were built for bad input")

    monkeypatch.setattr(hil.session, "build_devices", refuse)
    data = yaml.safe_load((ROOT / "protocols" / "sim_rig_bench.yaml").read_text())
    data["sim"] |= change
    rig = tmp_path / "rig.yaml"
    rig.write_text(yaml.safe_dump(data))
    result = CliRunner().invoke(app, ["run", str(ROOT / "protocols" / "lateral_sweep.yaml"), "--rig", str(rig),
                                      "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert field in result.output and str(rig) in result.output
    assert not (tmp_path / "out").exists()


def test_the_bench_rig_turns_every_effect_on_and_the_default_rig_none():
    from hil.config import load_rig

    bench = load_rig(ROOT / "protocols" / "sim_rig_bench.yaml").sim
    default = load_rig(ROOT / "protocols" / "sim_rig.yaml").sim
    assert bench is not None and default is not None
    assert bench.sound_speed_m_s == 1482 and bench.assumed_sound_speed_m_s == 1540
    assert bench.tool is not None
    on = [bench.layers, bench.aberration.rms_ns, bench.tool.holder, bench.tool.tip.length_mm,
          bench.reflectors, bench.noise_floor_counts, bench.pickup.amplitude_counts, bench.elements.gain_sd_db,
          bench.elements.dead, bench.laser_energy_sd, bench.robot_errors.repeatability_mm,
          bench.robot_errors.path_error_mm, bench.robot_errors.pose_lag_ms, any(bench.robot_errors.tcp_offset_error_mm)]
    assert all(on)
    off = [default.layers, default.aberration.rms_ns, default.tool, default.reflectors, default.noise_floor_counts,
           default.pickup.amplitude_counts, default.elements.gain_sd_db, default.elements.dead,
           default.laser_energy_sd, default.robot_errors.pose_lag_ms, any(default.robot_errors.tcp_offset_error_mm)]
    assert not any(off)
