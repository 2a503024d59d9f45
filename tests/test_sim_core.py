"""The virtual clock, the trapezoidal robot and the sweep plan."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.geometry import RigidTransform
from drivers.interfaces import PathWaypoint, TcpPose
from drivers.motion import TrapezoidProfile
from hil.config import load_protocol, load_rig
from hil.plan import PreflightError, plan_sweep, preflight
from sim_backends.clock import SimClock
from sim_backends.robot import SimRobot

ROOT = Path(__file__).resolve().parents[1]


def test_clock_runs_timers_in_order_in_the_sleeping_thread():
    clock = SimClock()
    t0 = clock.now_ns()
    seen: list[tuple[str, int, int]] = []
    clock.call_every(100, lambda t: seen.append(("tick", t, clock.now_ns())), first_ns=t0 + 100)
    clock.call_at(t0 + 250, lambda t: seen.append(("once", t, clock.now_ns())))
    clock.sleep_until_ns(t0 + 300)
    assert [(k, t - t0) for k, t, _ in seen] == [("tick", 100), ("tick", 200), ("once", 250), ("tick", 300)]
    assert all(t == now for _, t, now in seen)           # a timer sees the clock at its own time
    assert clock.now_ns() == t0 + 300


def test_trapezoid_reaches_the_commanded_speed_and_length():
    p = TrapezoidProfile(0.038, 0.009, 0.5)
    assert p.duration_s == pytest.approx(0.038 / 0.009 + 0.009 / 0.5)
    assert p.distance_m(p.duration_s) == pytest.approx(0.038)
    assert p.speed_at(p.duration_s / 2) == pytest.approx(0.009)
    short = TrapezoidProfile(0.0001, 0.1, 0.5)  # never reaches cruise
    assert short.peak_speed_m_s < 0.1 and short.distance_m(short.duration_s) == pytest.approx(0.0001)


def test_sim_robot_follows_a_path_on_the_clock_and_samples_at_500_hz():
    clock = SimClock()
    robot = SimRobot(clock, [0.4, 0.0, 0.06])
    robot.connect()
    robot.drain_poses()
    target = TcpPose(0.41, 0.0, 0.06, np.pi, 0, 0)
    robot.move_path([PathWaypoint(target, 0.01, 0.5)], asynchronous=True)
    assert not robot.motion_done()
    clock.sleep_until_ns(robot.motion_end_ns())
    assert robot.motion_done()
    assert robot.tcp_pose().x_m == pytest.approx(0.41)
    samples = robot.drain_poses()
    assert np.all(np.diff([s.t_ns for s in samples]) == 2_000_000)
    xs = np.array([s.pose.x_m for s in samples])
    assert np.all(np.diff(xs) >= -1e-12) and xs[-1] == pytest.approx(0.41)
    v = np.diff(xs) / 0.002
    assert v.max() == pytest.approx(0.01, rel=1e-3)


def test_stop_decelerates_short_of_the_target():
    clock = SimClock()
    robot = SimRobot(clock, [0.4, 0.0, 0.06])
    robot.connect()
    robot.move_linear(TcpPose(0.5, 0.0, 0.06, np.pi, 0, 0), 0.1, 1.0, asynchronous=True)
    clock.sleep_s(0.5)
    robot.stop(decel_m_s2=2.0)
    clock.sleep_s(1.0)
    x = robot.tcp_pose().x_m
    assert robot.motion_done() and 0.43 < x < 0.46


def test_plan_is_in_the_probe_frame_and_preflight_checks_it():
    protocol = load_protocol(ROOT / "protocols" / "lateral_sweep.yaml")
    rig = load_rig(ROOT / "protocols" / "sim_rig.yaml")
    probe = RigidTransform.from_mm_deg([450, 0, 100], [180, 0, 0])
    plan = plan_sweep(protocol, rig, probe)
    assert len(plan.waypoints) == 14
    ends = np.array([probe.inverse().apply(w.pose.position_m) for w in plan.waypoints]) * 1000
    assert np.allclose(ends[0], [19, 0, 40]) and np.allclose(ends[1], [-19, 0, 40])
    assert np.allclose(probe.inverse().apply(plan.start.position_m) * 1000, [-19, 0, 40])
    preflight(protocol, rig, plan)
    far = RigidTransform.from_mm_deg([450, 0, 200], [180, 0, 0])   # the sweep would be 160 mm up
    with pytest.raises(PreflightError, match="outside the workspace box"):
        preflight(protocol, rig, plan_sweep(protocol, rig, far))
