"""The learned detector: dataset labels, target geometry, training, the shipped model, `hil detect`."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from drivers.interfaces import ChannelFrame
from hil.cli import app
from hil.config import SelectionSpec
from hil.tracking.coherent import (
    REFLECTION_SHIFTS_M,
    Apex,
    baseband,
    fine_apex,
    matched_band,
    refine_apex,
    reflection_coherence,
    without_waveform,
)
from hil.tracking.detection import Detection
from hil.tracking.learned.dataset import (
    CLASS_ARTIFACT,
    CLASS_SOURCE,
    iter_shards,
    load_manifest,
    render_shard,
    scene_labels,
    write_dataset,
)
from hil.tracking.learned.detector import MODELS_DIR, LearnedDetector, ProximalRule, default_threads
from hil.tracking.learned.head_fit import HEAD_HARD_FRAMES, _targets, fit_head, hard_pair
from hil.tracking.learned.model import (
    InferencePlan,
    ModelConfig,
    PANet,
    RawDetection,
    decode,
    encode_targets,
    evidence_at,
    fold_batch_norms,
    native_bfloat16,
    prepare_samples,
    resolve_precision,
    temporal_as_2d,
)
from hil.tracking.learned.train import TrainConfig, train
from hil.tracking.learned.waveforms import (
    FEATURES,
    Waveform,
    WaveformHead,
    _edge_position,
    _lead_m,
    _own_place,
    companion_search,
    locate_waveforms,
    placement_band,
)
from hil.tracking.registry import DETECTORS
from hil.tracking.selection import select_tip
from sim_backends.acoustics import ProbeGeometry, ReflectionArtifact, Sphere, render_frame

runner = CliRunner()
SHIPPED = MODELS_DIR / "amplitude_aware.pt"


@pytest.fixture(autouse=True)
def one_torch_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """One torch thread: on a shared, oversubscribed CI core two threads are several times slower."""
    monkeypatch.setenv("HIL_TORCH_THREADS", "1")


# -- dataset -----------------------------------------------------------------------------------


def test_dataset_labels_and_format(tmp_path: Path) -> None:
    manifest = write_dataset(tmp_path / "ds", 10, seed=3, shard_frames=4)
    assert manifest["shards"] == ["shard-00000.npz", "shard-00001.npz", "shard-00002.npz"]
    assert load_manifest(tmp_path / "ds")["frames"] == 10
    shards = list(iter_shards(tmp_path / "ds"))
    assert [s.n_frames for s in shards] == [4, 4, 2]
    for s in shards:
        assert s.channel_data.dtype == np.int16 and s.channel_data.shape[1:] == (1024, 64)
        for f in range(s.n_frames):
            rows = s.labels_of(f)
            classes = s.label_class[rows]
            assert (classes == CLASS_SOURCE).sum() == 1 and (classes == CLASS_ARTIFACT).sum() <= 1
            src = rows[classes == CLASS_SOURCE][0]
            assert abs(s.label_lateral_m[src]) <= 74.3e-3 + 1e-12 and 20e-3 <= s.label_axial_m[src] <= 100e-3
            assert 0.9e-3 <= s.label_diameter_m[src] <= 2.1e-3 and 0.7 <= s.label_amplitude[src] <= 1.1
            for art in rows[classes == CLASS_ARTIFACT]:
                # the apex of a reflection lies at least as deep as its source (triangle inequality)
                assert s.label_axial_m[art] >= s.label_axial_m[src] - 1e-9
            assert 1440 <= s.sound_speed_m_s[f] <= 1640 and -5 <= s.snr_db[f] <= 2
    again = render_shard(ProbeGeometry(), "amplitude_aware", 3, 1, 4)
    assert np.array_equal(again.channel_data, shards[1].channel_data)


def test_point_source_variant_labels() -> None:
    s = render_shard(ProbeGeometry(), "point_source", 5, 0, 20)
    assert np.allclose(s.label_diameter_m, 0.1e-3)
    arts = s.label_class == CLASS_ARTIFACT
    assert arts.any() and np.all((s.label_amplitude[arts] >= 0.7) & (s.label_amplitude[arts] <= 1.1))


# -- target geometry ---------------------------------------------------------------------------


def test_targets_decode_back_to_the_labels() -> None:
    cfg = ModelConfig()
    lat = np.array([0.0031, -0.0412, 0.0700, 0.0055])
    ax = np.array([0.0407, 0.0253, 0.0981, 0.0600])
    cls = np.array([0, 0, 0, 1])
    c = np.array([1540.0, 1540.0, 1540.0, 1540.0])
    heat, offs, _ = encode_targets(np.arange(4), cls, lat, ax, c, 4, cfg)
    for k in range(4):
        logits = torch.logit(heat[k].clamp(1e-6, 1 - 1e-6))
        found = decode(torch.cat([logits, offs[k]]), 1540.0, cfg, threshold=0.99)
        assert len(found) == 1 and found[0].cls == cls[k]
        assert found[0].lateral_m == pytest.approx(lat[k], abs=1e-7)
        assert found[0].axial_m == pytest.approx(ax[k], abs=1e-7)


def test_prepare_samples_shifts_and_resamples() -> None:
    cfg = ModelConfig()
    x = np.zeros((700, 64), dtype=np.int16)
    x[100, 5] = 1000
    shifted = prepare_samples(x, cfg.fs_hz, 20 / cfg.fs_hz, cfg)
    assert shifted.shape == (1024, 64) and shifted[120, 5] == 1000 and shifted[:, 5].sum() == 1000
    slow = np.zeros((600, 64), dtype=np.float32)
    slow[:, 0] = np.arange(600)
    out = prepare_samples(slow, cfg.fs_hz / 2, 0.0, cfg)
    assert out[200, 0] == pytest.approx(100.0) and out[1023, 0] == pytest.approx(511.5)


# -- training ----------------------------------------------------------------------------------


def test_training_a_few_steps_lowers_the_loss(tmp_path: Path) -> None:
    write_dataset(tmp_path / "tiny", 48, seed=11, shard_frames=24)
    out = tmp_path / "tiny.pt"
    result = train(TrainConfig(tmp_path / "tiny", out, seed=4, epochs=4.0, batch_size=8, lr=3e-3, threads=1,
                               width=64, lateral_width=16))
    assert result is not None and result.steps == 24
    first, last = np.mean(result.losses[:4]), np.mean(result.losses[-4:])
    assert last < 0.7 * first
    digest = hashlib.sha256(out.read_bytes()).hexdigest()
    assert (tmp_path / "tiny.pt.sha256").read_text().split()[0] == digest == result.sha256
    det = LearnedDetector(out)
    assert det.name == "amplitude_aware" and det.checksum == digest and det.config.head_width == 64
    assert det.config.widths == (16, 16)
    (tmp_path / "tiny.pt.sha256").write_text("0" * 64 + "  tiny.pt\n")
    with pytest.raises(ValueError, match="does not match"):
        LearnedDetector(out)


def test_training_is_reproducible_from_its_seed(tmp_path: Path) -> None:
    write_dataset(tmp_path / "tiny", 24, seed=12, shard_frames=24)

    def weights(seed: int, name: str) -> dict[str, torch.Tensor]:
        cfg = TrainConfig(tmp_path / "tiny", tmp_path / name, seed=seed, epochs=1.0, batch_size=8, lr=3e-3,
                          threads=1, width=32)
        assert train(cfg) is not None
        state: dict[str, torch.Tensor] = torch.load(tmp_path / name, weights_only=True)["state_dict"]
        return state

    first, again, other = weights(5, "a.pt"), weights(5, "b.pt"), weights(6, "c.pt")
    assert all(torch.equal(first[k], again[k]) for k in first)                  # bit for bit
    assert not all(torch.equal(first[k], other[k]) for k in first)


# -- the shipped model -------------------------------------------------------------------------


def test_shipped_model_checksum_matches() -> None:
    sidecar = SHIPPED.with_name(SHIPPED.name + ".sha256")
    assert SHIPPED.stat().st_size < 4_000_000
    assert sidecar.read_text().split()[0] == hashlib.sha256(SHIPPED.read_bytes()).hexdigest()
    det = DETECTORS["amplitude_aware"]()
    assert det.name == "amplitude_aware" and getattr(det, "checksum", "") == sidecar.read_text().split()[0]


def _fixed_frames() -> tuple[list[ChannelFrame], list[tuple[float, float]]]:
    g = ProbeGeometry()
    truth = [(2.0e-3, 40e-3), (-5.0e-3, 30e-3), (0.0, 70e-3), (25e-3, 45e-3), (-14e-3, 40e-3)]
    frames = []
    for k, (x, z) in enumerate(truth):
        samples = render_frame(g, [Sphere(x, z, 1.5e-3, 1.0)], 1540.0, 0.0, np.random.default_rng(100 + k))
        frames.append(ChannelFrame(samples, g.fs_hz, 1540.0, g.pitch_m, 0.0, k, k, 0))
    return frames, truth


def test_detections_on_fixed_frames_are_stable_and_on_the_tip() -> None:
    det = LearnedDetector(SHIPPED)
    frames, truth = _fixed_frames()
    for frame, (x, z) in zip(frames, truth, strict=True):
        first, second = det.detect(frame), det.detect(frame)
        assert first == second
        tip = select_tip(first, SelectionSpec())
        assert tip is not None and tip.score > 0.5
        assert abs(tip.lateral_m - x) < 0.3e-3 and abs(tip.axial_m - z) < 0.3e-3


def _without_second_look(det: LearnedDetector) -> LearnedDetector:
    """`det` with the second look at the detector's own threshold: its weaker peaks are the first look's."""
    second_look = dataclasses.replace(det.detector_config.second_look, threshold=det.threshold)
    det.detector_config = dataclasses.replace(det.detector_config, second_look=second_look)
    return det


def test_a_frame_without_a_source_gets_a_second_look_at_weaker_peaks() -> None:
    """A Table I source of the dev seed (frame 594): 52 mm beyond the array's axis at 21 mm depth, in a
    1590 m/s medium, a reflection 5 mm beside it, -3.9 dB channel SNR. The network's peak there stays
    under 0.2 and the first look finds nothing; at the second look's 0.1 the head places and labels
    it. Measured over noise draws 0-7: 0.45-0.95 mm from the source with the second look, no source
    in any without; bounds: 1.0 mm in each of draws 0-3 (measured at most 0.72)."""
    g = ProbeGeometry()
    source = Sphere(52.4e-3, 20.6e-3, 0.914e-3, 1.054)
    reflection = ReflectionArtifact(47.80e-3, 21.75e-3, 4.742e-3, 0.914e-3, 0.306)
    with_it = LearnedDetector(SHIPPED, precision="float32")
    without = _without_measured_speed_look(_without_second_look(LearnedDetector(SHIPPED, precision="float32")))
    for seed in range(4):
        samples = render_frame(g, [source, reflection], 1590.0, -3.92, np.random.default_rng(seed))
        frame = ChannelFrame(samples, g.fs_hz, 1540.0, g.pitch_m, 0.0, seed, seed, 0)
        assert not [d for d in without.detect(frame) if d.label == "source"]
        found = [d for d in with_it.detect(frame) if d.label == "source"]
        assert found and min(math.hypot(d.lateral_m - source.lateral_m, d.axial_m - source.axial_m)
                             for d in found) < 1.0e-3


def _without_measured_speed_look(det: LearnedDetector) -> LearnedDetector:
    """`det` with no look at the measured speed (a difference no speed can have)."""
    second_look = dataclasses.replace(det.detector_config.second_look, measured_speed_min_difference_m_s=math.inf)
    det.detector_config = dataclasses.replace(det.detector_config, second_look=second_look)
    return det


def test_a_frame_without_a_source_gets_a_look_at_the_speed_it_measured() -> None:
    """A Table I source of the dev seed (frame 671): 72 mm beyond the array's axis at 23 mm depth, in a
    1440 m/s medium under a 1540 header, -1.5 dB channel SNR, no artifact. At the header's speed its
    apex lands 20 mm shallower, the patch there focuses at 0.6 and the head calls it nothing; at the
    speed the fit measures it focuses and is a source. Measured over noise draws 0-7: 0.10-1.03 mm
    from it with the look, at 1438-1446 m/s; without it no source in 7 of 8. Draws 0, 1, 3 and 4
    (none without): bounds 0.5 mm (measured at most 0.29) and 3 m/s (at most 1.8)."""
    g = ProbeGeometry()
    source = Sphere(-72.1e-3, 23.2e-3, 1.386e-3, 0.835)
    with_it = LearnedDetector(SHIPPED, precision="float32")
    without = _without_measured_speed_look(LearnedDetector(SHIPPED, precision="float32"))
    for seed in (0, 1, 3, 4):
        samples = render_frame(g, [source], 1440.0, -1.47, np.random.default_rng(seed))
        frame = ChannelFrame(samples, g.fs_hz, 1540.0, g.pitch_m, 0.0, seed, seed, 0)
        assert not [d for d in without.detect(frame) if d.label == "source"]
        found = [d for d in with_it.detect(frame) if d.label == "source"]
        assert found
        best = min(found, key=lambda d: math.hypot(d.lateral_m - source.lateral_m, d.axial_m - source.axial_m))
        assert math.hypot(best.lateral_m - source.lateral_m, best.axial_m - source.axial_m) < 0.5e-3
        assert abs(best.sound_speed_m_s - 1440.0) < 3.0


def test_the_later_looks_leave_a_frame_with_a_source_as_the_first_look_found_it() -> None:
    """40 Table I frames: wherever the first look labels a waveform a source, the detections are its,
    bit for bit; the second look and the look at the measured speed run only in the others."""
    shard = render_shard(ProbeGeometry(), "amplitude_aware", 4242, 1, 40, assumed_sound_speed_m_s=1540.0)
    with_it = LearnedDetector(SHIPPED, precision="float32")
    without = _without_measured_speed_look(_without_second_look(LearnedDetector(SHIPPED, precision="float32")))
    with_source = 0
    for f in range(shard.n_frames):
        first = without.detect(shard.frame(f))
        if any(d.label == "source" for d in first):
            with_source += 1
            assert with_it.detect(shard.frame(f)) == first
    assert with_source >= 30


def test_the_network_in_bfloat16_finds_what_it_finds_in_float32() -> None:
    exact = LearnedDetector(SHIPPED, precision="float32")
    fast = LearnedDetector(SHIPPED, precision="bfloat16")
    assert (exact.precision, fast.precision) == ("float32", "bfloat16")
    assert resolve_precision("auto") == ("bfloat16" if native_bfloat16() else "float32")
    frames, _ = _fixed_frames()
    for frame in frames:
        a, b = exact.raw(frame), fast.raw(frame)
        assert b.dtype == torch.float32 and not torch.equal(a, b)    # it does compute in bfloat16
        # the logits: 0.21 at most over 50 Table I frames
        assert float((a[:2] - b[:2]).abs().max()) < 0.5
        da, db = exact.detect(frame), fast.detect(frame)
        assert [d.label for d in da] == [d.label for d in db]
        for u, v in zip(da, db, strict=True):
            assert abs(u.lateral_m - v.lateral_m) < 0.05e-3 and abs(u.axial_m - v.axial_m) < 0.05e-3
            assert abs(u.score - v.score) < 0.05
    with pytest.raises(ValueError, match="float32 or bfloat16"):
        InferencePlan(exact.model, torch.float16)
    with pytest.raises(ValueError, match="auto, float32, bfloat16"):
        LearnedDetector(SHIPPED, precision="float16")


def test_proximal_rule_reports_the_shallowest_waveform() -> None:
    class Fixed:
        name = "fixed"

        def detect(self, frame: ChannelFrame) -> list[Detection]:
            return [Detection("source", 0.0, 0.040, 0.9, 0.9), Detection("source", 1e-3, 0.030, 0.5, 0.1),
                    Detection("artifact", 0.0, 0.020, 0.1, 0.05)]

    frames, _ = _fixed_frames()
    found = ProximalRule(Fixed(), "p", min_score=0.3).detect(frames[0])
    assert [d.label for d in found] == ["artifact", "source"]
    assert select_tip(found, SelectionSpec()).axial_m == pytest.approx(0.030)  # type: ignore[union-attr]


# -- hil detect --------------------------------------------------------------------------------


def _write_frames(path: Path, dtype: type = np.int16, samples: int = 900, t0: bool = True) -> list[tuple[float, float]]:
    frames, truth = _fixed_frames()
    data = np.stack([f.samples[:samples] for f in frames]).astype(dtype)
    fields: dict[str, object] = {"channel_data": data, "fs_hz": frames[0].fs_hz,
                                 "sound_speed_m_s": np.full(len(frames), 1540.0), "element_pitch_m": 0.3e-3}
    if t0:
        fields["t0_s"] = 0.0
    np.savez(path, **fields)  # type: ignore[arg-type]
    return truth


@pytest.mark.parametrize("dtype", [np.int16, np.float32])
def test_hil_detect_round_trips(tmp_path: Path, dtype: type) -> None:
    truth = _write_frames(tmp_path / "frames.npz", dtype, t0=dtype is np.int16)
    out = tmp_path / "det.jsonl"
    result = runner.invoke(app, ["detect", str(tmp_path / "frames.npz"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert [line["frame"] for line in lines] == list(range(len(truth)))
    for line, (x, z) in zip(lines, truth, strict=True):
        for d in line["detections"]:
            assert set(d) == {"label", "lateral_mm", "axial_mm", "score", "amplitude", "sound_speed_m_s"}
            assert d["label"] in ("source", "artifact") and 0 <= d["score"] <= 1
        tip = line["tip"]
        assert set(tip) == {"lateral_mm", "axial_mm", "score", "amplitude", "sound_speed_m_s"}
        assert math.hypot(tip["lateral_mm"] - 1e3 * x, tip["axial_mm"] - 1e3 * z) < 1.0


def test_hil_detect_rejects_bad_files(tmp_path: Path) -> None:
    (tmp_path / "text.npz").write_text("not an archive")
    np.savez(tmp_path / "nopitch.npz", channel_data=np.zeros((1, 64, 64), np.int16), fs_hz=1e7, sound_speed_m_s=1540.0)
    np.savez(tmp_path / "dtype.npz", channel_data=np.zeros((1, 64, 64), np.int32), fs_hz=1e7, sound_speed_m_s=1540.0,
             element_pitch_m=3e-4)
    np.savez(tmp_path / "speed.npz", channel_data=np.zeros((2, 64, 64), np.int16), fs_hz=1e7,
             sound_speed_m_s=np.array([1540.0, 1540.0, 1540.0]), element_pitch_m=3e-4)
    np.savez(tmp_path / "chans.npz", channel_data=np.zeros((1, 64, 32), np.int16), fs_hz=1e7, sound_speed_m_s=1540.0,
             element_pitch_m=3e-4)
    cases = {"text.npz": "not an .npz", "nopitch.npz": "element_pitch_m", "dtype.npz": "int16 or float32",
             "speed.npz": "sound_speed_m_s", "chans.npz": "channels", "missing.npz": "not found"}
    for name, needle in cases.items():
        result = runner.invoke(app, ["detect", str(tmp_path / name), "--out", str(tmp_path / "o.jsonl")])
        assert result.exit_code == 2, (name, result.output)
        assert needle in " ".join(result.output.split()), (name, result.output)
    result = runner.invoke(app, ["detect", str(tmp_path / "chans.npz"), "--out", str(tmp_path / "o.jsonl"),
                                 "--detector", "nope"])
    assert result.exit_code == 2 and "unknown detector" in result.output
    result = runner.invoke(app, ["detect", str(tmp_path / "chans.npz"), "--out", str(tmp_path / "o.jsonl"),
                                 "--precision", "float16"])
    assert result.exit_code == 2 and "bfloat16" in result.output and not (tmp_path / "o.jsonl").exists()


def test_dataset_train_evaluate_commands(tmp_path: Path) -> None:
    result = runner.invoke(app, ["dataset", "--out", str(tmp_path / "d"), "--frames", "6", "--variant", "nope"])
    assert result.exit_code == 2 and "variant" in result.output
    result = runner.invoke(app, ["dataset", "--out", str(tmp_path / "d"), "--frames", "6", "--seed", "2"])
    assert result.exit_code == 0, result.output
    assert load_manifest(tmp_path / "d")["frames"] == 6
    result = runner.invoke(app, ["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "m.pt")])
    assert result.exit_code == 2 and "manifest" in result.output
    out = tmp_path / "eval.json"
    result = runner.invoke(app, ["evaluate", "--data", str(tmp_path / "d"), "--detectors", "amplitude_aware",
                                 "--json", str(out)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())["detectors"]["amplitude_aware"]
    assert figures["sources_inside"] + figures["sources_outside"] == 6
    assert 0 <= figures["source_recall"] <= 1 and 0 <= figures["artifact_chosen_as_tip_rate"] <= 1
    result = runner.invoke(app, ["evaluate", "--detectors", "nope", "--frames", "2"])
    assert result.exit_code == 2 and "unknown detector" in result.output


def test_scoring_counts_the_match_radius_the_errors_the_artifact_as_tip_and_the_reflection_split() -> None:
    """`score_detector` against detectors whose every output is known: one that places the source
    with a set offset in frames without an artifact and reports nothing in the others, and one that
    reports a `source` at the artifact's label."""
    from hil.tracking.learned.evaluate import reflection_bin, score_detector

    assert reflection_bin(1.0, []) == "none"
    assert reflection_bin(1.0, [0.1, 0.29]) == "below_0.3"
    assert reflection_bin(0.8, [0.24]) == "0.3_to_0.7"          # 0.30 of the source: the upper bin
    assert reflection_bin(1.0, [0.2, 0.69]) == "0.3_to_0.7"
    assert reflection_bin(0.7, [0.77]) == "above_0.7"
    assert reflection_bin(1.0, [math.nan]) == "unknown"
    shard = render_shard(ProbeGeometry(), "amplitude_aware", 3, 0, 16)
    labels = {f: list(shard.labels_of(f)) for f in range(16)}
    with_artifact = {f for f, rows in labels.items() if any(shard.label_class[r] == CLASS_ARTIFACT for r in rows)}
    assert 0 < len(with_artifact) < 16

    def at(r: int, dx_m: float = 0.0, dz_m: float = 0.0) -> Detection:
        return Detection("source", float(shard.label_lateral_m[r]) + dx_m, float(shard.label_axial_m[r]) + dz_m,
                         0.9, 0.5)

    class Offset:
        name = "offset"

        def __init__(self, dx_m: float, dz_m: float) -> None:
            self.dx_m, self.dz_m = dx_m, dz_m

        def detect(self, frame: ChannelFrame) -> list[Detection]:
            f = frame.frame_counter
            return [] if f in with_artifact else [at(r, self.dx_m, self.dz_m) for r in labels[f]]

    alone = 16 - len(with_artifact)
    figures = score_detector(Offset(1.2e-3, 0.9e-3), [shard])          # 1.5 mm off: found
    assert figures["source_recall"] == round(alone / 16, 4)
    assert figures["source_recall_by_reflection"]["none"] == {"sources": alone, "recall": 1.0}
    assert sum(v["sources"] for v in figures["source_recall_by_reflection"].values()) == 16
    assert all(v["recall"] == 0.0 for k, v in figures["source_recall_by_reflection"].items() if k != "none")
    assert figures["artifact_chosen_as_tip_rate"] == 0.0
    for split in figures["localisation_mm"].values():
        assert split["lateral"]["mean"] == pytest.approx(1.2, abs=1e-4)       # signed: detection minus label
        assert split["axial"]["mean"] == pytest.approx(0.9, abs=1e-4)
        assert split["axial"]["median_abs"] == pytest.approx(0.9, abs=1e-4)
    assert sum(figures["localisation_mm"][k]["lateral"]["n"] for k in ("inside", "outside")
               if k in figures["localisation_mm"]) == alone
    figures = score_detector(Offset(2.1e-3, 0.0), [shard])              # 2.1 mm off: missed, its error kept
    assert figures["source_recall"] == 0.0
    assert sum(figures["localisation_mm"][k]["lateral"]["n"] for k in ("inside", "outside")
               if k in figures["localisation_mm"]) == alone

    class ArtifactAsSource:
        name = "artifact_as_source"

        def detect(self, frame: ChannelFrame) -> list[Detection]:
            return [at(r) for r in labels[frame.frame_counter] if shard.label_class[r] == CLASS_ARTIFACT]

    def apart(f: int) -> bool:
        (src,) = (r for r in labels[f] if shard.label_class[r] == CLASS_SOURCE)
        (art,) = (r for r in labels[f] if shard.label_class[r] == CLASS_ARTIFACT)
        return bool(math.hypot(shard.label_lateral_m[src] - shard.label_lateral_m[art],
                               shard.label_axial_m[src] - shard.label_axial_m[art]) > 2e-3)

    figures = score_detector(ArtifactAsSource(), [shard])
    assert figures["artifact_chosen_as_tip_rate"] == round(sum(map(apart, with_artifact)) / len(with_artifact), 4)
    assert figures["artifact_chosen_as_tip_rate"] > 0


