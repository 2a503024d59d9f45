"""Fitting the waveform head (`waveforms.WaveformHead`) of a weights file: the last step of `hil train`.

Offline work, apart from the detector: it renders held-out frames with the simulator, runs the
network and the placement on them, and fits the head's MLPs to the labels near each waveform.
The head is stored in the weights file (`waveform_head`), so the checksum covers it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from drivers import probe
from hil.checksums import sha256_file
from hil.tracking.learned.dataset import render_shard, scene_labels
from hil.tracking.learned.detector import LearnedDetector
from hil.tracking.learned.detector_config import CONFIG_KEY, DETECTOR_CONFIG
from hil.tracking.learned.waveforms import (
    CLASSES,
    FEATURES,
    Waveform,
    locate_waveforms,
    waveform_features,
)
from hil.tracking.sound_speed import place_at_speed
from sim_backends.acoustics import ProbeGeometry, Scene

__all__ = ["HEAD_HARD_FRAMES", "fit_head", "hard_pair"]


class _Mlp(nn.Module):
    def __init__(self, n_in: int, hidden: int = 16) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, len(CLASSES)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(x)
        return out


Loss = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def weighted_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return (nn.functional.cross_entropy(logits, target, reduction="none") * weight).sum() / weight.sum()


def bagged_members(xt: torch.Tensor, yt: torch.Tensor, wt: torch.Tensor, loss_of: Loss, n_members: int,
                   hidden: int, steps: int, seed: int) -> tuple[list[dict[str, Any]], list[float]]:
    """The head's members: MLPs fitted by Adam on bootstrap samples of the (normalised) features.

    Returns each member's state (as lists, the layout `WaveformHead` reads) and its loss on all rows.
    """
    rng = np.random.default_rng(seed)
    members: list[dict[str, Any]] = []
    losses: list[float] = []
    n = int(yt.shape[0])
    for k in range(n_members):
        torch.manual_seed(seed + k)
        sample = torch.from_numpy(rng.integers(0, n, n))      # bootstrap
        mlp = _Mlp(int(xt.shape[1]), hidden)
        opt = torch.optim.Adam(mlp.parameters(), lr=1e-2, weight_decay=1e-4)
        for _ in range(steps):
            opt.zero_grad()
            loss = loss_of(mlp(xt[sample]), yt[sample], wt[sample])
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
        with torch.no_grad():
            losses.append(float(loss_of(mlp(xt), yt, wt)))
        members.append({name: v.detach().tolist() for name, v in mlp.state_dict().items()})
    return members, losses


def _targets(frame_labels: list[tuple[int, float, float]], waveforms: list[Waveform], match_m: float) -> list[int]:
    """Per waveform: 0 (source) when a source label lies within `match_m`, else 1 (artifact) when an
    artifact's does, else 2 (nothing).

    A source takes precedence over a nearer artifact: a reflection whose apex falls within a few
    millimetres of its source merges with the source's waveform, and a detection there has found
    the source. That is how the evaluation scores it too (an artifact is chosen as the tip only
    when the tip is not also within `match_mm` of the source).
    """
    out = []
    for w in waveforms:
        near = {cls for cls, x, z in frame_labels
                if math.hypot(w.apex.lateral_m - x, w.apex.axial_m - z) <= match_m}
        out.append(0 if 0 in near else 1 if 1 in near else 2)        # the indices of CLASSES
    return out


HARD = DETECTOR_CONFIG.head_fit   # the hard stratum of the head's data: a bright reflection near its source
HEAD_HARD_FRAMES = 6000    # `hil train`'s and `--head-only`'s default number of them


def hard_pair(labels: list[tuple[int, float, float, float]]) -> bool:
    """Whether a frame's (class, lateral, axial, amplitude) labels hold a bright reflection near its source."""
    sources = [(x, z) for cls, x, z, _ in labels if cls == 0]
    return any(cls == 1 and amp >= HARD.hard_amplitude and any(math.hypot(x - sx, z - sz) <= HARD.hard_within_m
                                                         for sx, sz in sources)
               for cls, x, z, amp in labels)


