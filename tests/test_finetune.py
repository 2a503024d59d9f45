"""Fine-tuning on the rig's own recordings: `hil dataset --from-recordings`, `hil train --init` with
recorded and simulated frames, a trained `.pt` as a detector, and `hil train` under torchrun."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from mcap.reader import make_reader
from mcap.writer import Writer
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

from hil.cli import app
from hil.config import ConfigError, load_protocol, load_rig
from hil.session import RunRequest, execute_run, prepare_run
from hil.tracking.learned.dataset import iter_shards, load_manifest, write_dataset
from hil.tracking.learned.detector import MODELS_DIR, LearnedDetector
from hil.tracking.learned.train import TrainConfig, _weighted_focal_loss, train
from hil.tracking.registry import make_detector

ROOT = Path(__file__).resolve().parents[1]
SIM_RIG = ROOT / "protocols" / "sim_rig.yaml"
SHIPPED = MODELS_DIR / "amplitude_aware.pt"
runner = CliRunner()


@pytest.fixture(autouse=True)
def one_torch_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HIL_TORCH_THREADS", "1")


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-cycle lateral sweep on the default sim rig with a calibration file (the rig's nominal pose)."""
    tmp = tmp_path_factory.mktemp("recorded")
    data = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    data["sweep"].update(cycles=1, length_mm=20.0)
    protocol_path = tmp / "short.yaml"
    protocol_path.write_text(yaml.safe_dump(data))
    rig = load_rig(SIM_RIG)
    pose = rig.nominal_probe_pose_in_base
    cal = tmp / "cal.json"
    cal.write_text(json.dumps({"rig": rig.name, "rms_residual_mm": 0.02, "lag_ms": 0.0,
                               "probe_pose_in_base": {"translation_mm": list(pose.translation_mm),
                                                      "rotation_deg": list(pose.rotation_deg)}}))
    req = RunRequest(protocol_path, load_protocol(protocol_path), SIM_RIG, rig, cal, tmp / "run", 3, False)
    result = execute_run(prepare_run(req))
    assert result.cause is None
    return tmp / "run"


def rewrite(src: Path, dst: Path, drop: tuple[str, ...] = (), metadata: dict[str, dict[str, str]] | None = None
            ) -> Path:
    """Copy a recording with the mcap library, leaving out `drop` topics and updating metadata records."""
    with src.open("rb") as f, dst.open("wb") as g:
        reader = make_reader(f)
        writer = Writer(g)
        writer.start(profile="ros2", library="test rewrite")
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic in drop:
                continue
            assert schema is not None
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas[schema.id], dict(channel.metadata))
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, {**record.metadata, **(metadata or {}).get(record.name, {})})
        writer.finish()
    return dst


def build(runs: list[Path], out: Path) -> tuple[int, str]:
    result = runner.invoke(app, ["dataset", "--from-recordings", *map(str, runs), "--out", str(out)])
    return result.exit_code, result.output