# -- the second stage: placement by the beamformer, classification by the head ----------------


def _frame(absorbers: list[Sphere | ReflectionArtifact], snr_db: float | None = 0.0, seed: int = 5) -> ChannelFrame:
    g = ProbeGeometry()
    samples = render_frame(g, absorbers, 1540.0, snr_db, np.random.default_rng(seed))
    return ChannelFrame(samples, g.fs_hz, 1540.0, g.pitch_m, 0.0, 0, 0, 0)


def test_refine_apex_finds_an_apex_beyond_the_edge_from_its_arrival_time() -> None:
    x, z = 30e-3, 40e-3
    frame = _frame([Sphere(x, z, 1.5e-3, 1.0)])
    band = matched_band(frame.n_samples, frame.fs_hz, 2.7e6, 0.74)
    iq = baseband(frame, band)
    edge = 31.5 * frame.element_pitch_m
    t_first = math.hypot(x - edge, z) / 1540.0
    # the angle 20 mm wrong along the circle, as the network reads an apex far outside: found anyway
    apex = refine_apex(iq, frame, band, 50e-3, 21e-3, t_first)
    assert math.hypot(apex.lateral_m - x, apex.axial_m - z) < 0.3e-3 and apex.coherence > 0.9
    # told a wrong time (5 mm of path), the search stays on the wrong circle: the time is what it trusts
    wrong = refine_apex(iq, frame, band, 50e-3, 21e-3, t_first + 5e-3 / 1540.0)
    assert math.hypot(wrong.lateral_m - x, wrong.axial_m - z) > 1e-3


