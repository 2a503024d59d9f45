"""Laser transcripts and `hil laser-console`: sessions replay as tests of the dialect and the driver.

Every transcript under drivers/laser/transcripts/ is replayed with the dialect it names, so a lab
that drops its first session with the manual there (and its dialect file) gets a regression test.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from drivers.interfaces import LaserState
from drivers.laser.dialect import COMMAND_EFFECTS, COMMAND_PARAMS, DEFAULT_DIALECT_PATH, default_dialect, load_dialect
from drivers.laser.transcript import TranscriptError, TranscriptWriter, iter_sent_lines, load_transcript, replay
from hil.cli import app
from hil.laser_console import LaserConsole, LaserPort
from sim_backends.clock import SimClock
from sim_backends.laser import SimOpotekLaser

REPO = Path(__file__).resolve().parents[1]
TRANSCRIPTS = sorted((REPO / "drivers" / "laser" / "transcripts").glob("*.jsonl"))
SHIPPED = REPO / "drivers" / "laser" / "transcripts" / "placeholder_sim.jsonl"
NOT_WITHOUT_EMISSION = [
    ("QS ON", "start_emission, an emission command"),
    ("LAMP ON", "arm, an emission command"),
    ("WL 800.0", "set_wavelength, a setting command"),
    ("PRF 10.0", "set_prf, a setting command"),
    ("FAULT CLR", "clear_fault, a setting command"),
    ("*STB?", "not a command of the dialect"),
]


@pytest.fixture
def sim_laser() -> Iterator[SimOpotekLaser]:
    sim = SimOpotekLaser(SimClock(), seed=0)
    sim.start()
    yield sim
    sim.stop()


def _target(sim: SimOpotekLaser) -> LaserPort:
    return LaserPort(sim.port, "simulated-laser", default_dialect(), None, None, simulated=True)


def _session(
    sim: SimOpotekLaser, lines: list[str], tmp_path: Path, allow_emission: bool
) -> tuple[int, list[str], Path]:
    path = tmp_path / "session.jsonl"
    writer = TranscriptWriter(path, {"dialect_file": None, "allow_emission": allow_emission})
    shown: list[str] = []
    try:
        code = LaserConsole(_target(sim), allow_emission=allow_emission, writer=writer, echo=shown.append).run(
            line + "\n" for line in lines)
    finally:
        writer.close()
    return code, shown, path


def test_every_command_has_an_effect() -> None:
    assert set(COMMAND_EFFECTS) == set(COMMAND_PARAMS)
    assert {name for name, effect in COMMAND_EFFECTS.items() if effect == "emission"} == {"arm", "start_emission"}


@pytest.mark.parametrize("path", TRANSCRIPTS, ids=[p.name for p in TRANSCRIPTS])
def test_shipped_transcripts_replay_against_their_dialect(path: Path) -> None:
    transcript = load_transcript(path)
    dialect_file = transcript.header.get("dialect_file")
    dialect = load_dialect(REPO / dialect_file) if dialect_file else default_dialect()
    report = replay(transcript, dialect)
    assert report.passed, "\n".join(report.failures)
    assert report.replayed == len([e for e in transcript.entries if e.action != "raw"]) > 0


def test_the_example_transcript_covers_emission_refusals_and_errors() -> None:
    transcript = load_transcript(SHIPPED)
    actions = {entry.action for entry in transcript.entries}
    assert {"identify", "status", "arm", "start_emission", "stop_emission", "set_wavelength", "raw",
            "close"} <= actions
    errors = {entry.error["type"] for entry in transcript.entries if entry.error}
    assert {"LaserFault", "ValueError"} <= errors
    assert transcript.entries[-1].action == "close"  # the Q-switch off at the end


def test_replay_fails_when_the_dialect_formats_other_bytes(tmp_path: Path) -> None:
    data = yaml.safe_load(DEFAULT_DIALECT_PATH.read_text())
    data["commands"]["arm"]["send"] = "FLASHLAMP 1"
    edited = tmp_path / "dialect.yaml"
    edited.write_text(yaml.safe_dump(data))
    report = replay(load_transcript(SHIPPED), load_dialect(edited))
    assert not report.passed
    assert any("'FLASHLAMP 1\\r'" in failure and "'LAMP ON\\r'" in failure for failure in report.failures)


def test_replay_fails_when_the_driver_reads_the_reply_differently(tmp_path: Path) -> None:
    lines = SHIPPED.read_text().splitlines()
    changed = [line.replace("STATE=EMIT", "STATE=WARP") for line in lines]
    assert changed != lines
    path = tmp_path / "changed.jsonl"
    path.write_text("\n".join(changed) + "\n")
    report = replay(load_transcript(path), default_dialect())
    assert any("unknown state 'WARP'" in failure for failure in report.failures), report.failures


def test_replay_fails_when_the_driver_sends_fewer_lines(tmp_path: Path) -> None:
    records = [json.loads(line) for line in SHIPPED.read_text().splitlines()]
    identify = next(r for r in records[1:] if r.get("action") == "identify")
    identify["exchanges"].append({"send": "*IDN?", "reply": ["MODEL=X;FW=1"], "partial": ""})
    path = tmp_path / "longer.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    report = replay(load_transcript(path), default_dialect())
    assert any("sent 1 of the 2 recorded lines" in failure for failure in report.failures)


def test_an_unreadable_transcript_is_named_by_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.jsonl"
    path.write_text(SHIPPED.read_text().splitlines()[0] + "\n" + '{"n": 1, "action": "fire"}\n')
    with pytest.raises(TranscriptError, match=r"bad.jsonl: line 2: action 'fire' is not one of"):
        load_transcript(path)


def test_console_refuses_emission_settings_and_unknown_lines_without_the_flag(
    sim_laser: SimOpotekLaser, tmp_path: Path
) -> None:
    lines = [line for line, _ in NOT_WITHOUT_EMISSION] + ["STATUS?", "QS OFF"]
    code, shown, path = _session(sim_laser, lines, tmp_path, allow_emission=False)
    assert code == 2
    refusals = [text for text in shown if text.startswith("refused: ")]
    assert len(refusals) == len(NOT_WITHOUT_EMISSION)
    for (line, why), refusal in zip(NOT_WITHOUT_EMISSION, refusals, strict=True):
        assert f"{line!r}" in refusal and why in refusal and "--allow-emission" in refusal
    # Nothing refused reached the laser, which never left standby; the queries did.
    assert sim_laser.commands_received == ["STATUS?", "QS OFF", "QS OFF"]  # the last one: the console's close
    assert sim_laser.transitions == []
    assert list(iter_sent_lines(load_transcript(path))) == ["STATUS?", "QS OFF", "QS OFF"]
    assert replay(load_transcript(path), default_dialect()).passed


def test_console_with_allow_emission_lights_the_laser_and_ends_with_the_q_switch_off(
    sim_laser: SimOpotekLaser, tmp_path: Path
) -> None:
    code, shown, path = _session(sim_laser, ["LAMP ON", "QS ON", "STATUS?", ":energy", "*STB?"], tmp_path,
                                 allow_emission=True)
    assert code == 0
    assert [state for _, state in sim_laser.transitions] == [LaserState.ARMED, LaserState.EMITTING, LaserState.ARMED]
    assert not sim_laser.emitting
    assert "<< ERR 1 unknown command" in shown  # a raw line, and the laser's own answer
    report = replay(load_transcript(path), default_dialect())
    assert report.passed, report.failures
    assert report.raw_skipped == 1


def test_cli_laser_console_refuses_emission_on_the_simulated_rig(tmp_path: Path) -> None:
    record = tmp_path / "cli.jsonl"
    result = CliRunner().invoke(app, ["laser-console", "--record", str(record)],
                                input="*IDN?\nQS ON\nLAMP ON\n:quit\nSTATUS?\n")
    assert result.exit_code == 2, result.output
    assert "refused: 'QS ON' is the dialect's start_emission, an emission command" in result.output
    assert "refused: 'LAMP ON' is the dialect's arm, an emission command" in result.output
    transcript = load_transcript(record)
    assert transcript.header["allow_emission"] is False and transcript.header["simulated"] is True
    assert [e.action for e in transcript.entries] == ["identify", "close"]  # nothing after :quit
    assert replay(transcript, default_dialect()).passed


def test_cli_laser_console_on_a_missing_port_fails_clearly(tmp_path: Path) -> None:
    rig = yaml.safe_load((REPO / "protocols" / "lab_rig.example.yaml").read_text())
    rig["laser"]["port"] = str(tmp_path / "no-such-port")
    rig_file = tmp_path / "rig.yaml"
    rig_file.write_text(yaml.safe_dump(rig))
    result = CliRunner().invoke(app, ["laser-console", "--rig", str(rig_file)], input="STATUS?\n")
    assert result.exit_code == 1
    assert "cannot open the port" in result.output and "no-such-port" in result.output
