"""The waveform head refitted for a recorded world: Table I frames and the rig's own labelled frames.

Why: the head (`waveforms.WaveformHead`) turns what the network and the beamformer measured of a
waveform into P(source), P(artifact), P(nothing); on a bench it was not fitted for (another tip,
a holder, a wall, a noise floor) the tip's features fall where the Table I head gives it a low
P(source), and the validity rule rejects the frame. Refitting it on the bench's own frames,
labelled as `recorded.py` labels them, moves it there; the Table I frames beside them keep what it
knew.

The recorded frames label only the tip. A waveform within `recorded_match_mm` of the tip's label
(placed at the header's speed, as the waveforms are) is a source; any other waveform of such a
frame is "not the source" (a partial label: the loss is -log(P(artifact) + P(nothing))), because
nothing says whether it is a reflection or a weak absorber such as the holder. Simulated frames
are labelled as `waveforms.fit_head` labels them (their hard stratum weighted to its share).

Frames of a rig's simulated world (`hil dataset --rig`) are labelled in full: a waveform within
`recorded_match_mm` of the tip's label is the source (the bench's tip is lit along its last
millimetres, so its apex may lie that far from the geometric tip), else one within `match_mm` of
an artifact's label (the holder, a mirror image, a reflection) is an artifact, else nothing.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from drivers import probe
from drivers.interfaces import ChannelFrame
from hil.tracking.learned.dataset import Shard, iter_shards, load_manifest
from hil.tracking.learned.detector_config import CONFIG_KEY, DETECTOR_CONFIG
from hil.tracking.learned.head_fit import bagged_members, hard_pair
from hil.tracking.learned.waveforms import CLASSES, FEATURES, locate_waveforms, waveform_features

__all__ = ["NOT_SOURCE", "fit_head_with_recordings"]

NOT_SOURCE = 3          # a partial target: artifact or nothing, unknown which


def _labels_at_header_speed(shard: Shard, f: int, frame: ChannelFrame) -> list[tuple[int, float, float]]:
    """(class, lateral, axial) of frame f's labels, moved to where the header's speed places them."""
    from hil.tracking.sound_speed import place_at_speed

    xe = probe.element_lateral_m(frame.n_channels, frame.element_pitch_m)
    medium = float(shard.sound_speed_m_s[f])
    return [(int(shard.label_class[r]),
             *place_at_speed(float(shard.label_lateral_m[r]), float(shard.label_axial_m[r]), medium,
                             frame.sound_speed_m_s, xe)) for r in shard.labels_of(f)]


def _near(w: Any, labels: list[tuple[int, float, float]], cls: int, within_m: float) -> bool:
    return any(c == cls and math.hypot(w.apex.lateral_m - x, w.apex.axial_m - z) <= within_m for c, x, z in labels)


def _loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Cross-entropy on full labels; -log(P(artifact) + P(nothing)) on `NOT_SOURCE` ones; weighted mean."""
    log_p = torch.log_softmax(logits, dim=1)
    full = target < len(CLASSES)
    nll = torch.empty_like(weight)
    nll[full] = -log_p[full].gather(1, target[full, None])[:, 0]
    nll[~full] = -torch.logsumexp(log_p[~full][:, 1:], dim=1)
    return (nll * weight).sum() / weight.sum()


