"""Spatial and temporal calibration: the solvers on synthetic data, then `hil calibrate` end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from calibration.pattern import CalibrationSpec, find_image_plane, predict_offset
from calibration.spatial import (
    DegeneratePointSet,
    ElevationFitError,
    fit_elevation_peak,
    pose_difference,
    solve_rigid,
    solve_rigid_robust,
)
from calibration.temporal import LagEstimationError, estimate_lag
from drivers.geometry import RigidTransform, rotation_from_rotation_vector
from drivers.motion import TrapezoidProfile
from hil.calibration_file import load_calibration
from hil.cli import app
from hil.config import load_protocol, load_rig

ROOT = Path(__file__).resolve().parents[1]
LAG_RIG = ROOT / "protocols" / "sim_rig_misaligned_lag.yaml"
MISALIGNED_RIG = ROOT / "protocols" / "sim_rig_misaligned.yaml"
PROTOCOL = ROOT / "protocols" / "lateral_sweep.yaml"


def _random_transform(rng: np.random.Generator) -> RigidTransform:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rotation = rotation_from_rotation_vector(axis * rng.uniform(0, math.pi))
    return RigidTransform(rotation, rng.uniform(-0.5, 0.5, size=3))


def _rotation_error_deg(a: RigidTransform, b: RigidTransform) -> float:
    return math.degrees(float(np.linalg.norm(a.inverse().compose(b).rotation_vector())))


# -- the spatial solver -------------------------------------------------------------------------


@pytest.mark.parametrize("planar", [False, True])
def test_solver_recovers_random_transforms_from_noisy_points(planar):
    rng = np.random.default_rng(1234)
    noise_m = 20e-6
    for _ in range(25):
        truth = _random_transform(rng)
        n = int(rng.integers(8, 30))
        probe = rng.uniform([-0.02, -0.005, 0.03], [0.02, 0.005, 0.05], size=(n, 3))
        if planar:   # what calibration measures: points in the image plane, elevation 0
            probe[:, 1] = 0.0
        base = truth.apply(probe) + rng.normal(scale=noise_m, size=(n, 3))
        fit = solve_rigid(base, probe)
        assert _rotation_error_deg(fit.probe_in_base, truth) < 0.2
        # the probe origin is ~40 mm from the points, so rotation noise moves it a little
        assert np.linalg.norm(fit.probe_in_base.translation_m - truth.translation_m) < 0.2e-3
        assert fit.n_points == n
        assert fit.rms_residual_mm == pytest.approx(noise_m * 1e3 * math.sqrt(3), rel=0.6)
        assert fit.max_residual_mm >= fit.rms_residual_mm
        assert np.linalg.det(fit.probe_in_base.rotation) == pytest.approx(1.0)


def test_solver_is_exact_without_noise():
    rng = np.random.default_rng(5)
    truth = _random_transform(rng)
    probe = np.array([[0.0, 0, 0.03], [0.02, 0, 0.03], [0.0, 0, 0.05]])
    fit = solve_rigid(truth.apply(probe), probe)
    assert np.allclose(fit.probe_in_base.matrix(), truth.matrix(), atol=1e-12)
    assert fit.rms_residual_mm < 1e-9


@pytest.mark.parametrize(("probe", "message"), [
    ([[0.0, 0, 0.03], [0.01, 0, 0.03]], "at least 3 non-collinear points"),
    ([], "at least 3"),
    ([[0.0, 0, 0.03], [0.01, 0, 0.04], [0.02, 0, 0.05], [0.03, 0, 0.06]], "collinear"),
    ([[0.01, 0, 0.03]] * 5, "coincide"),
])
def test_degenerate_point_sets_are_refused(probe, message):
    probe = np.asarray(probe, dtype=float).reshape(-1, 3)
    base = probe + np.array([0.45, 0.0, 0.1])
    with pytest.raises(DegeneratePointSet, match=message):
        solve_rigid(base, probe)


def test_nearly_collinear_points_are_refused_and_mismatched_sets_too():
    line = np.array([[x, 0.0, 0.04] for x in np.linspace(-0.02, 0.02, 9)])
    line[4, 2] += 1e-6   # 1 µm off a 40 mm line
    with pytest.raises(DegeneratePointSet, match="collinear"):
        solve_rigid(line, line)
    good = np.array([[0.0, 0, 0.03], [0.02, 0, 0.03], [0.0, 0, 0.05]])
    with pytest.raises(DegeneratePointSet, match="matched pairs"):
        solve_rigid(good, good[:2])
    with pytest.raises(DegeneratePointSet, match=r"\(n, 3\)"):
        solve_rigid(good[:, :2], good[:, :2])


def test_outliers_are_rejected():
    rng = np.random.default_rng(7)
    truth = _random_transform(rng)
    probe = np.array([[x, 0.0, z] for x in np.linspace(-0.019, 0.019, 5) for z in (0.03, 0.04, 0.05)])
    base = truth.apply(probe) + rng.normal(scale=15e-6, size=probe.shape)
    base[4] += [0.004, -0.002, 0.001]                       # a wrong localisation: 4.6 mm off
    plain = solve_rigid(base, probe)
    robust = solve_rigid_robust(base, probe)
    assert not robust.inliers[4] and robust.inliers.sum() == len(probe) - 1
    assert robust.rms_residual_mm < 0.05 < plain.rms_residual_mm
    assert _rotation_error_deg(robust.probe_in_base, truth) < 0.05


def test_pose_difference_names_the_probe_axes():
    nominal = RigidTransform.from_mm_deg([450, 0, 100], [180, 0, 0])
    shifted = nominal.compose(RigidTransform.from_mm_deg([0.5, -1.0, 2.0], [0.0, 0.3, 0.0]))
    d = pose_difference(shifted, nominal)
    assert (d["lateral_mm"], d["elevation_mm"], d["axial_mm"]) == pytest.approx((0.5, -1.0, 2.0))
    assert d["about_elevation_deg"] == pytest.approx(0.3)
    assert d["about_lateral_deg"] == pytest.approx(0.0, abs=1e-9)


def test_elevation_peak_of_a_noisy_gaussian_profile():
    rng = np.random.default_rng(3)
    offsets = np.arange(-6e-3, 6.01e-3, 1e-3)
    for peak in (-2.3e-3, 0.0, 1.7e-3):
        profile = 1000 * np.exp(-0.5 * ((offsets - peak) / 1.3e-3) ** 2) * rng.normal(1.0, 0.04, offsets.size)
        assert fit_elevation_peak(offsets, profile) == pytest.approx(peak, abs=0.06e-3)
    with pytest.raises(ElevationFitError, match="edge of the scanned range"):
        fit_elevation_peak(offsets, np.exp(-0.5 * ((offsets - 8e-3) / 1.3e-3) ** 2))
    with pytest.raises(ElevationFitError, match="no signal"):
        fit_elevation_peak(offsets, np.zeros_like(offsets))


# -- the temporal solver ------------------------------------------------------------------------


def _periodic_robot(t_s: np.ndarray, amplitude_m: float = 0.01, speed: float = 0.02, accel: float = 0.2) -> np.ndarray:
    """Back-and-forth legs of 2 x amplitude with trapezoidal profiles, as the sim robot moves."""
    leg = TrapezoidProfile(2 * amplitude_m, speed, accel)
    k = np.floor(t_s / leg.duration_s).astype(int)
    s = np.array([leg.distance_m(float(v)) for v in t_s - k * leg.duration_s])
    return np.where(k % 2 == 0, -amplitude_m + s, amplitude_m - s)


@pytest.mark.parametrize("lag_ms", [30.0, -12.3, 0.0, 47.6])
def test_lag_recovered_from_synthetic_signals(lag_ms):
    rng = np.random.default_rng(11)
    robot_t = np.arange(0, 7.0, 0.002)
    robot_x = _periodic_robot(robot_t)
    true_t = np.arange(0.35, 6.6, 0.1) + 0.0123          # pulse instants on the robot clock
    tracked = _periodic_robot(true_t) + rng.normal(scale=20e-6, size=true_t.size)
    tracked[7] += 0.012                                    # an artifact chosen once
    stamps = true_t - lag_ms / 1000.0                      # the scanner's stamps run behind
    est = estimate_lag((stamps * 1e9).astype(np.int64), tracked, (robot_t * 1e9).astype(np.int64), robot_x)
    assert est.lag_ms == pytest.approx(lag_ms, abs=0.5)
    assert est.correlation > 0.999
    assert est.n_frames == true_t.size - 1


def test_lag_needs_motion():
    t = np.arange(0, 5, 0.1)
    with pytest.raises(LagEstimationError, match="no motion"):
        estimate_lag((t * 1e9).astype(np.int64), np.zeros_like(t), (t * 1e9).astype(np.int64), np.zeros_like(t))
    with pytest.raises(LagEstimationError, match="at least 10"):
        estimate_lag([0, 1], [0.0, 1.0], [0, 1], [0.0, 1.0])


# -- the elevation search, on a synthetic beam profile -------------------------------------------


@pytest.mark.parametrize("plane_mm", [-11.0, -0.4, 2.3, 9.0])
def test_elevation_search_widens_towards_the_peak_and_finds_the_plane(plane_mm):
    spec = CalibrationSpec()
    visited: list[float] = []

    def profile(offsets_m, n_frames):
        visited.extend(offsets_m.tolist())
        return 1000.0 * np.exp(-0.5 * ((offsets_m - plane_mm / 1000.0) / 2.0e-3) ** 2)

    found = find_image_plane(profile, 0.0, spec)
    assert found.offset_m * 1000.0 == pytest.approx(plane_mm, abs=0.01)
    assert max(abs(v) for v in visited) <= spec.max_elevation_offset_mm / 1000.0 + 1e-9


def test_elevation_search_without_a_peak_in_reach_fails_clearly():
    with pytest.raises(ElevationFitError, match="no amplitude peak within"):
        find_image_plane(lambda offsets_m, n: np.zeros(len(offsets_m)), 0.0, CalibrationSpec())


def test_the_next_search_starts_where_the_plane_found_so_far_predicts():
    assert predict_offset([], 0.01, 0.04) == 0.0
    tilted = [(x, z, 0.001 + 0.05 * x - 0.02 * z) for x, z in ((-0.01, 0.03), (0.01, 0.03), (0.0, 0.05))]
    assert predict_offset(tilted, 0.02, 0.06) == pytest.approx(0.001 + 0.05 * 0.02 - 0.02 * 0.06)


# -- hil calibrate --------------------------------------------------------------------------------


def test_calibrate_refuses_bad_input(tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["calibrate", "--rig", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "c.json")])
    assert r.exit_code == 2 and "file not found" in r.output
    r = runner.invoke(app, ["calibrate", "--rig", str(MISALIGNED_RIG), "--out", str(tmp_path / "c.txt")])
    assert r.exit_code == 2 and ".json" in r.output
    (tmp_path / "taken.json").write_text("{}")
    r = runner.invoke(app, ["calibrate", "--rig", str(MISALIGNED_RIG), "--out", str(tmp_path / "taken.json")])
    assert r.exit_code == 2 and "already exists" in r.output


@pytest.mark.slow
def test_hil_calibrate_end_to_end_meets_the_accuracy(tmp_path, read_mcap):
    """The misaligned rig with scanner stamps 30 ms late: pose and lag against the world's truth."""
    out = tmp_path / "cal.json"
    result = CliRunner().invoke(app, ["calibrate", "--rig", str(LAG_RIG), "--out", str(out), "--seed", "0",
                                      "--quiet"])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    rig = load_rig(LAG_RIG)
    assert rig.sim is not None
    for key in ("probe_pose_in_base", "matrix", "rms_residual_mm", "max_residual_mm", "lag_ms", "n_points",
                "misalignment_vs_nominal", "rig", "created", "recording"):
        assert key in data, key
    assert data["rig"] == rig.name and data["n_points"] >= 15
    truth = rig.sim.probe_pose_in_base.transform()
    from_matrix = RigidTransform.from_matrix(np.array(data["matrix"]))
    from_pose = RigidTransform.from_mm_deg(data["probe_pose_in_base"]["translation_mm"],
                                           data["probe_pose_in_base"]["rotation_deg"])
    assert np.allclose(from_matrix.matrix(), from_pose.matrix(), atol=1e-6)
    err = pose_difference(from_matrix, truth)        # per axis of the true probe frame
    assert abs(err["about_elevation_deg"]) <= 0.2                       # in-plane rotation
    assert abs(err["about_lateral_deg"]) <= 1.0 and abs(err["about_axial_deg"]) <= 1.0
    assert abs(err["lateral_mm"]) <= 0.2 and abs(err["axial_mm"]) <= 0.2  # in-plane translation
    assert abs(err["elevation_mm"]) <= 0.5
    assert abs(data["lag_ms"] - rig.sim.scanner_lag_ms) <= 2.0
    # the nominal pose really was a few degrees and millimetres off
    off = data["misalignment_vs_nominal"]
    assert max(abs(off[k]) for k in ("about_lateral_deg", "about_elevation_deg", "about_axial_deg")) > 2.0
    assert data["rms_residual_mm"] < 0.1 and data["experiment_s"] < 180.0
    # a run on that rig takes the file
    cal = load_calibration(out, rig, load_protocol(PROTOCOL))
    assert cal.lag_ms == pytest.approx(data["lag_ms"])
    # the calibration's own run is recorded beside the file, readable without this project's code
    assert Path(data["recording"]) == out.with_suffix(".mcap")
    rec = read_mcap(out.with_suffix(".mcap"))
    for topic in ("/tf", "/tf_static", "/scanner/channel_data", "/tracking/tip", "/events", "/laser/pulse"):
        assert rec.get(topic), topic
    static = rec["/tf_static"][0][2].transforms[0]
    nominal = rig.nominal_probe_pose_in_base.transform()
    assert static.transform.translation.z == pytest.approx(nominal.translation_m[2])
    codes = [m.code for _, _, m in rec["/events"]]
    assert {"calibration_start", "elevation_peak", "spatial_solved", "lag_solved"} <= set(codes)
    assert codes[-1] == "run_complete"
