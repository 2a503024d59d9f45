"""The command line: exit codes and messages for bad input, before anything connects."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

import hil.session
from hil.cli import app

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = ROOT / "protocols" / "lateral_sweep.yaml"
runner = CliRunner()


@pytest.fixture
def no_devices(monkeypatch):
    """Fail the test if anything tries to build (connect to) a rig."""

    def refuse(*args, **kwargs):
        raise AssertionError("devices were built for bad input")

    monkeypatch.setattr(hil.session, "build_devices", refuse)


def _protocol(tmp_path: Path, **sweep) -> Path:
    data = yaml.safe_load(PROTOCOL.read_text())
    data["sweep"].update(sweep)
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_schema_prints_both_json_schemas():
    result = runner.invoke(app, ["schema"])
    assert result.exit_code == 0
    schemas = json.loads(result.stdout)
    assert {"protocol", "rig"} <= schemas.keys()
    assert "sweep" in schemas["protocol"]["properties"]
    assert "workspace_box_mm" in schemas["rig"]["properties"]


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["run", "missing.yaml"], "missing.yaml: file not found"),
        (["run", str(PROTOCOL), "--rig", "nope.yaml"], "nope.yaml: file not found"),
        (["run", str(PROTOCOL), "--calibration", "nope.json"], "nope.json: calibration file not found"),
    ],
)
def test_missing_files_exit_2(args, expected, no_devices):
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert expected in " ".join(result.output.split())


def test_path_outside_workspace_is_refused_before_connecting(tmp_path, no_devices):
    result = runner.invoke(app, ["run", str(_protocol(tmp_path, length_mm=300)), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    text = " ".join(result.output.split())
    assert "preflight refused" in text and "outside the workspace box" in text
    assert not (tmp_path / "o" / "recording.mcap").exists()


def test_speed_over_the_rig_limit_is_refused(tmp_path, no_devices):
    result = runner.invoke(app, ["run", str(_protocol(tmp_path, speed_mm_s=400)), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "exceeds the rig's max_speed_mm_s" in " ".join(result.output.split())


def test_acceleration_over_the_rig_limit_is_refused(tmp_path, no_devices):
    result = runner.invoke(app, ["run", str(_protocol(tmp_path, accel_mm_s2=2000)), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "sweep.accel_mm_s2 = 2000.0 exceeds the rig's max_accel_mm_s2" in " ".join(result.output.split())


def test_laser_setting_outside_the_rig_range_is_refused(tmp_path, no_devices):
    data = yaml.safe_load(PROTOCOL.read_text())
    data["laser"]["wavelength_nm"] = 1064
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    result = runner.invoke(app, ["run", str(path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "laser.wavelength_nm = 1064.0 is outside the rig's 690.0..950.0 nm" in " ".join(result.output.split())


def test_unknown_detector_is_refused(tmp_path, no_devices):
    data = yaml.safe_load(PROTOCOL.read_text())
    data["tracking"]["detector"] = "magic"
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(data))
    result = runner.invoke(app, ["run", str(path)])
    assert result.exit_code == 2
    assert "unknown detector 'magic' (allowed: das" in " ".join(result.output.split())


def test_existing_recording_is_never_overwritten(tmp_path, no_devices):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "recording.mcap").write_bytes(b"precious")
    result = runner.invoke(app, ["run", str(PROTOCOL), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert (tmp_path / "o" / "recording.mcap").read_bytes() == b"precious"


def test_calibration_for_another_rig_is_refused(tmp_path, no_devices):
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"rig": "someone-else", "probe_pose_in_base": {
        "translation_mm": [450, 0, 100], "rotation_deg": [180, 0, 0]}, "rms_residual_mm": 0.1}))
    result = runner.invoke(app, ["run", str(PROTOCOL), "--calibration", str(cal)])
    assert result.exit_code == 2
    assert "made for rig 'someone-else'" in " ".join(result.output.split())


def test_calibration_over_the_residual_limit_is_refused(tmp_path, no_devices):
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"rig": "sim-default", "probe_pose_in_base": {
        "translation_mm": [450, 0, 100], "rotation_deg": [180, 0, 0]}, "rms_residual_mm": 3.0}))
    result = runner.invoke(app, ["run", str(PROTOCOL), "--calibration", str(cal)])
    assert result.exit_code == 2
    assert "over the protocol's max_calibration_residual_mm" in " ".join(result.output.split())