def test_reflection_coherence_reads_the_delay_of_an_artifact() -> None:
    tip = Sphere(0.0, 35e-3, 1.5e-3, 1.0)
    art = ReflectionArtifact.from_reflector(tip, 2e-3, 30e-3, 1.0)      # shift 5.4 mm
    for absorber, expected in ((tip, 0.0), (art, art.shift_m)):
        frame = _frame([absorber], snr_db=None)
        band = matched_band(frame.n_samples, frame.fs_hz, 2.7e6, 0.74)
        lateral, axial = absorber.label_m
        coh = reflection_coherence(baseband(frame, band), frame, band, lateral, axial)
        best = REFLECTION_SHIFTS_M[int(np.argmax(coh))]
        nearest = min(REFLECTION_SHIFTS_M, key=lambda s: abs(s - expected))
        assert best == nearest, (coh, expected)


def test_without_waveform_takes_out_one_arrival_curve_and_keeps_the_next() -> None:
    near, far = Sphere(1e-3, 40e-3, 1.5e-3, 1.0), Sphere(1e-3, 46e-3, 1.5e-3, 1.0)
    frame = _frame([near, far], snr_db=None)
    band = placement_band(frame)
    iq = baseband(frame, band)

    def brightest(data: np.ndarray, sphere: Sphere) -> float:   # a sphere's image is a ring: its maximum
        return fine_apex(data, frame, band, sphere.lateral_m, sphere.axial_m).magnitude

    rest = without_waveform(iq, frame, band, near.lateral_m, near.axial_m)
    assert brightest(rest, near) < 0.1 * brightest(iq, near)                 # the near one is gone
    assert abs(brightest(rest, far) - brightest(iq, far)) < 0.05 * brightest(iq, far)   # 6 mm behind: kept
    assert np.array_equal(iq, baseband(frame, band))                         # on a copy