def _stamp(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def test_labels_are_the_robot_tip_at_the_pulse_in_the_calibrated_probe_frame(recorded_run: Path,
                                                                             tmp_path: Path) -> None:
    code, output = build([recorded_run], tmp_path / "d")
    assert code == 0, output
    manifest = load_manifest(tmp_path / "d")
    mcap = recorded_run / "recording.mcap"
    (entry,) = manifest["recordings"]
    assert entry["sha256"] == hashlib.sha256(mcap.read_bytes()).hexdigest() and manifest["variant"] == "recorded"
    assert entry["frames"] + sum(entry["excluded"].values()) == entry["frames_recorded"] > 50
    assert entry["frames"] >= 0.8 * entry["frames_recorded"]
    report = json.loads((recorded_run / "report.json").read_text())
    (shard,) = list(iter_shards(tmp_path / "d"))
    # the run's estimate (report.json rounds it to 0.01 m/s), not the medium's 1540
    assert np.allclose(shard.sound_speed_m_s, report["sound_speed"]["estimated_m_s"], atol=0.006)
    assert np.all(shard.assumed_sound_speed_m_s == 1540.0) and np.all(shard.label_class == 0)
    # the robot's poses, read independently (rosbags), interpolated to each kept frame's pulse stamp
    with AnyReader([mcap], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic in ("/tf", "/tf_static")]
        tf_t, tf_p, probe = [], [], None
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            for tr in msg.transforms:
                v = tr.transform
                if conn.topic == "/tf":
                    tf_t.append(_stamp(tr.header))
                    tf_p.append([v.translation.x, v.translation.y, v.translation.z])
                else:
                    probe = v
    assert probe is not None
    from scipy.spatial.transform import Rotation

    q = probe.rotation
    rot = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    origin = np.array([probe.translation.x, probe.translation.y, probe.translation.z])
    order = np.argsort(tf_t)
    tf_t_a, tf_p_a = np.asarray(tf_t)[order], np.asarray(tf_p)[order]
    stamps = np.load(tmp_path / "d" / manifest["shards"][0])["frame_stamp_ns"]
    base = np.stack([np.interp(stamps, tf_t_a, tf_p_a[:, k]) for k in range(3)], axis=1)
    in_probe = (base - origin) @ rot                       # R^T (p - t), row-wise
    assert np.allclose(shard.label_lateral_m, in_probe[:, 0], atol=1e-9)
    assert np.allclose(shard.label_axial_m, in_probe[:, 2], atol=1e-9)
    assert np.ptp(shard.label_lateral_m) > 15e-3          # the sweep's 20 mm is in the labels
    # the frames are the recorded ones, pulse by pulse
    with AnyReader([mcap], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        conns = [c for c in reader.connections if c.topic == "/scanner/channel_data"]
        first = next(reader.deserialize(raw, c.msgtype) for c, _t, raw in reader.messages(connections=conns)
                     if _stamp(reader.deserialize(raw, c.msgtype).header) == stamps[0])
    assert np.array_equal(np.frombuffer(bytes(first.data), "<i2").reshape(1024, 64), shard.channel_data[0])


def test_no_label_comes_from_sim_truth(recorded_run: Path, tmp_path: Path) -> None:
    mcap = recorded_run / "recording.mcap"
    bare = rewrite(mcap, tmp_path / "no_truth.mcap", drop=("/sim/truth",))
    with bare.open("rb") as f:
        assert "/sim/truth" not in {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert build([mcap], tmp_path / "a")[0] == 0 and build([bare], tmp_path / "b")[0] == 0
    (a,), (b,) = list(iter_shards(tmp_path / "a")), list(iter_shards(tmp_path / "b"))
    for name in a.__dataclass_fields__:
        assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
    ma, mb = load_manifest(tmp_path / "a"), load_manifest(tmp_path / "b")
    for m in (ma, mb):
        for e in m["recordings"]:
            e.pop("sha256"), e.pop("recording")
    assert ma == mb


def test_bad_recordings_are_refused_by_name_and_nothing_is_written(recorded_run: Path, tmp_path: Path) -> None:
    mcap = recorded_run / "recording.mcap"
    no_cal = rewrite(mcap, tmp_path / "no_tf_static.mcap", drop=("/tf_static",))
    code, output = build([mcap, no_cal], tmp_path / "o1")
    assert code == 2 and "no_tf_static.mcap" in output and "/tf_static" in output
    nominal = rewrite(mcap, tmp_path / "nominal.mcap", metadata={"hil.calibration": {"source": '"nominal"'}})
    code, output = build([nominal], tmp_path / "o2")
    assert code == 2 and "nominal.mcap" in output and "nominal probe pose" in output
    other = rewrite(mcap, tmp_path / "other_rig.mcap", metadata={"hil.run": {"rig_name": "bench_b"}})
    code, output = build([mcap, other], tmp_path / "o3")
    assert code == 2 and "other_rig.mcap" in output and "bench_b" in output
    data = mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    code, output = build([mcap, cut], tmp_path / "o4")
    assert code == 2 and "cut.mcap" in output and "corrupt" in output
    flipped = bytearray(data)
    mid = len(data) // 3
    flipped[mid : mid + 64] = bytes(64)
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(flipped))
    code, output = build([bad], tmp_path / "o5")
    assert code == 2 and "flipped.mcap" in output and "corrupt" in output
    for k in range(1, 6):
        assert not (tmp_path / f"o{k}" / "manifest.json").exists() and not list(tmp_path.glob(f"o{k}/*.npz"))


def test_the_artifact_class_takes_no_loss_where_it_is_not_labelled() -> None:
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 2, 8, 8, generator=g)
    heat = torch.zeros(2, 2, 8, 8)
    heat[:, 0, 3, 3] = 1.0
    weight = torch.tensor([[1.0, 0.0], [1.0, 1.0]])
    base = _weighted_focal_loss(logits, heat, weight)
    moved = logits.clone()
    moved[0, 1] += 5.0                                  # frame 0's artifact map: not labelled
    assert torch.allclose(_weighted_focal_loss(moved, heat, weight), base)
    moved[1, 1] += 5.0                                  # frame 1's: labelled "nothing here"
    assert _weighted_focal_loss(moved, heat, weight) > base


@pytest.fixture(scope="module")
def tiny_parent(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("parent")
    write_dataset(tmp / "sim", 16, seed=21, shard_frames=16)
    assert train(TrainConfig(tmp / "sim", tmp / "parent.pt", seed=1, epochs=1.0, batch_size=8, threads=1,
                             width=32)) is not None
    return tmp / "parent.pt"


def test_fine_tuning_mixes_recorded_and_simulated_frames_and_records_its_provenance(
        recorded_run: Path, tiny_parent: Path, tmp_path: Path) -> None:
    assert build([recorded_run], tmp_path / "rec")[0] == 0
    out = tmp_path / "tuned.pt"
    result = runner.invoke(app, ["train", "--init", str(tiny_parent), "--data", str(tmp_path / "rec"),
                                 "--sim-frames", "12", "--recorded-fraction", "0.5", "--batch-size", "4",
                                 "--epochs", "0.1", "--threads", "1", "--head-frames", "0", "--out", str(out)])
    assert result.exit_code == 0, result.output
    payload = torch.load(out, weights_only=True)
    training = payload["training"]
    assert training["parent"]["sha256"] == hashlib.sha256(tiny_parent.read_bytes()).hexdigest()
    assert training["recorded_per_batch"] == 2 and training["simulated_frames"] == 12
    assert training["datasets"][0]["variant"] == "recorded"
    assert training["datasets"][0]["recordings"][0]["sha256"] == load_manifest(tmp_path / "rec")["recordings"][0][
        "sha256"]
    assert training["settings"]["recorded_fraction"] == 0.5 and training["settings"]["sim_frames"] == 12
    assert training["steps"] == max(1, round(0.1 * training["recorded_frames"] / 2 + 0.49))
    assert payload["config"] == torch.load(tiny_parent, weights_only=True)["config"]
    # recorded frames alone cannot train a model from nothing: they label only the tip
    result = runner.invoke(app, ["train", "--data", str(tmp_path / "rec"), "--out", str(tmp_path / "x.pt")])
    assert result.exit_code == 2 and "--init" in result.output
    shutil.copy(tiny_parent, tmp_path / "nosum.pt")
    result = runner.invoke(app, ["train", "--init", str(tmp_path / "nosum.pt"), "--data", str(tmp_path / "rec"),
                                 "--out", str(tmp_path / "y.pt")])
    assert result.exit_code == 2 and "sha256" in result.output and not (tmp_path / "y.pt").exists()


def test_head_refit_on_recorded_frames(recorded_run: Path, tmp_path: Path) -> None:
    from hil.tracking.learned.recorded_head import fit_head_with_recordings

    assert build([recorded_run], tmp_path / "rec")[0] == 0
    weights = tmp_path / "m.pt"
    shutil.copy(SHIPPED, weights)
    summary = fit_head_with_recordings(weights, [tmp_path / "rec"], n_frames=30, steps=30, n_members=2)
    assert summary["recorded_frames"] == load_manifest(tmp_path / "rec")["frames"]
    assert summary["recorded_frames_with_tip_found"] >= 0.9 * summary["recorded_frames"]
    assert (tmp_path / "m.pt.sha256").read_text().split()[0] == summary["sha256"]
    det = LearnedDetector(weights)
    assert det.head is not None and det.head.state["recorded_frames"] == summary["recorded_frames"]


def test_a_trained_weights_file_is_a_detector_by_path_with_its_checksum(tiny_parent: Path, tmp_path: Path) -> None:
    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(tiny_parent, folder / "m.pt")
    shutil.copy(tiny_parent.with_name("parent.pt.sha256"), folder / "m.pt.sha256")
    (folder / "m.pt.sha256").write_text((folder / "m.pt.sha256").read_text().replace("parent.pt", "m.pt"))
    det = make_detector("models/m.pt", base_dir=tmp_path)            # relative to a protocol's folder
    assert isinstance(det, LearnedDetector) and det.name == str((folder / "m.pt").resolve())
    (folder / "m.pt.sha256").write_text("0" * 64 + "  m.pt\n")
    with pytest.raises(ConfigError, match="does not match"):
        make_detector("models/m.pt", base_dir=tmp_path)
    (folder / "m.pt.sha256").unlink()
    with pytest.raises(ConfigError, match=r"m\.pt\.sha256"):
        make_detector("models/m.pt", base_dir=tmp_path)
    with pytest.raises(ConfigError, match="not found"):
        make_detector("models/none.pt", base_dir=tmp_path)


def test_run_detect_evaluate_and_replay_take_a_weights_file(recorded_run: Path, tmp_path: Path) -> None:
    shutil.copy(SHIPPED, tmp_path / "mine.pt")
    shutil.copy(SHIPPED.with_name("amplitude_aware.pt.sha256"), tmp_path / "mine.pt.sha256")
    result = runner.invoke(app, ["replay", str(recorded_run), "--detector", str(tmp_path / "mine.pt"),
                                 "--out", str(tmp_path / "replayed")])
    assert result.exit_code == 0, result.output
    same = json.loads((recorded_run / "report.json").read_text())
    again = json.loads((tmp_path / "replayed" / "report.json").read_text())
    assert again["rejection_rate"] == same["rejection_rate"] and again["detector"] == str(tmp_path / "mine.pt")
    out = tmp_path / "eval.json"
    result = runner.invoke(app, ["evaluate", "--frames", "4", "--detectors", f"amplitude_aware,{tmp_path}/mine.pt",
                                 "--json", str(out)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())["detectors"]
    assert figures["amplitude_aware"]["source_recall"] == figures[f"{tmp_path}/mine.pt"]["source_recall"]
    # a protocol naming a weights file without its checksum: refused before anything connects
    (tmp_path / "mine.pt.sha256").unlink()
    data = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    data["tracking"]["detector"] = "mine.pt"
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(data))
    result = runner.invoke(app, ["run", str(tmp_path / "p.yaml"), "--out", str(tmp_path / "never")])
    assert result.exit_code == 2 and "mine.pt.sha256" in result.output
    assert not (tmp_path / "never").exists()
    np.savez(tmp_path / "f.npz", channel_data=np.zeros((1, 1024, 64), np.int16), fs_hz=11.88e6,
             sound_speed_m_s=1540.0, element_pitch_m=0.3e-3)
    result = runner.invoke(app, ["detect", str(tmp_path / "f.npz"), "--out", str(tmp_path / "o.jsonl"),
                                 "--detector", str(tmp_path / "mine.pt")])
    assert result.exit_code == 2 and "mine.pt.sha256" in result.output and not (tmp_path / "o.jsonl").exists()


def _train_args(data: Path, sim: Path, parent: Path, out: Path, batch: int) -> list[str]:
    return ["train", "--init", str(parent), "--data", str(data), "--sim-data", str(sim), "--recorded-fraction",
            "0.5", "--batch-size", str(batch), "--epochs", "1", "--max-frames", "16", "--threads", "1",
            "--head-frames", "0", "--lr", "1e-3", "--seed", "3", "--out", str(out)]


TORCHRUN_TOLERANCE = 1e-4   # |w2 - w1| / |w1 - w0|: two processes against one, relative to what training moved


def test_hil_train_under_torchrun_with_two_processes_matches_one(recorded_run: Path, tiny_parent: Path,
                                                                 tmp_path: Path) -> None:
    """2 gloo processes of batch 4 against 1 process of batch 8: the same frames and crops each step,
    the parent's batch-norm statistics, the loss normalised by the global batch's counts; they differ
    only in the order of float sums (measured: 7e-7 of what training moved the weights)."""
    assert build([recorded_run], tmp_path / "rec")[0] == 0
    sim = tmp_path / "sim"
    write_dataset(sim, 16, seed=31, shard_frames=16)
    one = tmp_path / "one.pt"
    result = runner.invoke(app, _train_args(tmp_path / "rec", sim, tiny_parent, one, 8))
    assert result.exit_code == 0, result.output
    two = tmp_path / "two.pt"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HIL_TORCH_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           "-m", "hil.cli", *_train_args(tmp_path / "rec", sim, tiny_parent, two, 4)],
                          capture_output=True, text=True, env=env, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    a, b = (torch.load(p, weights_only=True) for p in (one, two))
    assert b["training"]["world_size"] == 2 and a["training"]["steps"] == b["training"]["steps"] >= 3
    w0 = torch.load(tiny_parent, weights_only=True)["state_dict"]
    keys = [k for k in w0 if w0[k].is_floating_point() and "running" not in k]
    moved = torch.cat([(a["state_dict"][k] - w0[k]).flatten() for k in keys]).norm()
    apart = torch.cat([(b["state_dict"][k] - a["state_dict"][k]).flatten() for k in keys]).norm()
    print(f"two processes against one: {float(apart / moved):.2e} of what training moved")
    assert moved > 0 and apart / moved < TORCHRUN_TOLERANCE, float(apart / moved)


def test_a_fine_tune_keeps_its_parents_shape_and_refuses_another(tiny_parent: Path, tmp_path: Path) -> None:
    write_dataset(tmp_path / "d", 16, seed=22, shard_frames=16)
    for widths, option in (({"width": 64}, "--width 64"), ({"lateral_width": 16}, "--lateral-width 16")):
        with pytest.raises(ValueError, match=f"{option}: parent.pt's network is"):
            train(TrainConfig(tmp_path / "d", tmp_path / "child.pt", epochs=1.0, batch_size=8, threads=1,
                              init_weights=tiny_parent, **widths))
        assert not (tmp_path / "child.pt").exists()
    assert train(TrainConfig(tmp_path / "d", tmp_path / "child.pt", epochs=1.0, batch_size=8, threads=1,
                             init_weights=tiny_parent, width=32, lateral_width=32)) is not None
    child = torch.load(tmp_path / "child.pt", weights_only=True)["config"]
    assert child["head_width"] == 32 and child["widths"] == [32, 32]
