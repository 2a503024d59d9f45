"""The calibration run: the robot visits the pattern of `calibration.pattern` around the sweep
region, the scanner localises the tip at each point, and the probe pose and the scanner lag are
solved by `calibration.spatial` and `calibration.temporal` from what was measured.

It works on any rig through `hil.acquisition.Acquisition`, exactly like a sweep: emission only
while the robot dwells at a point (off during every move) or during the periodic motion of the
temporal part, the same safety state machine, the same recording (/tf, /tf_static with the
nominal pose in force, frames, tips, events).

The pattern, starting from the rig's nominal probe pose:
1. Elevation searches at a few points spread over the region (lateral x axial): the tip steps
   along the nominal elevation direction, a coarse scan then a fine one around its peak
   (`pattern.find_image_plane`); the offset where the tip's coherent amplitude peaks is in the
   image plane. The tip dwells there and is localised: a matched pair whose probe elevation is
   0 by construction. These pairs alone fix the whole pose (`spatial.solve_rigid`).
2. An in-plane grid over the sweep region, placed in the plane found in 1, refines the
   in-plane part (lateral, axial, rotation about elevation) with many more pairs; the final
   solve over all pairs rejects outliers.
3. A periodic lateral motion in the calibrated plane gives the lag between the scanner's frame
   stamps and the robot's pose stamps (`temporal.estimate_lag`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from calibration import pattern
from calibration.pattern import (
    CalibrationResult,
    CalibrationSpec,
    PointMeasurement,
    coherent_amplitude,
    find_image_plane,
    predict_offset,
)
from calibration.spatial import DegeneratePointSet, ElevationFitError, solve_rigid, solve_rigid_robust
from calibration.temporal import LagEstimate, LagEstimationError, estimate_lag
from drivers.geometry import RigidTransform, rotation_from_euler_xyz_deg, rotation_vector_from_rotation
from drivers.interfaces import PathWaypoint, PoseSample, TcpPose
from hil.acquisition import Acquisition, FrameRecord, RunAborted, RunContext, RunStats
from hil.config import Protocol, Rig
from hil.plan import PreflightError, plan_sweep, preflight
from hil.recording.writer import Recorder
from hil.rig import RigDevices
from hil.tracking.tracker import Tracker

FloatArray = npt.NDArray[np.float64]

__all__ = ["CalibrationProcedure", "grid_points", "preflight_calibration", "search_points"]

ProgressFn = Callable[[str, float], None]


class _CalibrationAcquisition(Acquisition):
    """An `Acquisition` that also keeps the robot's pose samples, for the temporal calibration."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.pose_log: list[PoseSample] = []

    def drain_poses(self) -> list[PoseSample]:
        samples = super().drain_poses()
        self.pose_log.extend(samples)
        return samples


def _tool_rotvec(rig: Rig) -> tuple[float, float, float]:
    return rotation_vector_from_rotation(rotation_from_euler_xyz_deg(rig.tool_rotation_deg))


