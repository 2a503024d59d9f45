"""UR stops as the controller has them: each kind decoded into its named cause, on /events (read back
with rosbags), and the way back: what the operator does on the pendant, and the control script that
a stop ended, uploaded again. The driver parts run ur_rtde itself against the simulated controller.

ur_rtde always uses port 30004, so each controller takes a loopback address of its own (127.0.0.8x).
"""

from __future__ import annotations

import math
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from drivers.clock import WallClock
from drivers.interfaces import DeviceError, RobotFault, TcpPose
from drivers.robot.ur5e import UR5eRobot
from drivers.robot.ur_safety import RobotMode, decode_safety
from hil.acquisition import Acquisition, RunAborted
from hil.cli import app
from hil.config import load_protocol, load_rig
from hil.recording.writer import Recorder
from hil.rig import RigDevices
from sim_backends.clock import SimClock
from sim_backends.robot import SimRobot
from sim_backends.rtde_controller import STOPS, SimRTDEController

ROOT = Path(__file__).resolve().parents[1]
TARGET = TcpPose(0.4, -0.1, 0.3, 0.0, math.pi, 0.0)

# each stop kind: the cause named first, and the others a real controller reports with it
EXPECTED: dict[str, tuple[str, ...]] = {
    "protective_stop": ("protective_stop",),
    "safeguard_stop": ("safeguard_stop",),
    "emergency_stop_robot": ("emergency_stop_robot", "powered_off"),
    "emergency_stop_system": ("emergency_stop_system", "powered_off"),
    "safety_violation": ("safety_violation", "powered_off"),
    "safety_fault": ("safety_fault", "powered_off"),
    "powered_off": ("powered_off",),
}


def test_every_stop_kind_is_covered() -> None:
    assert set(EXPECTED) == set(STOPS)


@pytest.mark.parametrize("stop", sorted(STOPS))
def test_decoding_names_each_stop(stop: str) -> None:
    safety_mode, status_bits, robot_mode, _ = STOPS[stop]
    causes = decode_safety(RobotMode.RUNNING if robot_mode is None else robot_mode, safety_mode, status_bits)
    assert tuple(c.code for c in causes) == EXPECTED[stop]
    assert all(c.text and c.action for c in causes)


def test_a_ready_arm_has_no_cause_and_unknown_modes_are_named() -> None:
    assert decode_safety(7, 1, 0b1) == ()
    assert decode_safety(7, 2, 0b10) == ()                      # reduced mode runs
    assert [c.code for c in decode_safety(5, 1, 0b1)] == ["brakes_engaged"]
    (unknown,) = decode_safety(42, 1, 0b1)
    assert unknown.code == "controller_not_ready" and "unknown 42" in unknown.text
    # the e-stop bit alone, as an older controller may set it
    assert [c.code for c in decode_safety(7, 1, 1 << 7)] == ["emergency_stop"]


# -- /events -----------------------------------------------------------------------------------


@pytest.mark.parametrize("stop", sorted(STOPS))
def test_each_stop_kind_goes_to_events_with_its_cause(tmp_path: Path, read_mcap: Any, stop: str) -> None:
    """The sim arm in each stop: the acquisition's robot check aborts and records the named causes."""
    rig = load_rig(ROOT / "protocols" / "sim_rig.yaml")
    protocol = load_protocol(ROOT / "protocols" / "lateral_sweep.yaml")
    clock = SimClock()
    robot = SimRobot(clock, [0.45, 0.0, 0.05])
    robot.connect()
    devices = RigDevices(clock, robot, laser=None, trigger=None, scanner=None)  # type: ignore[arg-type]
    recorder = Recorder(tmp_path / "recording.mcap")
    acq = Acquisition(rig, devices, tracker=None, recorder=recorder,  # type: ignore[arg-type]
                      watchdog=protocol.watchdog, prf_hz=10.0)
    acq.check_robot("sweeping")  # healthy: nothing happens
    robot.trip(stop)
    with pytest.raises(RunAborted, match="robot fault while sweeping") as info:
        acq.check_robot("sweeping")
    acq.report_robot_safety()  # once only, however often it is asked
    recorder.close()
    evs = [m for _, _, m in read_mcap(tmp_path / "recording.mcap")["/events"]]
    assert [e.code for e in evs] == [f"robot_{code}" for code in EXPECTED[stop]]
    assert len({e.level for e in evs}) == 1  # all at the error level
    for e in evs:
        what, action = e.text.split(". To do: ")
        assert what in str(info.value) and action