def _placed(frame: ChannelFrame, lateral_m: float, axial_m: float, evidence: tuple[float, float]) -> Waveform:
    band = placement_band(frame)
    iq = baseband(frame, band)
    apex = fine_apex(iq, frame, band, lateral_m, axial_m)
    w = Waveform(apex, (lateral_m, axial_m), 0.0, list(evidence), 1)
    coh = reflection_coherence(iq, frame, band, apex.lateral_m, apex.axial_m)
    best = int(np.argmax(coh))
    w.reflection = (float(coh[best] - coh[0]), REFLECTION_SHIFTS_M[best])
    return w


def test_companion_search_finds_the_source_a_bright_reflection_hides() -> None:
    """A reflector 4 mm beside and 1 mm above the tip: its reflection, as bright, lies 5 mm off, deeper."""
    tip = Sphere(2e-3, 40e-3, 1.5e-3, 1.0)
    art = ReflectionArtifact.from_reflector(tip, 6e-3, 39e-3, 0.95)
    frame = _frame([tip, art], snr_db=2.0)
    band = placement_band(frame)
    iq = baseband(frame, band)
    reflection = _placed(frame, *art.label_m, (0.1, 0.6))
    assert math.hypot(reflection.apex.lateral_m - art.label_m[0], reflection.apex.axial_m - art.label_m[1]) < 1e-3
    found = companion_search(iq, frame, band, reflection)
    assert found is not None and found.coherence > 0.9
    assert math.hypot(found.lateral_m - tip.lateral_m, found.axial_m - tip.axial_m) < 0.5e-3
    # the reflection's own frame without the source: nothing focused beside it
    alone = _frame([art], snr_db=2.0)
    assert companion_search(baseband(alone, band), alone, band, _placed(alone, *art.label_m, (0.1, 0.6))) is None