class CalibrationProcedure:
    def __init__(
        self,
        protocol: Protocol,
        rig: Rig,
        devices: RigDevices,
        tracker: Tracker,
        recorder: Recorder,
        context: RunContext,
        spec: CalibrationSpec | None = None,
        progress: ProgressFn | None = None,
    ) -> None:
        self.protocol, self.rig, self.context = protocol, rig, context
        self.spec = spec or CalibrationSpec()
        self.nominal = rig.nominal_probe_pose_in_base.transform()
        self.acq = _CalibrationAcquisition(rig, devices, tracker, recorder, protocol.watchdog, protocol.laser.prf_hz)
        self.stats: RunStats = self.acq.stats
        self.event = self.acq.event
        self._progress = progress
        self._rotvec = _tool_rotvec(rig)
        self.result: CalibrationResult | None = None
        self.points: list[PointMeasurement] = []
        self.searches_failed: list[str] = []

    def search_points(self) -> list[tuple[float, float]]:
        return search_points(self.protocol, self.spec)

    def grid_points(self) -> list[tuple[float, float]]:
        return grid_points(self.protocol, self.spec)

    def _centre_m(self) -> tuple[float, float]:
        return _centre_m(self.protocol)

    # -- the run --------------------------------------------------------------------------------
    def run(self) -> str | None:
        """Calibrate; returns None on success (`self.result` is set), or the one-line cause of an abort."""
        preflight_calibration(self.protocol, self.rig, self.spec)
        return self.acq.run(self._calibrate, self.context, self.nominal, "calibration complete")

    def _calibrate(self) -> None:
        acq, p = self.acq, self.protocol
        acq.arm(p.laser.wavelength_nm)
        searches = self.search_points()
        grid = self.grid_points()
        total = len(searches) + len(grid) + 1
        done = 0
        acq.event("info", "calibration_start", f"{len(searches)} elevation searches, {len(grid)} grid points, "
                  f"{self.spec.periodic_cycles} periodic cycles; from the nominal probe pose")
        # 1. elevation searches: points in the image plane, from the nominal pose
        found: list[tuple[float, float, float]] = []    # (lateral, axial, offset) in the nominal frame
        for lateral, axial in searches:
            predicted = predict_offset(found, lateral, axial)
            try:
                m = self._elevation_search(lateral, axial, predicted)
            except ElevationFitError as exc:
                text = f"elevation search at ({lateral * 1e3:.1f}, {axial * 1e3:.1f}) mm: {exc}"
                self.searches_failed.append(text)
                acq.event("warning", "elevation_search_failed", text)
            else:
                if m is not None:
                    self.points.append(m)
                    assert m.elevation_offset_mm is not None
                    found.append((lateral, axial, m.elevation_offset_mm / 1000.0))
            done += 1
            self._report(f"elevation search {done}/{len(searches)}", done / total)
        search_pts = [m for m in self.points if m.kind == "search"]
        try:
            first = solve_rigid([m.base_m for m in search_pts], [m.probe_m for m in search_pts])
        except DegeneratePointSet as exc:
            raise RunAborted(f"the elevation searches found too few in-plane points: {exc}") from exc
        acq.event("info", "plane_found", f"{len(search_pts)} in-plane points, rms residual "
                  f"{first.rms_residual_mm:.3f} mm")
        # 2. the in-plane grid, in the plane just found
        for lateral, axial in grid:
            target = first.probe_in_base.apply([lateral, 0.0, axial])
            m = self._measure_at(target, "grid", self.spec.dwell_frames)
            if m is not None:
                self.points.append(m)
            done += 1
            self._report(f"grid point {done - len(searches)}/{len(grid)}", done / total)
        base = np.array([m.base_m for m in self.points])
        probe = np.array([m.probe_m for m in self.points])
        try:
            fit = solve_rigid_robust(base, probe)
        except DegeneratePointSet as exc:
            raise RunAborted(f"calibration points unusable: {exc}") from exc
        rejected = int((~fit.inliers).sum())
        acq.event("info", "spatial_solved", f"{fit.n_points} points ({rejected} rejected), rms residual "
                  f"{fit.rms_residual_mm:.3f} mm, max {fit.max_residual_mm:.3f} mm")
        # 3. the lag, from a periodic lateral motion in the calibrated plane
        lag = self._temporal(fit.probe_in_base)
        self._report("periodic motion", 1.0)
        self.result = CalibrationResult(fit, list(self.points), lag, self.nominal, list(self.searches_failed))

    def _report(self, stage: str, fraction: float) -> None:
        if self._progress is not None:
            self._progress(stage, fraction)

    # -- motion and measurement ------------------------------------------------------------------
    def _move_to(self, base_m: npt.ArrayLike) -> None:
        point = np.asarray(base_m, dtype=np.float64)
        point_mm = tuple(float(v) * 1000.0 for v in point)
        if not self.rig.workspace_box_mm.contains_mm(point_mm):  # type: ignore[arg-type]
            raise RunAborted(f"calibration point {_fmt(point_mm)} mm (base) is outside the workspace box")
        a = self.protocol.approach
        self.acq.move_and_wait(self._pose(point), a.speed_mm_s / 1000.0, a.accel_mm_s2 / 1000.0)

    def _pose(self, point: FloatArray) -> TcpPose:
        return TcpPose(float(point[0]), float(point[1]), float(point[2]), *self._rotvec)

    def _dwell(self, n_frames: int, reason: str) -> list[FrameRecord]:
        acq = self.acq
        acq.start_emission(reason)
        try:
            records = [acq.acquire_one() for _ in range(n_frames)]
        finally:
            acq.stop_emission("dwell done")
        return records

    def _accepted(self, records: list[FrameRecord]) -> list[FrameRecord]:
        """Frames with a confident detection, minus those far from the point's median."""
        min_score = self.protocol.tracking.validity.min_score
        good = [r for r in records if r.result.tip.detected and r.result.tip.score >= min_score]
        if len(good) < 3:
            return good
        xz = np.array([(r.result.tip.lateral_m, r.result.tip.axial_m) for r in good])
        med = np.median(xz, axis=0)
        dist = np.linalg.norm(xz - med, axis=1)
        limit = max(4.0 * 1.4826 * float(np.median(dist)), 0.2e-3)
        return [r for r, d in zip(good, dist, strict=True) if d <= limit]

    def _measure_at(self, base_m: npt.ArrayLike, kind: str, n_frames: int,
                    elevation_offset_mm: float | None = None) -> PointMeasurement | None:
        self._move_to(base_m)
        where = self.acq.devices.robot.tcp_pose().position_m
        records = self._dwell(n_frames, f"{kind} point")
        good = self._accepted(records)
        if len(good) < self.spec.min_frames:
            self.event("warning", "calibration_point_dropped",
                       f"{kind} point at {_fmt(tuple(v * 1e3 for v in where))} mm: {len(good)} of {len(records)} "
                       f"frames usable (need {self.spec.min_frames})")
            return None
        xz = np.array([(r.result.tip.lateral_m, r.result.tip.axial_m) for r in good])
        mean = xz.mean(axis=0)
        spread = float(np.sqrt(np.mean(np.sum(np.square(xz - mean), axis=1)))) * 1000.0
        return PointMeasurement(kind, np.asarray(where, dtype=np.float64), np.array([mean[0], 0.0, mean[1]]),
                                len(good), len(records), spread, elevation_offset_mm)

    def _profile(self, lateral: float, axial: float, offsets_m: FloatArray, n_frames: int) -> FloatArray:
        """Mean coherent amplitude of the tip at each elevation offset (0 where nothing was detected)."""
        out = np.zeros(len(offsets_m))
        for i, o in enumerate(offsets_m):
            self._move_to(self.nominal.apply([lateral, float(o), axial]))
            good = self._accepted(self._dwell(n_frames, "elevation search"))
            if good:
                out[i] = float(np.mean([coherent_amplitude(r.frame, r.result.tip.lateral_m, r.result.tip.axial_m)
                                        for r in good]))
        return out

    def _elevation_search(self, lateral: float, axial: float, predicted_m: float) -> PointMeasurement | None:
        def profile(offsets_m: FloatArray, n_frames: int) -> FloatArray:
            return self._profile(lateral, axial, offsets_m, n_frames)

        found = find_image_plane(profile, predicted_m, self.spec)
        peak, coarse = found.offset_m, found.coarse_offset_m
        self.event("info", "elevation_peak", f"at ({lateral * 1e3:.1f}, {axial * 1e3:.1f}) mm: image plane at "
                   f"{peak * 1e3:+.3f} mm along the nominal elevation axis (coarse {coarse * 1e3:+.2f} mm)")
        return self._measure_at(self.nominal.apply([lateral, peak, axial]), "search", self.spec.dwell_frames,
                                peak * 1000.0)

    def _temporal(self, probe_in_base: RigidTransform) -> LagEstimate:
        acq, s = self.acq, self.spec
        cx, cz = self._centre_m()
        a = s.periodic_amplitude_mm / 1000.0
        start = probe_in_base.apply([cx - a, 0.0, cz])
        end = probe_in_base.apply([cx + a, 0.0, cz])
        for point in (start, end):
            point_mm = tuple(float(v) * 1000.0 for v in point)
            if not self.rig.workspace_box_mm.contains_mm(point_mm):  # type: ignore[arg-type]
                raise RunAborted(f"periodic motion end {_fmt(point_mm)} mm (base) is outside the workspace box")
        self._move_to(start)
        speed, accel = s.periodic_speed_mm_s / 1000.0, s.periodic_accel_mm_s2 / 1000.0
        waypoints = [PathWaypoint(self._pose(end if leg % 2 == 0 else start), speed, accel, 0.0)
                     for leg in range(2 * s.periodic_cycles)]
        acq.start_emission("periodic motion for the temporal calibration")
        records: list[FrameRecord] = []
        try:
            records += acq.acquire_for(s.periodic_lead_in_s)
            first_pose = len(acq.pose_log)
            acq.event("info", "periodic_start", f"{s.periodic_cycles} cycles of ±{s.periodic_amplitude_mm} mm at "
                      f"{s.periodic_speed_mm_s} mm/s")
            robot = acq.devices.robot
            robot.move_path(waypoints, asynchronous=True)
            while not robot.motion_done():
                records.append(acq.acquire_one())
                acq.check_robot("moving periodically")
            records += acq.acquire_for(s.periodic_lead_in_s)
        finally:
            acq.stop_emission("periodic motion done")
        min_score = self.protocol.tracking.validity.min_score
        good = [r for r in records if r.result.tip.detected and r.result.tip.score >= min_score]
        poses = acq.pose_log[max(first_pose - 1000, 0):]
        base_to_probe = probe_in_base.inverse()
        robot_x = base_to_probe.apply(np.array([p.pose.position_m for p in poses]))[:, 0]
        try:
            lag = estimate_lag([r.frame.t_ns for r in good], [r.result.tip.lateral_m for r in good],
                               [p.t_ns for p in poses], robot_x, max_lag_s=s.max_lag_ms / 1000.0)
        except LagEstimationError as exc:
            raise RunAborted(f"temporal calibration: {exc}") from exc
        acq.event("info", "lag_solved", f"scanner stamps {lag.lag_ms:+.2f} ms behind the robot's "
                  f"(correlation {lag.correlation:.4f}, {lag.n_frames} frames, rms {lag.rms_error_m * 1e3:.3f} mm)")
        return lag