def fit_head_with_recordings(weights: Path, recorded: list[Path], n_frames: int = 8000, hard_frames: int = 0,
                             seed: int = 777, match_mm: float = 2.0, recorded_match_mm: float = 3.0,
                             hidden: int = 16, steps: int = 1500, n_members: int = 5,
                             recorded_weight: float = 1.0, rig_data: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Fit the head on `n_frames` (+ `hard_frames`) Table I frames, every frame of the `recorded`
    datasets and of the rig-world datasets `rig_data`; store it in `weights` and rewrite its
    `.sha256`. `recorded_weight`: each recorded or rig-world waveform's weight against a Table I one's."""
    from hil.checksums import sha256_file
    from hil.tracking.learned.dataset import render_shard, scene_labels
    from hil.tracking.learned.detector import LearnedDetector
    from hil.tracking.learned.rig_dataset import is_rig_world
    from sim_backends.acoustics import ProbeGeometry, Scene

    for folder in recorded:
        load_manifest(folder)            # a missing or wrong dataset fails before minutes of work
    for folder in rig_data:
        if not is_rig_world(load_manifest(folder)):
            raise ValueError(f"{folder}: not a rig-world dataset (write one with `hil dataset --rig`)")

    def in_stratum(scene: Scene) -> bool:
        return hard_pair([(cls, x, z, amp) for cls, x, z, amp, _ in scene_labels(scene)])

    det = LearnedDetector(weights, use_head=False, precision="float32")
    simulated = [render_shard(ProbeGeometry(), det.config.variant, seed, 0, n_frames)] if n_frames > 0 else []
    if hard_frames > 0:
        simulated.append(render_shard(ProbeGeometry(), det.config.variant, seed, 1, hard_frames, keep=in_stratum))
    xs: list[npt.NDArray[np.float32]] = []
    ys: list[int] = []
    kinds: list[str] = []                 # per waveform: "natural", "hard" (stratum) or "recorded"
    natural_in_stratum = 0
    for k, shard in enumerate(simulated):
        for f in range(shard.n_frames):
            frame = shard.frame(f)
            out, peaks = det.network(frame)
            waves = locate_waveforms(frame, peaks, out, det.config)
            labels = _labels_at_header_speed(shard, f, frame)
            rows = shard.labels_of(f)
            hard = hard_pair([(c, x, z, float(shard.label_amplitude[r]))
                              for (c, x, z), r in zip(labels, rows, strict=True)])
            natural_in_stratum += int(hard and k == 0)
            xs.append(waveform_features(frame, waves))
            ys.extend(0 if _near(w, labels, 0, match_mm * 1e-3) else 1 if _near(w, labels, 1, match_mm * 1e-3)
                      else 2 for w in waves)
            kinds.extend(["hard" if hard else "natural"] * len(waves))
    def add_labelled(folders: list[Path] | tuple[Path, ...],
                     target: Callable[[Any, list[tuple[int, float, float]]], int]) -> tuple[int, int]:
        """Every frame of `folders`, each waveform labelled `target(waveform, labels)`: (frames, with the tip)."""
        n = found = 0
        for folder in folders:
            for shard in iter_shards(folder):
                for f in range(shard.n_frames):
                    frame = shard.frame(f)
                    out, peaks = det.network(frame)
                    waves = locate_waveforms(frame, peaks, out, det.config)
                    labels = _labels_at_header_speed(shard, f, frame)
                    targets = [target(w, labels) for w in waves]
                    found += int(0 in targets)
                    n += 1
                    xs.append(waveform_features(frame, waves))
                    ys.extend(targets)
                    kinds.extend(["recorded"] * len(waves))
        return n, found

    # recorded frames label only the tip; rig-world frames label every absorber
    n_recorded, recorded_found = add_labelled(
        recorded, lambda w, labels: 0 if _near(w, labels, 0, recorded_match_mm * 1e-3) else NOT_SOURCE)
    n_rig, rig_found = add_labelled(
        rig_data, lambda w, labels: (0 if _near(w, labels, 0, recorded_match_mm * 1e-3)
                                     else 1 if _near(w, labels, 1, match_mm * 1e-3) else 2))
    stratum_weight = natural_in_stratum / (natural_in_stratum + hard_frames) if hard_frames > 0 else 1.0
    weight_of = {"natural": 1.0, "hard": stratum_weight, "recorded": recorded_weight}
    ws = [weight_of[kind] for kind in kinds]
    x = np.concatenate(xs) if xs else np.zeros((0, len(FEATURES)), dtype=np.float32)
    y = np.asarray(ys, dtype=np.int64)
    if y.size < 20 or int((y == 0).sum()) < 10:
        raise ValueError(f"{weights}: the network found {y.size} waveforms ({int((y == 0).sum())} sources), too few "
                         "to fit the waveform head")
    mean, std = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
    xt, yt = torch.from_numpy((x - mean) / std), torch.from_numpy(y)
    wt = torch.tensor(ws, dtype=torch.float32)
    members, losses = bagged_members(xt, yt, wt, _loss, n_members, hidden, steps, seed)
    counts = np.bincount(y, minlength=4).tolist()
    state = {"features": list(FEATURES), "classes": list(CLASSES), "hidden": hidden,
             "mean": mean.tolist(), "std": std.tolist(), "members": members,
             "frames": n_frames, "hard_frames": hard_frames, "hard_in_frames": natural_in_stratum,
             "seed": seed, "match_mm": match_mm, "waveforms": int(y.size),
             "class_counts": counts[:3], "log_loss": round(float(np.mean(losses)), 4),
             "recorded_datasets": [p.name for p in recorded],
             "recorded_frames": n_recorded, "recorded_frames_with_tip_found": recorded_found,
             "recorded_not_source_waveforms": counts[3], "recorded_match_mm": recorded_match_mm,
             "recorded_weight": recorded_weight, "rig_datasets": [p.name for p in rig_data],
             "rig_frames": n_rig, "rig_frames_with_tip_found": rig_found}
    payload = torch.load(weights, map_location="cpu", weights_only=True)
    payload.pop("score_calibration", None)
    payload["waveform_head"] = state
    payload[CONFIG_KEY] = DETECTOR_CONFIG.saved()    # the settings the head was fitted under
    torch.save(payload, weights)
    digest = sha256_file(weights)
    weights.with_name(weights.name + ".sha256").write_text(f"{digest}  {weights.name}\n")
    keys = ("frames", "hard_frames", "waveforms", "class_counts", "log_loss", "recorded_frames",
            "recorded_frames_with_tip_found", "recorded_not_source_waveforms", "rig_frames",
            "rig_frames_with_tip_found")
    return {k: state[k] for k in keys} | {"sha256": digest}
