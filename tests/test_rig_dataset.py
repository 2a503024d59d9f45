"""`hil dataset --rig`: frames of a simulated rig's world, labelled from its truth, and their use in training."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from hil.cli import app
from hil.config import load_rig
from hil.tracking.learned.dataset import CLASS_ARTIFACT, CLASS_SOURCE, iter_shards, load_manifest
from hil.tracking.learned.detector import MODELS_DIR
from hil.tracking.learned.rig_dataset import WORLD_SEED_BASE, RigJitter
from sim_backends.acoustics import path_sound_speed_m_s

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "protocols" / "sim_rig_bench.yaml"
runner = CliRunner()


@pytest.fixture(autouse=True)
def one_torch_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIL_TORCH_THREADS", "1")


def _proximal_axis_in_probe() -> np.ndarray:
    """The bench's tool axis (tip towards holder) in its true probe frame, from the rig file alone."""
    rig = load_rig(BENCH)
    assert rig.sim is not None
    probe = Rotation.from_euler("xyz", rig.sim.probe_pose_in_base.rotation_deg, degrees=True)
    tool = Rotation.from_euler("xyz", rig.tool_rotation_deg, degrees=True)
    return np.asarray(probe.inv().apply(tool.apply([0.0, 0.0, -1.0])))


def _dataset(tmp_path: Path, name: str, *extra: str, frames: int = 8) -> Path:
    out = tmp_path / name
    result = runner.invoke(app, ["dataset", "--rig", str(BENCH), "--out", str(out), "--frames", str(frames),
                                 "--seed", "100", "--shard-frames", "5", *extra])
    assert result.exit_code == 0, result.output
    return out


def test_rig_frames_are_labelled_with_the_worlds_tip_holder_and_wall_image(tmp_path: Path) -> None:
    out = _dataset(tmp_path, "exact", "--no-jitter")
    manifest = load_manifest(out)
    assert manifest["world"] == "rig" and manifest["rig_file"] == "sim_rig_bench.yaml"
    assert manifest["jitter"] is None and manifest["frames"] == 8 and len(manifest["shards"]) == 2
    axis = _proximal_axis_in_probe()
    rig = load_rig(BENCH)
    assert rig.sim is not None and rig.sim.tool is not None and rig.sim.tool.holder is not None
    holder_offset_m = rig.sim.tool.holder.offset_mm / 1000
    wall_m = rig.sim.reflectors[0].point_mm[0] / 1000                  # the wall: the plane lateral = 30 mm
    layers = [(layer.thickness_mm / 1000, layer.sound_speed_m_s) for layer in rig.sim.layers]
    for shard in iter_shards(out):
        assert np.all(shard.assumed_sound_speed_m_s == 1540.0)          # the header: the rig's assumed speed
        for f in range(shard.n_frames):
            rows = shard.labels_of(f)
            cls = shard.label_class[rows]
            assert (cls == CLASS_SOURCE).sum() == 1
            src = rows[cls == CLASS_SOURCE][0]
            tip = np.array([shard.label_lateral_m[src], 0.0, shard.label_axial_m[src]])
            assert abs(tip[0]) <= 20e-3 and 25e-3 <= tip[2] <= 60e-3
            lat, ax = shard.label_lateral_m[rows], shard.label_axial_m[rows]
            holder = tip + holder_offset_m * axis
            mirrored = [(2 * wall_m - tip[0], tip[2]), (2 * wall_m - holder[0], holder[2])]
            for x, z in [(holder[0], holder[2]), *mirrored]:
                hit = np.hypot(lat - x, ax - z) < 1e-9
                assert hit.sum() == 1 and shard.label_class[rows[hit][0]] == CLASS_ARTIFACT
            # the label's speed is the path's mean speed through the lens into 1482 m/s water
            assert shard.sound_speed_m_s[f] == pytest.approx(path_sound_speed_m_s(tip[2], 1482.0, layers))
            # and the frame holds the tip where the label says: its strongest arrival on the centre
            # elements comes at the time of flight to the tip, or up to the tip's 3 mm length earlier
            c = shard.sound_speed_m_s[f]
            x_el = (np.arange(64) - 31.5) * shard.element_pitch_m
            centre = np.arange(24, 40)
            expected = np.hypot(x_el[centre] - tip[0], tip[2]) / c * shard.fs_hz
            data = np.abs(shard.channel_data[f][:, centre].astype(np.float64))
            data[: int(5e-6 * shard.fs_hz)] = 0.0                          # the Q-switch pickup
            peak = np.median(np.argmax(data, axis=0) - expected)
            assert -(3.5e-3 / c) * shard.fs_hz <= peak <= (0.5e-3 / c) * shard.fs_hz + 6


