"""Protocol and rig files: what loads, and what bad input is told."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.config import ConfigError, load_protocol, load_rig

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = ROOT / "protocols" / "lateral_sweep.yaml"
SIM_RIG = ROOT / "protocols" / "sim_rig.yaml"


def test_shipped_files_load():
    p = load_protocol(PROTOCOL)
    assert (p.sweep.n_legs, p.sweep.length_mm, p.sweep.speed_mm_s) == (14, 38.0, 9.0)
    assert (p.laser.prf_hz, p.laser.wavelength_nm) == (10.0, 750.0)
    assert p.tracking.validity.window_frames == 5
    rig = load_rig(SIM_RIG)
    assert rig.kind == "sim" and rig.sim is not None
    assert load_rig(ROOT / "protocols" / "lab_rig.example.yaml").kind == "real"


def _write(tmp_path: Path, text: str, name: str = "p.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_unknown_key_names_the_field_and_the_allowed_keys(tmp_path):
    path = _write(tmp_path, PROTOCOL.read_text().replace("  speed_mm_s: 9\n", "  speed_mm_s: 9\n  sped: 3\n"))
    with pytest.raises(ConfigError) as e:
        load_protocol(path)
    msg = str(e.value)
    assert str(path) in msg and "sweep.sped" in msg and "unknown key" in msg and "speed_mm_s" in msg


def test_wrong_type_and_out_of_range(tmp_path):
    path = _write(tmp_path, PROTOCOL.read_text().replace("  speed_mm_s: 9\n", "  speed_mm_s: fast\n"))
    with pytest.raises(ConfigError, match=r"sweep\.speed_mm_s: .*number"):
        load_protocol(path)
    path = _write(tmp_path, PROTOCOL.read_text().replace("cycles: 7", "cycles: 0"))
    with pytest.raises(ConfigError, match=r"sweep\.cycles: Input should be greater than or equal to 1"):
        load_protocol(path)


def test_the_detector_precision_is_one_of_three(tmp_path):
    assert load_protocol(PROTOCOL).tracking.precision == "auto"
    path = _write(tmp_path, PROTOCOL.read_text().replace("precision: auto", "precision: float16"))
    with pytest.raises(ConfigError) as e:
        load_protocol(path)
    msg = str(e.value)
    assert str(path) in msg and "tracking.precision" in msg and all(p in msg for p in ("auto", "float32", "bfloat16"))
    path = _write(tmp_path, PROTOCOL.read_text().replace("precision: auto", "precision: float32"))
    assert load_protocol(path).tracking.precision == "float32"


def test_missing_file_and_malformed_yaml(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_protocol(tmp_path / "nope.yaml")
    path = _write(tmp_path, "name: x\nsweep: {length_mm: 38\n")
    with pytest.raises(ConfigError, match=r"malformed YAML at line \d+, column \d+"):
        load_protocol(path)
    path = _write(tmp_path, "- just\n- a list\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_protocol(path)


def test_rig_missing_field_and_inverted_range(tmp_path):
    text = SIM_RIG.read_text()
    path = _write(tmp_path, text.replace("  probe_pose_in_base:", "  probe_pose_in_bse:"), "r.yaml")
    with pytest.raises(ConfigError) as e:
        load_rig(path)
    assert "sim.probe_pose_in_base: required field is missing" in str(e.value)
    assert "sim.probe_pose_in_bse: unknown key" in str(e.value)
    path = _write(tmp_path, text.replace("channel_snr_db: [-5, 2]", "channel_snr_db: [2, -5]"), "r2.yaml")
    with pytest.raises(ConfigError, match="channel_snr_db"):
        load_rig(path)


def test_real_rig_needs_its_devices(tmp_path):
    text = (ROOT / "protocols" / "lab_rig.example.yaml").read_text()
    cut = text[: text.index("robot:\n")]
    with pytest.raises(ConfigError, match="needs sections: robot, laser, scanner"):
        load_rig(_write(tmp_path, cut, "lab.yaml"))
