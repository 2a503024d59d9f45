"""`hil doctor`: every device of the sim rig ready; an unreachable real rig reported, exit 1."""

from __future__ import annotations

from pathlib import Path

import yaml
from typer.testing import CliRunner

from hil.cli import app

ROOT = Path(__file__).resolve().parents[1]


def test_sim_rig_is_ready():
    result = CliRunner().invoke(app, ["doctor"])
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    for device in ("robot", "laser", "trigger", "scanner"):
        assert device in text
    assert text.count("│ ready │") == 4, text
    assert "interlock closed" in text and "clock synchronised" in text


def test_unreachable_real_rig_is_reported(tmp_path):
    rig = yaml.safe_load((ROOT / "protocols" / "lab_rig.example.yaml").read_text())
    rig["robot"]["host"] = "127.0.0.1"          # nothing listens on RTDE here
    rig["laser"]["port"] = str(tmp_path / "no-such-tty")
    rig["trigger"]["port"] = str(tmp_path / "no-such-box")
    rig["scanner"].update(host="127.0.0.1", port=9)
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(rig))
    result = CliRunner().invoke(app, ["doctor", "--rig", str(path)], env={"COLUMNS": "400"})
    assert result.exit_code == 1, result.output
    text = " ".join(result.output.split())
    assert text.count("│ absent │") == 4, text
    assert "127.0.0.1" in text and "no-such-tty" in text