def test_jittered_rig_frames_stay_within_the_documented_bounds_and_are_reproducible(tmp_path: Path) -> None:
    from sim_backends.electronics import noise_table

    noise_table.cache_clear()
    out = _dataset(tmp_path, "jit", frames=10)
    # each frame draws its own noise floor; the band-passed noise table is built once, not per frame
    assert noise_table.cache_info().misses == 1
    j = RigJitter()
    manifest = load_manifest(out)
    assert manifest["jitter"]["holder_offset_mm"] == j.holder_offset_mm
    assert manifest["world_seed_base"] == WORLD_SEED_BASE
    speeds = []
    for shard in iter_shards(out):
        for f in range(shard.n_frames):
            rows = shard.labels_of(f)
            src = rows[shard.label_class[rows] == CLASS_SOURCE][0]
            tx, tz = shard.label_lateral_m[src], shard.label_axial_m[src]
            dist = np.hypot(shard.label_lateral_m[rows] - tx, shard.label_axial_m[rows] - tz)
            # the holder lies 4-6 mm up the tool axis, tilted by up to 3 degrees (and the probe's 1)
            tilt = math.radians(j.tool_tilt_deg + 1.0)
            holder = (dist >= 4e-3 * math.cos(tilt) - 1e-9) & (dist <= 6e-3 + 1e-9) & (
                np.abs(shard.label_lateral_m[rows] - tx) <= 6e-3 * math.sin(tilt))
            assert holder.any()
            # the tip's mirror image: the wall 21-39 mm lateral (30 mm +-30 %), the tip on the probe's side
            image = rows[(np.abs(shard.label_axial_m[rows] - tz) < 1e-9) & (shard.label_class[rows] == CLASS_ARTIFACT)]
            wall = (shard.label_lateral_m[image] + tx) / 2
            assert image.size >= 1 and np.any((wall >= 21e-3 - 1e-9) & (wall <= 39e-3 + 1e-9) & (wall > tx + 2e-3))
            speeds.append(shard.sound_speed_m_s[f])
    # water 1467-1497 m/s behind a 0.7-1.3 mm lens at 1000 m/s: the path's mean speed at 25-60 mm
    assert min(speeds) > 1420 and max(speeds) < 1497 and np.ptp(speeds) > 5
    again = _dataset(tmp_path, "again", frames=10)
    for a, b in zip(iter_shards(out), iter_shards(again), strict=True):
        assert np.array_equal(a.channel_data, b.channel_data) and np.array_equal(a.label_lateral_m, b.label_lateral_m)


@pytest.mark.parametrize(("args", "message"), [
    (["--rig", str(ROOT / "protocols" / "lab_rig.example.yaml")], "not a simulated rig"),
    (["--rig", "nope.yaml"], "--rig"),
    (["--rig", str(BENCH), "--frames", "0"], "--frames"),
    (["--rig", str(BENCH), "--shard-frames", "0"], "--shard-frames"),
    (["--rig", str(BENCH), "--seed", "-3"], "--seed"),
    (["--rig", str(BENCH), "--variant", "point_source"], "--variant"),
    (["--rig", str(BENCH), "--assumed-sound-speed", "1500"], "--assumed-sound-speed"),
    (["--jitter"], "--jitter"),
    (["--from-recordings", "--rig", str(BENCH), "run"], "--rig"),
])
def test_bad_rig_dataset_options_exit_2_naming_the_option(tmp_path: Path, args: list[str], message: str) -> None:
    result = runner.invoke(app, ["dataset", "--out", str(tmp_path / "ds"), *args])
    assert result.exit_code == 2 and message in result.output, result.output
    assert not (tmp_path / "ds").exists()


def test_fine_tuning_on_rig_frames_mixes_them_with_table_i_and_fits_the_head_on_them(tmp_path: Path) -> None:
    data = _dataset(tmp_path, "bench", frames=12)
    parent = tmp_path / "parent.pt"
    shutil.copy(MODELS_DIR / "amplitude_aware.pt", parent)
    (tmp_path / "parent.pt.sha256").write_text(
        (MODELS_DIR / "amplitude_aware.pt.sha256").read_text().replace("amplitude_aware.pt", "parent.pt"))
    out = tmp_path / "tuned.pt"
    result = runner.invoke(app, ["train", "--init", str(parent), "--data", str(data), "--sim-frames", "8",
                                 "--recorded-fraction", "0.5", "--batch-size", "4", "--epochs", "0.4",
                                 "--threads", "1", "--lr", "1e-4", "--head-frames", "12", "--head-hard-frames", "0",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    payload = torch.load(out, weights_only=True)
    training = payload["training"]
    assert training["rig_frames"] == 12 and training["recorded_frames"] == 0 and training["simulated_frames"] == 8
    assert training["recorded_per_batch"] == 2 and training["steps"] == math.ceil(0.4 * 12 / 2)
    assert training["datasets"][0]["world"] == "rig" and training["parent"]["file"] == "parent.pt"
    # names, never the paths of the machine that trained it
    assert str(tmp_path) not in json.dumps(training) and training["settings"]["data"] == "bench"
    head = payload["waveform_head"]
    assert head["rig_datasets"] == ["bench"] and head["rig_frames"] == 12
    assert head["rig_frames_with_tip_found"] >= 9