def test_a_peak_whose_patch_walked_to_a_brighter_neighbour_keeps_its_own_waveform() -> None:
    """The network's peak on a reflection 5 mm from the tip; its patch went to the tip: look again there.

    This checks the decision (a waveform there or not, no second look far beyond the edge); in this
    clean frame a patch on the raw data would find the reflection too, so it does not show that the
    subtraction is needed (the companion test does, for its search).
    """
    tip = Sphere(2e-3, 40e-3, 1.5e-3, 1.0)
    art = ReflectionArtifact.from_reflector(tip, 6e-3, 39e-3, 0.95)
    half_aperture = 32 * 0.3e-3
    peak = RawDetection(1, art.label_m[0], art.label_m[1], 0.5)
    for absorbers, expect_own in (([tip, art], True), ([tip], False)):
        frame = _frame(absorbers, snr_db=2.0)
        band = placement_band(frame)
        iq = baseband(frame, band)
        walked_to = fine_apex(iq, frame, band, tip.lateral_m, tip.axial_m)
        own = _own_place(iq, frame, band, peak, walked_to, half_aperture)
        if expect_own:
            assert own is not None
            assert math.hypot(own.lateral_m - art.label_m[0], own.axial_m - art.label_m[1]) < 1e-3
        else:                                    # nothing at the peak's place once the tip is taken out
            assert own is None
    # a peak beyond the array's edge plus OWN_EDGE_M: its walk is the arc search's job, no second look
    far = RawDetection(1, 20e-3, 40e-3, 0.5)
    assert _own_place(iq, frame, band, far, walked_to, half_aperture) is None


