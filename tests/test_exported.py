"""A detector of one's own as a `torch.export` program: its contract, `hil detect`, `hil run`, replay."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from drivers.interfaces import ChannelFrame
from hil.cli import app
from hil.config import ConfigError, load_protocol, load_rig
from hil.replay import replay_run
from hil.session import RunRequest, execute_run, prepare_run
from hil.tracking.exported import ExportedDetector
from hil.tracking.registry import make_detector
from sim_backends.acoustics import ProbeGeometry, Sphere, render_frame

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()


class BrightestSample(torch.nn.Module):
    """A toy detector: a source below the element of the frame's largest |sample|, at that sample's range.

    Two rows: the detection, and a padding row (score 0), as a fixed-size program would return.
    """

    def forward(self, channel_data: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
        n_channels = channel_data.shape[3]
        k = torch.argmax(channel_data.abs().reshape(-1))
        row, col = k // n_channels, k % n_channels
        fs_hz, c, pitch, t0 = meta[0], meta[1], meta[2], meta[3]
        lateral = (col.to(torch.float32) - (n_channels - 1) / 2) * pitch
        axial = c * (t0 + row.to(torch.float32) / fs_hz)
        hit = torch.stack([torch.zeros(()), lateral, axial, torch.full((), 0.9)])
        return torch.stack([hit, torch.zeros(4)])


class Columns(torch.nn.Module):
    """Breaks the contract: one column short."""

    def forward(self, channel_data: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
        return torch.ones(1, 3) * meta[0]


class BadLabel(torch.nn.Module):
    def forward(self, channel_data: torch.Tensor, meta: torch.Tensor) -> torch.Tensor:
        return torch.tensor([[2.0, 0.0, 0.04, 0.9]]) + 0 * meta[0]


def _export(module: torch.nn.Module, path: Path, n_samples: int = 1024) -> Path:
    example = (torch.zeros(1, 1, n_samples, 64), torch.tensor([11.88e6, 1540.0, 0.3e-3, 0.0]))
    torch.export.save(torch.export.export(module, example), path)
    return path


def _frame(x_m: float = 2e-3, z_m: float = 35e-3) -> ChannelFrame:
    g = ProbeGeometry()
    samples = render_frame(g, [Sphere(x_m, z_m, 1.5e-3, 1.0)], 1540.0, 0.0, np.random.default_rng(5))
    return ChannelFrame(samples, g.fs_hz, 1540.0, g.pitch_m, 0.0, 0, 0, 0)


def test_an_exported_program_is_a_detector_with_the_tracking_layers_amplitude(tmp_path: Path) -> None:
    det = make_detector(str(_export(BrightestSample(), tmp_path / "toy.pt2")))
    assert isinstance(det, ExportedDetector) and det.name == str((tmp_path / "toy.pt2").resolve())
    assert det.checksum == hashlib.sha256((tmp_path / "toy.pt2").read_bytes()).hexdigest()
    frame = _frame()
    found = det.detect(frame)
    assert len(found) == 1                                            # the padding row is dropped
    (d,) = found
    # what the program computes, in numpy
    row, col = np.unravel_index(int(np.argmax(np.abs(frame.samples.astype(np.float32)))), frame.samples.shape)
    assert d.label == "source" and d.score == pytest.approx(0.9)
    program_x, program_z = (col - 31.5) * frame.element_pitch_m, 1540.0 * row / frame.fs_hz
    # the tracking layer fits the speed and the apex from where the program placed it (as for every detector)
    assert math.isfinite(d.sound_speed_m_s)
    assert math.hypot(d.lateral_m - 2e-3, d.axial_m - 35e-3) < math.hypot(program_x - 2e-3, program_z - 35e-3)
    assert abs(d.lateral_m - 2e-3) < 3e-3 and abs(d.axial_m - 35e-3) < 2e-3    # the toy finds the sphere, roughly
    assert d.amplitude > 0.5                                          # read from the data by the tracking layer


def test_hil_detect_takes_an_exported_program(tmp_path: Path) -> None:
    program = _export(BrightestSample(), tmp_path / "toy.pt2")
    frames = [_frame(2e-3, 35e-3), _frame(-4e-3, 50e-3)]
    np.savez(tmp_path / "frames.npz", channel_data=np.stack([f.samples for f in frames]),
             fs_hz=frames[0].fs_hz, sound_speed_m_s=1540.0, element_pitch_m=frames[0].element_pitch_m)
    out = tmp_path / "det.jsonl"
    result = runner.invoke(app, ["detect", str(tmp_path / "frames.npz"), "--out", str(out), "--detector", str(program)])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["frame"] for line in lines] == [0, 1]
    for line, (x, z) in zip(lines, [(2e-3, 35e-3), (-4e-3, 50e-3)], strict=True):
        assert len(line["detections"]) == 1 and line["detections"][0]["label"] == "source"
        assert abs(line["tip"]["lateral_mm"] - 1e3 * x) < 3.0 and abs(line["tip"]["axial_mm"] - 1e3 * z) < 2.0


def test_a_program_that_breaks_the_contract_is_an_error_naming_it(tmp_path: Path) -> None:
    program = _export(Columns(), tmp_path / "columns.pt2")
    with pytest.raises(ConfigError, match=r"returned \(1, 3\); the contract is a \(N, 4\) tensor") as info:
        make_detector(str(program))                                  # at load: before anything moves
    assert str(program) in str(info.value)
    program = _export(BadLabel(), tmp_path / "label.pt2")
    det = make_detector(str(program))                                # its form is right; its values are not
    with pytest.raises(ValueError, match=r"label must be 0 \(source\) or 1 \(artifact\)") as err:
        det.detect(_frame())
    assert str(program) in str(err.value)


def test_a_program_exported_for_another_frame_shape_says_so(tmp_path: Path) -> None:
    det = make_detector(str(_export(BrightestSample(), tmp_path / "short.pt2", n_samples=512)))
    with pytest.raises(ValueError, match=r"refused a frame of 1024 samples x 64 channels"):
        det.detect(_frame())


def test_bad_program_files_are_refused_before_anything_runs(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="exported program not found"):
        make_detector(str(tmp_path / "missing.pt2"))
    (tmp_path / "junk.pt2").write_bytes(b"not a program")
    with pytest.raises(ConfigError, match=r"not a torch\.export program"):
        make_detector(str(tmp_path / "junk.pt2"))
    program = _export(BrightestSample(), tmp_path / "toy.pt2")
    (tmp_path / "toy.pt2.sha256").write_text("0" * 64 + "  toy.pt2\n")
    with pytest.raises(ConfigError, match="does not match"):
        make_detector(str(program))
    with pytest.raises(ConfigError, match=r"allowed: das, .* or a torch.export program"):
        make_detector("no_such_detector")
    result = runner.invoke(app, ["detect", str(tmp_path / "frames.npz"), "--out", str(tmp_path / "o.jsonl"),
                                 "--detector", str(tmp_path / "junk.pt2")])
    assert result.exit_code == 2


def _sweep_with(tmp_path: Path, detector: str):
    """A short sweep on the sim rig whose protocol (in tmp_path) names `detector`, run with seed 0."""
    data = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    data["sweep"].update(cycles=1, length_mm=4.0)
    data["tracking"]["detector"] = detector
    protocol_path = tmp_path / "sweep.yaml"
    protocol_path.write_text(yaml.safe_dump(data))
    rig_path = ROOT / "protocols" / "sim_rig.yaml"
    req = RunRequest(protocol_path, load_protocol(protocol_path), rig_path, load_rig(rig_path), None,
                     tmp_path / "run", 0, False)
    return execute_run(prepare_run(req))


def test_a_protocol_names_a_program_beside_it_and_the_recording_replays_through_it(tmp_path: Path,
                                                                                    read_mcap) -> None:
    _export(BrightestSample(), tmp_path / "toy.pt2")
    result = _sweep_with(tmp_path, "toy.pt2")                          # relative to the protocol file
    assert result.cause is None
    rec = read_mcap(result.out_dir / "recording.mcap")
    arrays = [m for _, _, m in rec["/detection/detections"]]
    assert arrays and all(len(m.detections) == 1 for m in arrays)
    assert all(m.detector == str((tmp_path / "toy.pt2").resolve()) for _, _, m in rec["/tracking/tip"])
    # replayed from the recording alone: the run recorded where the program was
    report = replay_run(result.out_dir / "recording.mcap", tmp_path / "replay")
    assert report["detector"] == str((tmp_path / "toy.pt2").resolve())
    again = read_mcap(tmp_path / "replay" / "recording.mcap")

    def fields(msgs: list) -> list:
        return [[(d.label, d.lateral_m, d.axial_m, d.score, d.amplitude) for d in m.detections] for m in msgs]

    assert fields([m for _, _, m in again["/detection/detections"]]) == fields(arrays)


def test_a_run_whose_program_breaks_the_contract_mid_run_ends_in_the_safe_state(tmp_path: Path, read_mcap) -> None:
    _export(BadLabel(), tmp_path / "label.pt2")
    result = _sweep_with(tmp_path, "label.pt2")
    assert result.cause is not None and "label must be 0 (source) or 1 (artifact)" in result.cause
    events = [m for _, _, m in read_mcap(result.out_dir / "recording.mcap")["/events"]]
    abort = [e.text for e in events if e.code == "abort"]
    assert len(abort) == 1 and "label must be 0" in abort[0]
    # emission off first, then the robot stopped, then the laser disarmed; the recording finished
    assert [e.text.split(" ")[0] for e in events if e.code == "safe_stop"] == ["stop_emission", "stop_robot",
                                                                               "disarm_laser"]
    assert [e.text for e in events if e.code == "state"][-1].startswith("stopping -> safe")


def test_hil_bench_times_an_exported_program_and_refuses_a_bad_name_first(tmp_path: Path) -> None:
    program = _export(BrightestSample(), tmp_path / "toy.pt2")
    figures = tmp_path / "bench.json"
    result = runner.invoke(app, ["bench", "--skip-run", "--inference", "--frames", "12", "--detectors", str(program),
                                 "--json", str(figures)])
    assert result.exit_code == 0, result.output
    (name, row), = json.loads(figures.read_text())["inference"].items()
    assert name == str(program.resolve()) and row["frames"] == 60 and row["median_ms"] > 0
    assert "network_median_ms" not in row                            # only the shipped network's is known
    result = runner.invoke(app, ["bench", "--skip-run", "--inference", "--detectors", "das,nope"])
    assert result.exit_code == 2 and "unknown detector 'nope'" in result.output