# -- the pattern, in the probe frame (m), and its preflight -------------------------------------
def _centre_m(protocol: Protocol) -> tuple[float, float]:
    c = protocol.sweep.centre_mm
    return c[0] / 1000.0, c[2] / 1000.0


def search_points(protocol: Protocol, spec: CalibrationSpec) -> list[tuple[float, float]]:
    """(lateral, axial) of the elevation searches: spread over the protocol's sweep region."""
    return pattern.search_points(_centre_m(protocol), protocol.sweep.length_mm / 1000.0, spec)


def grid_points(protocol: Protocol, spec: CalibrationSpec) -> list[tuple[float, float]]:
    """(lateral, axial) of the in-plane grid: the protocol's sweep length, and around its depth."""
    return pattern.grid_points(_centre_m(protocol), protocol.sweep.length_mm / 1000.0, spec)


def preflight_calibration(protocol: Protocol, rig: Rig, spec: CalibrationSpec) -> None:
    """Refuse before anything connects: the protocol's own checks, then the pattern's reach and speeds."""
    nominal = rig.nominal_probe_pose_in_base.transform()
    preflight(protocol, rig, plan_sweep(protocol, rig, nominal))
    limits = rig.robot_limits
    problems = []
    if spec.periodic_speed_mm_s > limits.max_speed_mm_s or spec.periodic_accel_mm_s2 > limits.max_accel_mm_s2:
        problems.append(f"periodic motion at {spec.periodic_speed_mm_s} mm/s, {spec.periodic_accel_mm_s2} mm/s^2 "
                        "exceeds the rig's limits")
    e = spec.max_elevation_offset_mm / 1000.0
    a = spec.periodic_amplitude_mm / 1000.0
    cx, cz = _centre_m(protocol)
    reach = [(x, y, z) for x, z in search_points(protocol, spec) for y in (-e, e)]
    reach += [(x, 0.0, z) for x, z in grid_points(protocol, spec)]
    reach += [(cx - a, 0.0, cz), (cx + a, 0.0, cz)]
    for x, y, z in reach:
        point_mm = tuple(float(v) * 1000.0 for v in nominal.apply([x, y, z]))
        if not rig.workspace_box_mm.contains_mm(point_mm):  # type: ignore[arg-type]
            problems.append(f"calibration point at probe ({x * 1e3:.1f}, {y * 1e3:.1f}, {z * 1e3:.1f}) mm, "
                            f"base {_fmt(point_mm)} mm, is outside the workspace box")
            break
    if problems:
        raise PreflightError("; ".join(problems))


def _fmt(values: tuple[float, ...]) -> str:
    return "[" + ", ".join(f"{v:.1f}" for v in values) + "]"