def test_the_cli_default_of_hard_head_frames_is_the_library_one() -> None:
    import inspect

    from hil.cli import train as train_cli
    assert inspect.signature(train_cli).parameters["head_hard_frames"].default == HEAD_HARD_FRAMES


def test_a_source_leads_its_reflection_on_every_element() -> None:
    rng = np.random.default_rng(3)
    xe = (np.arange(64) - 31.5) * 0.3e-3
    for _ in range(20):
        tip = Sphere(float(rng.uniform(-15e-3, 15e-3)), 40e-3, 1.5e-3, 1.0)
        d, a = float(rng.uniform(2e-3, 10e-3)), float(rng.uniform(-math.pi, 0.0))
        x, z = tip.lateral_m + d * math.cos(a), tip.axial_m + d * math.sin(a)
        art = ReflectionArtifact.from_reflector(tip, x, z, 1.0)
        source = Waveform(Apex(tip.lateral_m, tip.axial_m, 1.0, 1.0), (0.0, 0.0), 0.0, [1.0, 0.0], 1)
        reflection = Waveform(Apex(*art.label_m, 1.0, 1.0), (0.0, 0.0), 0.0, [0.0, 1.0], 1,
                              reflection=(0.1, art.shift_m))
        assert _lead_m(source, reflection, xe) >= 0.0 > _lead_m(reflection, source, xe) - 1e-9