def test_a_run_aborts_on_an_emergency_stop_and_records_its_cause(tmp_path: Path, read_mcap: Any) -> None:
    protocol = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    protocol["sweep"].update(cycles=1, length_mm=12.0)
    rig = yaml.safe_load((ROOT / "protocols" / "sim_rig.yaml").read_text())
    rig["sim"]["faults"] = [{"kind": "robot_safety_stop", "stop": "emergency_stop_robot", "at_s": 0.5}]
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(protocol))
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(rig))
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["run", str(tmp_path / "p.yaml"), "--rig", str(tmp_path / "rig.yaml"),
                                      "--out", str(out), "--quiet"])
    assert result.exit_code == 1, result.output
    evs = [m for _, _, m in read_mcap(out / "recording.mcap")["/events"]]
    codes = [e.code for e in evs]
    assert codes.count("robot_emergency_stop_robot") == 1 and codes.count("robot_powered_off") == 1
    estop = next(e for e in evs if e.code == "robot_emergency_stop_robot")
    assert "pendant's emergency-stop button" in estop.text and "power" in estop.text
    abort = next(e for e in evs if e.code == "abort")
    assert "emergency stop (robot)" in abort.text
    assert [e.text.split(" ")[0] for e in evs if e.code == "safe_stop"] == ["stop_emission", "stop_robot",
                                                                            "disarm_laser"]
    assert codes.index("robot_emergency_stop_robot") < codes.index("abort")


# -- the driver against ur_rtde and the simulated controller --------------------------------------


@pytest.fixture
def controller(sim_controllers: Callable[..., SimRTDEController]) -> Callable[..., SimRTDEController]:
    """Started controllers on addresses of their own (127.0.0.80+n), always stopped."""
    return lambda n, **kwargs: sim_controllers(f"127.0.0.{80 + n}", **kwargs)


def dashboard(host: str, *commands: str) -> list[str]:
    """What the operator (or a script) would type to the dashboard server, and its replies."""
    with socket.create_connection((host, 29999), timeout=2.0) as sock:
        f = sock.makefile("rwb")
        assert f.readline().startswith(b"Connected: Universal Robots Dashboard Server")
        replies = []
        for command in commands:
            f.write(command.encode() + b"\n")
            f.flush()
            replies.append(f.readline().decode().strip())
        return replies