def fit_head(weights: Path, n_frames: int = 8000, seed: int = 777, match_mm: float = 2.0, hidden: int = 16,
             steps: int = 1500, n_members: int = 5, hard_frames: int = 0) -> dict[str, Any]:
    """Fit the waveform head on `n_frames` held-out frames of the file's variant; store it in the file.

    Frames are rendered with seed `seed` (not a training seed); the network runs with the
    detector's own settings; a waveform's target is the class of the label within `match_mm`
    of its apex, or "nothing". The head (and the `.sha256`) are rewritten in place.

    `hard_frames`: that many more frames from the hard stratum (`hard_pair`: a bright reflection
    within `hard_within_m` of its source), drawn from the same scenes by rejection. About 1 % of
    Table I frames are such, so `n_frames` alone holds a few dozen, and there the head's answer
    depends on the fit. The stratum's frames are weighted so that together they count as much as
    the stratum's share of the `n_frames` (stratified sampling): the head is fitted to the same
    distribution, with ten times the data where it is hardest.
    """
    def in_stratum(scene: Scene) -> bool:
        return hard_pair([(cls, x, z, amp) for cls, x, z, amp, _ in scene_labels(scene)])

    sidecar = weights.with_name(weights.name + ".sha256")
    # checks the file against its .sha256; float32 whatever the CPU: the shipped heads were fitted
    # on float32 evidence, and a refit reproduces them on any machine
    det = LearnedDetector(weights, use_head=False, precision="float32")
    shards = [render_shard(ProbeGeometry(), det.config.variant, seed, 0, n_frames)]
    if hard_frames > 0:
        shards.append(render_shard(ProbeGeometry(), det.config.variant, seed, 1, hard_frames, keep=in_stratum))
    xs: list[npt.NDArray[np.float32]] = []
    ys: list[int] = []
    row_in_stratum: list[bool] = []                         # per waveform: its frame is in the hard stratum
    natural_in_stratum = 0
    for k, shard in enumerate(shards):
        for f in range(shard.n_frames):
            frame = shard.frame(f)
            out, peaks = det.network(frame)
            waves = locate_waveforms(frame, peaks, out, det.config)
            rows = shard.labels_of(f)
            # the waveforms lie where the header's speed puts them: the labels are moved there too
            xe = probe.element_lateral_m(frame.n_channels, frame.element_pitch_m)
            medium = float(shard.sound_speed_m_s[f])
            labels = [(int(shard.label_class[r]),
                       *place_at_speed(float(shard.label_lateral_m[r]), float(shard.label_axial_m[r]), medium,
                                       frame.sound_speed_m_s, xe)) for r in rows]
            hard = hard_pair([(c, x, z, float(shard.label_amplitude[r])) for (c, x, z), r in zip(labels, rows,
                                                                                                 strict=True)])
            natural_in_stratum += int(hard and k == 0)
            xs.append(waveform_features(frame, waves))
            ys.extend(_targets(labels, waves, match_mm * 1e-3))
            row_in_stratum.extend([hard] * len(waves))
    stratum_weight = natural_in_stratum / (natural_in_stratum + hard_frames) if hard_frames > 0 else 1.0
    w = np.where(np.asarray(row_in_stratum, dtype=bool), stratum_weight, 1.0).astype(np.float32)
    x = np.concatenate(xs)
    y = np.asarray(ys, dtype=np.int64)
    if y.size < 20 or np.bincount(y, minlength=3)[0] < 10:
        raise ValueError(f"{weights}: the network found {y.size} waveforms ({int((y == 0).sum())} sources) in "
                         f"{n_frames} held-out frames, too few to fit the waveform head: train it longer")
    mean, std = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
    xt, yt, wt = torch.from_numpy((x - mean) / std), torch.from_numpy(y), torch.from_numpy(w)
    members, losses = bagged_members(xt, yt, wt, weighted_loss, n_members, hidden, steps, seed)
    state = {"features": list(FEATURES), "classes": list(CLASSES), "hidden": hidden,
             "mean": mean.tolist(), "std": std.tolist(), "members": members,
             "frames": n_frames, "hard_frames": hard_frames, "hard_in_frames": natural_in_stratum,
             "seed": seed, "match_mm": match_mm, "waveforms": int(y.size),
             "class_counts": np.bincount(y, minlength=3).tolist(), "log_loss": round(float(np.mean(losses)), 4)}
    payload = torch.load(weights, map_location="cpu", weights_only=True)
    payload.pop("score_calibration", None)   # the isotonic map of earlier files: the head replaces it
    payload["waveform_head"] = state
    payload[CONFIG_KEY] = DETECTOR_CONFIG.saved()    # the settings the head was fitted under
    torch.save(payload, weights)
    digest = sha256_file(weights)
    sidecar.write_text(f"{digest}  {weights.name}\n")
    keys = ("frames", "hard_frames", "hard_in_frames", "seed", "waveforms", "class_counts", "log_loss")
    return {k: state[k] for k in keys} | {"sha256": digest}