def test_edge_position_says_how_far_beyond_the_nearer_edge_an_apex_lies() -> None:
    half = 9.6e-3                                   # 64 elements of 0.3 mm
    centre = _edge_position(Apex(0.0, 40e-3, 1.0, 1.0), half)
    assert centre == pytest.approx((0.0, -0.96))
    beyond = _edge_position(Apex(-13.6e-3, 40e-3, 1.0, 1.0), half)
    assert beyond == pytest.approx((0.1, 0.4))     # 4 mm beyond the left edge at 40 mm depth
    assert _edge_position(Apex(13.6e-3, 40e-3, 1.0, 1.0), half) == pytest.approx(beyond)
    assert _edge_position(Apex(74e-3, 20e-3, 1.0, 1.0), half) == (3.0, 3.0)   # clipped far beyond
    assert _edge_position(Apex(0.0, 20e-3, 1.0, 1.0), half) == pytest.approx(centre)  # under the array: no depth


def test_locate_waveforms_merges_the_networks_ridge_into_one_waveform() -> None:
    det = LearnedDetector(SHIPPED)
    x, z = -45e-3, 50e-3
    frame = _frame([Sphere(x, z, 1.5e-3, 1.0)], snr_db=2.0)
    out, peaks = det.network(frame)
    waves = locate_waveforms(frame, peaks, out, det.config)
    focused = [w for w in waves if w.apex.coherence > 0.8]
    assert len(focused) == 1 and sum(w.peaks for w in waves) <= len(peaks)
    assert math.hypot(focused[0].apex.lateral_m - x, focused[0].apex.axial_m - z) < 0.5e-3


def test_head_targets_give_a_source_precedence_over_a_nearer_artifact() -> None:
    """A waveform within 2 mm of the source has found it, even when a reflection's apex is nearer."""
    def wave(x_mm: float, z_mm: float) -> Waveform:
        return Waveform(Apex(x_mm * 1e-3, z_mm * 1e-3, 0.9, 1.0), (0.0, 0.0), 0.0, [0.5, 0.5], 1)

    labels = [(CLASS_SOURCE, 0.0, 40e-3), (CLASS_ARTIFACT, 1e-3, 40.5e-3)]
    waves = [wave(0.9, 40.4), wave(2.5, 40.5), wave(10.0, 40.0), wave(-1.0, 40.0)]
    assert _targets(labels, waves, 2e-3) == [CLASS_SOURCE, CLASS_ARTIFACT, 2, CLASS_SOURCE]


@pytest.mark.parametrize("threads", [1, 2])
def test_detect_on_one_torch_thread_or_two_equals_the_serial_path(threads: int,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """On one thread the baseband is computed beside the network, on two after it: the same detections
    as the placement computing it itself, and the network's output the same bits either way."""
    det = LearnedDetector(SHIPPED)
    frames, _ = _fixed_frames()
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    one_thread = [det.raw(frame).clone() for frame in frames]
    submitted = []
    side = det._side
    assert side is not None
    real_submit = side.submit
    monkeypatch.setattr(side, "submit", lambda *a, **k: submitted.append(a) or real_submit(*a, **k))
    try:
        torch.set_num_threads(threads)
        for frame, raw_one in zip(frames, one_thread, strict=True):
            out, found = det.network(frame)
            assert torch.equal(out, raw_one)
            assert det.detect(frame) == det._look(frame, found, out)[0]     # iq computed in place
    finally:
        torch.set_num_threads(before)
    assert len(submitted) == (len(frames) if threads == 1 else 0)               # beside only on one thread
    assert LearnedDetector(SHIPPED, use_head=False)._side is None               # no placement, no thread


def test_the_network_takes_two_threads_where_the_process_has_two_cores(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HIL_TORCH_THREADS", raising=False)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert default_threads() == 1
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)))
    assert default_threads() == 2
    monkeypatch.delattr(os, "sched_getaffinity")                 # macOS, Windows: the machine's cores
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert default_threads() == 1
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert default_threads() == 2
    monkeypatch.setenv("HIL_TORCH_THREADS", "3")
    assert default_threads() == 3


def test_waveform_head_refuses_other_features() -> None:
    with pytest.raises(ValueError, match="features"):
        WaveformHead({"features": ["coherence"], "mean": [0.0], "std": [1.0], "hidden": 4, "members": []})


