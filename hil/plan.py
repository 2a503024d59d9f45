"""The protocol as motion: the sweep path in the probe frame, moved into `base`, and preflight.

Preflight runs before anything connects (path, speeds, accelerations, laser settings) and once
more after connecting, for the approach from wherever the tool actually is, before it moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.geometry import RigidTransform, rotation_from_euler_xyz_deg, rotation_vector_from_rotation
from drivers.interfaces import PathWaypoint, TcpPose
from drivers.motion import TrapezoidProfile
from hil.config import Protocol, Rig


class PreflightError(Exception):
    """The protocol would leave the rig's limits; nothing has moved or emitted."""


@dataclass(frozen=True)
class SweepPlan:
    probe_in_base: RigidTransform
    start: TcpPose
    waypoints: tuple[PathWaypoint, ...]   # one per leg, each ending where the leg ends
    leg_duration_s: float

    @property
    def sweep_duration_s(self) -> float:
        return self.leg_duration_s * len(self.waypoints)


def _tcp_pose(position_m: np.ndarray, rotvec: tuple[float, float, float]) -> TcpPose:
    return TcpPose(float(position_m[0]), float(position_m[1]), float(position_m[2]), *rotvec)


def plan_sweep(protocol: Protocol, rig: Rig, probe_in_base: RigidTransform) -> SweepPlan:
    sweep = protocol.sweep
    centre_probe_m = np.asarray(sweep.centre_mm) / 1000.0
    half_m = sweep.length_mm / 2000.0
    lateral = np.array([1.0, 0.0, 0.0])
    start_m = probe_in_base.apply(centre_probe_m - half_m * lateral)
    end_m = probe_in_base.apply(centre_probe_m + half_m * lateral)
    rotvec = rotation_vector_from_rotation(rotation_from_euler_xyz_deg(rig.tool_rotation_deg))
    speed, accel = sweep.speed_mm_s / 1000.0, sweep.accel_mm_s2 / 1000.0
    waypoints = tuple(
        PathWaypoint(_tcp_pose(end_m if leg % 2 == 0 else start_m, rotvec), speed, accel, 0.0)
        for leg in range(sweep.n_legs)
    )
    leg = TrapezoidProfile(sweep.length_mm / 1000.0, speed, accel)
    return SweepPlan(probe_in_base, _tcp_pose(start_m, rotvec), waypoints, leg.duration_s)


def preflight(protocol: Protocol, rig: Rig, plan: SweepPlan) -> None:
    """Refuse, with every reason at once, a protocol the rig must not run."""
    problems: list[str] = []
    limits = rig.robot_limits
    for name, spec in (("sweep", protocol.sweep), ("approach", protocol.approach)):
        if spec.speed_mm_s > limits.max_speed_mm_s:
            problems.append(
                f"{name}.speed_mm_s = {spec.speed_mm_s} exceeds the rig's max_speed_mm_s = {limits.max_speed_mm_s}"
            )
        if spec.accel_mm_s2 > limits.max_accel_mm_s2:
            problems.append(
                f"{name}.accel_mm_s2 = {spec.accel_mm_s2} exceeds the rig's max_accel_mm_s2 = "
                f"{limits.max_accel_mm_s2}"
            )
    box = rig.workspace_box_mm
    for label, pose in [("sweep start", plan.start), *((f"leg {i + 1} end", w.pose) for i, w in
                                                       enumerate(plan.waypoints))]:
        point_mm = tuple(v * 1000.0 for v in pose.position_m)
        if not box.contains_mm(point_mm):  # type: ignore[arg-type]
            problems.append(
                f"{label} at {_fmt_mm(point_mm)} mm (base) is outside the workspace box "
                f"{_fmt_mm(box.min_mm)}..{_fmt_mm(box.max_mm)} mm"
            )
            break
    lo, hi = rig.laser_limits.wavelength_nm
    if not lo <= protocol.laser.wavelength_nm <= hi:
        problems.append(f"laser.wavelength_nm = {protocol.laser.wavelength_nm} is outside the rig's {lo}..{hi} nm")
    lo, hi = rig.laser_limits.prf_hz
    if not lo <= protocol.laser.prf_hz <= hi:
        problems.append(f"laser.prf_hz = {protocol.laser.prf_hz} is outside the rig's {lo}..{hi} Hz")
    if problems:
        raise PreflightError("; ".join(problems))


def check_approach(rig: Rig, current: TcpPose) -> None:
    """The straight approach from the current pose stays in the (convex) box iff its start does."""
    point_mm = tuple(v * 1000.0 for v in current.position_m)
    if not rig.workspace_box_mm.contains_mm(point_mm):  # type: ignore[arg-type]
        raise PreflightError(
            f"the tool tip is at {_fmt_mm(point_mm)} mm (base), outside the workspace box: "
            "jog it inside before running"
        )


def _fmt_mm(values: tuple[float, ...]) -> str:
    return "[" + ", ".join(f"{v:.1f}" for v in values) + "]"