def wait_for(cond: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def codes(ur: UR5eRobot) -> tuple[str, ...]:
    return tuple(c.code for c in ur.state().causes)


# how an operator brings the arm back from each stop (the pendant's buttons; the dashboard's words)
def _release(ctl: SimRTDEController, stop: str) -> None:
    if stop == "protective_stop":
        replies = dashboard(ctl.host, "unlock protective stop")
        assert replies == ["Cannot unlock protective stop until 5s after occurrence. Always inspect cause of "
                           "protective stop before unlocking"]
        time.sleep(0.25)  # this controller's unlock delay
        assert dashboard(ctl.host, "unlock protective stop", "close safety popup") == [
            "Protective stop releasing", "closing safety popup"]
    elif stop == "safeguard_stop":
        ctl.release_safeguard()
    else:
        if stop.startswith("emergency_stop"):
            ctl.release_emergency_stop()
        elif stop in ("safety_violation", "safety_fault"):
            assert dashboard(ctl.host, "restart safety") == ["Restarting safety"]
        assert dashboard(ctl.host, "power on", "brake release") == ["Powering on", "Brake releasing"]


def test_each_stop_ends_or_holds_the_script_and_the_way_back(controller: Any) -> None:
    """One connection through every stop kind: the named cause while it lasts, the script ended after
    the release (the safeguard stop holds and resumes it), and recover_control() re-uploading it."""
    ctl = controller(0, unlock_delay_s=0.2)
    ur = UR5eRobot(ctl.host, WallClock(), 500.0)
    try:
        ur.connect()
        assert ctl.scripts_received == 1 and ur.state().healthy
        for stop in STOPS:
            ctl.trip(stop)
            assert wait_for(lambda s=stop: codes(ur) == EXPECTED[s]), (stop, codes(ur))
            state = ur.state()
            assert not state.healthy and not state.program_running
            with pytest.raises(RobotFault, match=EXPECTED[stop][0].split("_")[0]):
                ur.move_linear(TARGET, 0.05, 0.5)
            with pytest.raises(RobotFault, match="To do: "):  # nothing is uploaded while the stop lasts
                ur.recover_control()
            uploads = ctl.scripts_received
            _release(ctl, stop)
            assert wait_for(lambda: codes(ur) == ()), (stop, codes(ur))
            if stop == "safeguard_stop":  # a safeguard reset resumes the held program
                assert wait_for(lambda: ur.state().program_running)
                assert ur.recover_control() == "control script running"
                assert ctl.scripts_received == uploads
            else:  # released, but the script stays ended until it is uploaded again
                time.sleep(0.05)
                assert not ur.state().program_running and not ctl.program_running
                with pytest.raises(RobotFault, match="control script not running"):
                    ur.move_linear(TARGET, 0.05, 0.5)
                assert "re-uploaded" in ur.recover_control()
                assert ctl.scripts_received == uploads + 1 and ctl.program_running
            assert wait_for(lambda: ur.state().healthy)
            ur.move_linear(TARGET, 0.05, 0.5)  # commands are acknowledged again
    finally:
        ur.close()


def test_connect_refuses_an_arm_in_a_stop_and_the_next_connect_uploads_the_script(controller: Any) -> None:
    ctl = controller(1, unlock_delay_s=0.0)
    first = UR5eRobot(ctl.host, WallClock(), 500.0)
    first.connect()
    ctl.trip("protective_stop")
    first.close()  # the run ended in the stop
    ur = UR5eRobot(ctl.host, WallClock(), 500.0)
    uploads = ctl.scripts_received
    with pytest.raises(RobotFault, match=r"protective stop.*To do: .*Enable robot"):
        ur.connect()
    assert ctl.scripts_received == uploads  # no control interface, no script while stopped
    assert ur.state().connected is False
    assert dashboard(ctl.host, "unlock protective stop") == ["Protective stop releasing"]
    try:
        ur.connect()
        assert "was not running (runtime state PAUSED" in ur.script_note
        assert ctl.scripts_received == uploads + 1 and ur.state().healthy
    finally:
        ur.close()


def test_local_mode_is_refused_with_what_to_do_on_the_pendant(controller: Any) -> None:
    ctl = controller(2, remote_control=False, program_running=False)
    with socket.create_connection((ctl.host, 30003), timeout=2.0) as sock:  # a program sent in Local mode
        sock.sendall(b"def hil_probe():\n  textmsg(1)\nend\n")
    assert wait_for(lambda: ctl.scripts_received == 1)
    assert not ctl.program_running
    assert dashboard(ctl.host, "is in remote control", "power on") == [
        "false", "Command is not allowed due to safety reasons, please switch robot to Remote Control mode and "
        "reconnect to port 29999"]
    ur = UR5eRobot(ctl.host, WallClock(), 500.0)
    with pytest.raises(DeviceError, match=r"Local mode.*Remote Control"):
        ur.connect()
    assert ctl.scripts_received == 1  # refused before ur_rtde sent its script
    ctl.set_remote_control(True)
    try:
        ur.connect()
        assert ur.state().healthy
    finally:
        ur.close()


def test_doctor_tells_the_operator_and_then_reuploads(controller: Any, tmp_path: Path) -> None:
    """`hil doctor` on a rig whose arm is in a protective stop: the robot not ready, with the pendant's
    step; after the release the robot is ready again, its control script uploaded anew."""
    from hil.doctor import NOT_READY, READY, diagnose

    ctl = controller(3, unlock_delay_s=0.0)
    ctl.trip("protective_stop")
    rig = yaml.safe_load((ROOT / "protocols" / "lab_rig.example.yaml").read_text())
    rig["robot"]["host"] = ctl.host
    rig["laser"]["port"] = str(tmp_path / "no-such-tty")
    rig["trigger"]["port"] = str(tmp_path / "no-such-box")
    rig["scanner"].update(host="127.0.0.1", port=9)
    (tmp_path / "lab.yaml").write_text(yaml.safe_dump(rig))
    lab = load_rig(tmp_path / "lab.yaml")
    protocol = load_protocol(ROOT / "protocols" / "lateral_sweep.yaml")
    robot = diagnose(lab, protocol)[0]
    assert robot.device == "robot" and robot.status == NOT_READY
    assert "protective stop" in robot.detail and "Enable robot" in robot.detail
    ctl.release_protective_stop()
    robot = diagnose(lab, protocol)[0]
    assert robot.status == READY, robot.detail
    assert "was not running (runtime state PAUSED" in robot.detail and ctl.program_running