def test_fit_head_stores_a_head_the_detector_loads(tmp_path: Path) -> None:
    weights = tmp_path / "m.pt"
    weights.write_bytes(SHIPPED.read_bytes())
    summary = fit_head(weights, n_frames=40, steps=30, n_members=2, hard_frames=10)
    assert summary["hard_frames"] == 10 and summary["hard_in_frames"] <= 40
    sidecar = weights.with_name("m.pt.sha256")
    assert sidecar.read_text().split()[0] == summary["sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    det = LearnedDetector(weights)
    assert det.head is not None and det.head.state["features"] == list(FEATURES) and len(det.head.members) == 2
    dets = det.detect(_fixed_frames()[0][0])
    assert all(0.0 <= d.score <= 1.0 and d.label in ("source", "artifact") for d in dets)


def test_hard_pair_is_a_bright_reflection_near_its_source() -> None:
    source = (CLASS_SOURCE, 0.0, 40e-3, 1.0)
    assert hard_pair([source, (CLASS_ARTIFACT, 3e-3, 42e-3, 0.9)])
    assert not hard_pair([source, (CLASS_ARTIFACT, 3e-3, 42e-3, 0.4)])        # faint: the head's usual case
    assert not hard_pair([source, (CLASS_ARTIFACT, 12e-3, 45e-3, 0.9)])       # far from its source
    assert not hard_pair([source])
    frames = render_shard(ProbeGeometry(), "amplitude_aware", 1, 1, 5, keep=lambda s: hard_pair(
        [(c, x, z, amp) for c, x, z, amp, _ in scene_labels(s)]))
    assert all(hard_pair([(int(frames.label_class[r]), float(frames.label_lateral_m[r]),
                           float(frames.label_axial_m[r]), float(frames.label_amplitude[r]))
                          for r in frames.labels_of(f)]) for f in range(frames.n_frames))


def test_evidence_at_reads_the_network_where_the_source_is() -> None:
    det = LearnedDetector(SHIPPED)
    frame = _frame([Sphere(2e-3, 40e-3, 1.5e-3, 1.0)], snr_db=2.0)
    out, _ = det.network(frame)
    here = evidence_at(out, 2e-3, 40e-3, 1540.0, det.config)
    away = evidence_at(out, -30e-3, 80e-3, 1540.0, det.config)
    assert here[0] > 0.3 and here[0] > here[1] and max(away) < 0.05
    assert evidence_at(out, 0.0, 1.0, 1540.0, det.config) == (0.0, 0.0)        # off the grid


def test_evidence_at_agrees_with_the_decodes_vectorised_heat_mass() -> None:
    """evidence_at is a scalar fast path; it must read the same cell and mass as decode's helpers."""
    from hil.tracking.learned.model import _class_mass, _window_heat, first_arrival_s, target_mass

    det = LearnedDetector(SHIPPED)
    cfg = det.config
    out, _ = det.network(_frame([Sphere(-6e-3, 35e-3, 1.5e-3, 1.0), Sphere(30e-3, 70e-3, 1.5e-3, 0.8)], snr_db=0.0))
    rng = np.random.default_rng(8)
    for x, z, c in zip(rng.uniform(-0.08, 0.08, 400), rng.uniform(0.0, 0.12, 400), rng.uniform(1440, 1640, 400),
                       strict=True):
        i = math.floor(float(first_arrival_s(x, z, c, cfg)) * cfg.fs_hz / cfg.axial_stride)
        j = math.floor((x - cfg.lateral_range_m[0]) / cfg.lateral_cell_m)
        if 0 <= i < cfg.n_rows and 0 <= j < cfg.n_lateral:
            window = _window_heat(out.numpy()[:2], np.array([i]), np.array([j]))
            expected = tuple(_class_mass(window, target_mass(cfg))[:, 0])
        else:
            expected = (0.0, 0.0)
        assert evidence_at(out, x, z, c, cfg) == pytest.approx(expected, abs=1e-12)


def test_fit_head_refuses_a_network_that_finds_nothing(tmp_path: Path) -> None:
    write_dataset(tmp_path / "d", 16, seed=4)
    result = train(TrainConfig(tmp_path / "d", tmp_path / "m.pt", epochs=1.0, batch_size=8, threads=1))
    assert result is not None
    before = (tmp_path / "m.pt").read_bytes()
    with pytest.raises(ValueError, match="too few to fit the waveform head"):
        fit_head(tmp_path / "m.pt", n_frames=8, steps=5)
    assert (tmp_path / "m.pt").read_bytes() == before


def test_decode_refuses_a_threshold_outside_0_1() -> None:
    out = torch.zeros(4, ModelConfig().n_rows, ModelConfig().n_lateral)
    for bad in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="threshold"):
            decode(out, 1540.0, ModelConfig(), threshold=bad)
    assert decode(out, 1540.0, ModelConfig(), threshold=0.6) == []       # heat 0.5 everywhere: below it


def test_inference_graph_gives_the_training_graph_outputs() -> None:
    """Folded batch norms and the 2-D temporal layers change the arithmetic's order, not its result."""
    torch.manual_seed(3)
    net = PANet(ModelConfig(head_width=32))
    with torch.no_grad():                                  # batch-norm statistics that are not the identity
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm1d | torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    net.eval()
    x = torch.from_numpy(_fixed_frames()[0][0].samples.astype(np.float32))[None, None]
    with torch.inference_mode():
        reference = net(x)
    with pytest.raises(ValueError, match="fold_batch_norms"):
        temporal_as_2d(net)
    with pytest.raises(ValueError, match="temporal_as_2d"):
        InferencePlan(net)
    temporal_as_2d(fold_batch_norms(net))
    assert net.temporal_2d
    with torch.inference_mode():
        fast = net(x)
        planned = InferencePlan(net)(x)
    assert fast.shape == reference.shape
    assert torch.allclose(fast, reference, atol=1e-4, rtol=1e-4)
    assert torch.equal(planned, fast)           # the same kernels on the same weights: bit for bit


def test_sweep_frames_script_counts_the_frames_where_the_tip_is_lost() -> None:
    import re
    import subprocess
    import sys

    script = Path(__file__).resolve().parents[1] / "scripts" / "sweep_frames.py"

    def lost(*extra: str) -> tuple[int, int]:
        done = subprocess.run([sys.executable, str(script), "--frames", "24", "--chunk", "10", "--seed", "4", *extra],
                              capture_output=True, text=True, check=True)
        m = re.search(r"lost the tip in (\d+) of (\d+) frames", done.stdout)
        assert m is not None, done.stdout
        return int(m.group(1)), int(m.group(2))

    assert lost("--miss-mm", "1e-9") == (24, 24)         # no estimate is within a nanometre of the truth
    n_lost, n = lost()
    assert n == 24 and n_lost <= 2                       # the detector keeps the tip on nearly every frame


def test_bench_inference_times_every_pass_and_stops_at_its_budget() -> None:
    from hil.bench import bench_inference

    full = bench_inference(("amplitude_aware",), n_frames=12, rounds=2, budget_s=60.0)["amplitude_aware"]
    assert full["frames"] == 24 and len(full["pass_median_ms"]) == 2
    assert min(full["pass_median_ms"]) > 0 and 0 < full["median_ms"] <= full["p95_ms"]
    assert full["network_median_ms"] > 0
    one = bench_inference(("amplitude_aware",), n_frames=12, rounds=5, budget_s=0.0)["amplitude_aware"]
    assert one["frames"] == 12 and len(one["pass_median_ms"]) == 1       # the budget spent after a pass
