"""The learned detector's second stage: each waveform the network found, placed and classified.

Why a second stage: the network finds waveforms and tells sources from artifacts, but it reads
an apex outside the aperture (most of Table I's lateral range) only roughly, and there it
spreads its heat along the waveform's arrival circle as a row of weak peaks. So:

1. placement: every network peak, strongest first, is handed to the coherent beamformer
   (`coherent.refine_apex`), which finds the apex near it knowing the sound speed; peaks on the
   arc an earlier peak's search already covered are merged into that waveform, not re-searched;
2. classification: a small head (`WaveformHead`, five MLPs with one hidden layer of 16) turns, per waveform,
   the network's source and artifact evidence and what the beamformer measured (coherence, the
   absorber strength the waveform implies once the probe's directivity and spreading are divided
   out, relative to the frame's strongest, depth behind it, inside or outside the aperture, and
   how many other focused waveforms the frame holds and how strong the strongest is, and how
   much better it focuses as a delayed reflection than as a source: `coherent.reflection_coherence`) into
   P(source), P(artifact), P(nothing). Trained with log loss on held-out rendered frames, those
   are probabilities: a detection's `score` is the probability of its label, which is what the
   validity rule's 0.7 means.

The head is fitted after the network (`fit_head`, the last step of `hil train`) and stored in
the weights file (`waveform_head`), so the checksum covers it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from drivers.interfaces import ChannelFrame
from hil.tracking.amplitude import DEFAULT_CENTRE_FREQUENCY_HZ
from hil.tracking.coherent import (
    MATCHED_FRACTIONAL_BANDWIDTH,
    REFLECTION_SHIFTS_M,
    Apex,
    ApexSearch,
    Band,
    baseband,
    matched_band,
    refine_apex,
    reflection_coherence,
)
from hil.tracking.learned.model import ModelConfig, RawDetection, evidence_at

__all__ = ["FEATURES", "Waveform", "WaveformHead", "fit_head", "locate_waveforms", "placement_band",
           "waveform_features"]

ELEMENT_WIDTH_M = 0.25e-3         # P4-2v: the directivity the implied strength divides out
SEARCH = ApexSearch()
FEATURES = ("source_evidence", "artifact_evidence", "coherence", "relative_strength", "log_relative_strength",
            "depth_behind_strongest", "outside_aperture", "axial", "peaks_merged", "other_waveforms",
            "strongest_other", "reflection_gain", "reflection_shift", "apex_source_evidence",
            "apex_artifact_evidence")
FOCUSED = SEARCH.focused  # coherence above which a waveform counts as one
CLASSES = ("source", "artifact", "nothing")


@dataclass
class Waveform:
    """One waveform: its apex and the network evidence of the peaks merged into it."""

    apex: Apex
    rough: tuple[float, float]            # the first network peak's (lateral, axial)
    first_arrival_s: float                # ... and its anchor time
    evidence: list[float]                 # [source, artifact], the largest over merged peaks
    peaks: int
    strength: float = 0.0                 # implied absorber strength (arbitrary units)
    reflection: tuple[float, float] = (0.0, 0.0)   # (coherence gain, delay in m) of the best reflection fit
    apex_evidence: tuple[float, float] = (0.0, 0.0)  # the network's (source, artifact) heat at the apex


def _covered(w: Waveform, d: RawDetection, frame: ChannelFrame) -> bool:
    """Whether peak `d` would lead back to waveform `w`: near its apex, or on the circle it searched.

    The network spreads the heat of an apex outside the aperture along the waveform's arrival
    circle (centred on the nearest array edge, radius c x first arrival): `refine_apex` searched
    all of that circle for `w`, so a later peak on it would find the same apex.
    """
    if math.hypot(d.lateral_m - w.apex.lateral_m, d.axial_m - w.apex.axial_m) < 1.5e-3:
        return True
    half_aperture = frame.n_channels * frame.element_pitch_m / 2
    x0, t0 = w.rough[0], w.first_arrival_s
    if abs(x0) <= half_aperture or abs(d.lateral_m) <= half_aperture or (x0 > 0) != (d.lateral_m > 0):
        return False
    return abs(d.first_arrival_s - t0) * frame.sound_speed_m_s < SEARCH.radial_m


def _receive_gain(frame: ChannelFrame, lateral_m: float, axial_m: float) -> float:
    """Sum over elements of directivity x obliquity / distance: what a unit absorber there gives."""
    n = frame.n_channels
    xe = (np.arange(n) - (n - 1) / 2) * frame.element_pitch_m
    dx = lateral_m - xe
    rho = np.maximum(np.hypot(dx, axial_m), 1e-6)
    directivity = np.abs(np.sinc(ELEMENT_WIDTH_M * DEFAULT_CENTRE_FREQUENCY_HZ / frame.sound_speed_m_s * dx / rho))
    return float(np.sum(directivity * np.maximum(axial_m / rho, 0.0) / rho))


def placement_band(frame: ChannelFrame) -> Band:
    """The matched band the placement beamforms in (the same for `baseband` computed ahead)."""
    return matched_band(frame.n_samples, frame.fs_hz, DEFAULT_CENTRE_FREQUENCY_HZ, MATCHED_FRACTIONAL_BANDWIDTH)


def locate_waveforms(frame: ChannelFrame, peaks: list[RawDetection], out: torch.Tensor,
                     cfg: ModelConfig, iq: npt.NDArray[np.complex64] | None = None) -> list[Waveform]:
    """Network peaks (strongest first) -> waveforms placed by the beamformer, merged.

    `out` is the network output the peaks came from (`cfg` its config): each waveform also gets
    the network's heat at its final apex, which may not be where the peak that led there was.
    `iq`: the frame's `baseband(frame, placement_band(frame))` when the caller computed it already
    (the detector does so on a second thread while the network runs).
    """
    if not peaks:
        return []
    band = placement_band(frame)
    if iq is None:
        iq = baseband(frame, band)
    found: list[Waveform] = []
    for d in peaks:
        hit = next((w for w in found if w.apex.coherence >= SEARCH.retry_below_coherence and _covered(w, d, frame)),
                   None)
        if hit is None:
            apex = refine_apex(iq, frame, band, d.lateral_m, d.axial_m, d.first_arrival_s, SEARCH)
            hit = next((w for w in found if math.hypot(apex.lateral_m - w.apex.lateral_m,
                                                       apex.axial_m - w.apex.axial_m) < 2e-3), None)
            if hit is None:
                found.append(Waveform(apex, (d.lateral_m, d.axial_m), d.first_arrival_s, list(d.evidence), 1))
                continue
            if apex.coherence > hit.apex.coherence:      # the same waveform, better focused from here
                hit.apex, hit.rough, hit.first_arrival_s = apex, (d.lateral_m, d.axial_m), d.first_arrival_s
        hit.evidence = [max(a, b) for a, b in zip(hit.evidence, d.evidence, strict=True)]
        hit.peaks += 1
    for w in found:
        gain = _receive_gain(frame, w.apex.lateral_m, w.apex.axial_m)
        w.strength = w.apex.magnitude / gain if gain > 0 else 0.0
        coh = reflection_coherence(iq, frame, band, w.apex.lateral_m, w.apex.axial_m)
        best = int(np.argmax(coh))
        w.reflection = (float(coh[best] - coh[0]), REFLECTION_SHIFTS_M[best])
        w.apex_evidence = evidence_at(out, w.apex.lateral_m, w.apex.axial_m, frame.sound_speed_m_s, cfg)
    return found


def waveform_features(frame: ChannelFrame, waveforms: list[Waveform]) -> npt.NDArray[np.float32]:
    """(waveforms, len(FEATURES)) in the order of `FEATURES`."""
    if not waveforms:
        return np.zeros((0, len(FEATURES)), dtype=np.float32)
    strongest = max(waveforms, key=lambda w: w.strength)
    top = max(strongest.strength, 1e-12)
    half_aperture = frame.n_channels * frame.element_pitch_m / 2
    rows = []
    for w in waveforms:
        rel = w.strength / top
        others = [o.strength / top for o in waveforms if o is not w and o.apex.coherence >= FOCUSED]
        rows.append([
            w.evidence[0], w.evidence[1], w.apex.coherence, rel, math.log(max(rel, 1e-3)),
            float(np.clip((w.apex.axial_m - strongest.apex.axial_m) / 10e-3, -2.0, 2.0)),
            float(abs(w.apex.lateral_m) > half_aperture), w.apex.axial_m / 0.1, min(w.peaks, 6) / 6,
            min(len(others), 3) / 3, max(others, default=0.0), w.reflection[0], w.reflection[1] / 15e-3,
            *w.apex_evidence,
        ])
    return np.asarray(rows, dtype=np.float32)


class _Mlp(nn.Module):
    def __init__(self, n_in: int, hidden: int = 16) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, len(CLASSES)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.net(x)
        return out


class WaveformHead:
    """Features -> (P(source), P(artifact), P(nothing)): the mean of a few small MLPs (a bagged ensemble).

    Why an ensemble: the regions of feature space a sweep lives in (a tip just beyond the array
    edge) are thinly populated in Table I data, and there one MLP's answer depends on its seed;
    the mean of several, each fitted to a bootstrap sample, does not swing from fit to fit.
    """

    def __init__(self, state: dict[str, Any]) -> None:
        if list(state.get("features", [])) != list(FEATURES):
            raise ValueError(f"waveform head features {state.get('features')} are not {list(FEATURES)}")
        self.state = state
        self.mean = np.asarray(state["mean"], dtype=np.float32)
        self.std = np.asarray(state["std"], dtype=np.float32)
        # evaluated in numpy: for a handful of rows torch's per-op overhead is most of the time
        self.members: list[tuple[npt.NDArray[np.float32], ...]] = [
            tuple(np.asarray(w[k], dtype=np.float32)
                  for k in ("net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias"))
            for w in state["members"]]

    def probabilities(self, features: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        if features.shape[0] == 0:
            return np.zeros((0, len(CLASSES)), dtype=np.float32)
        x = (features - self.mean) / self.std
        total = np.zeros((x.shape[0], len(CLASSES)), dtype=np.float64)
        for w1, b1, w2, b2 in self.members:
            logits = np.tanh(x @ w1.T + b1) @ w2.T + b2
            logits -= logits.max(axis=1, keepdims=True)
            e = np.exp(logits.astype(np.float64))
            total += e / e.sum(axis=1, keepdims=True)
        out: npt.NDArray[np.float32] = (total / len(self.members)).astype(np.float32)
        return out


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


def fit_head(weights: Path, n_frames: int = 8000, seed: int = 777, match_mm: float = 2.0, hidden: int = 16,
             steps: int = 1500, n_members: int = 5) -> dict[str, Any]:
    """Fit the waveform head on `n_frames` held-out frames of the file's variant; store it in the file.

    Frames are rendered with seed `seed` (not a training seed); the network runs with the
    detector's own settings; a waveform's target is the class of the label within `match_mm`
    of its apex, or "nothing". The head (and the `.sha256`) are rewritten in place.
    """
    from hil.tracking.learned.dataset import render_shard
    from hil.tracking.learned.detector import LearnedDetector
    from hil.tracking.learned.train import sha256_of
    from sim_backends.acoustics import ProbeGeometry

    sidecar = weights.with_name(weights.name + ".sha256")
    det = LearnedDetector(weights, use_head=False)          # checks the file against its .sha256
    shard = render_shard(ProbeGeometry(), det.config.variant, seed, 0, n_frames)
    xs: list[npt.NDArray[np.float32]] = []
    ys: list[int] = []
    for f in range(shard.n_frames):
        frame = ChannelFrame(shard.channel_data[f], shard.fs_hz, float(shard.sound_speed_m_s[f]),
                             shard.element_pitch_m, float(shard.t0_s[f]), f, f, 0)
        out, peaks = det.network(frame)
        waves = locate_waveforms(frame, peaks, out, det.config)
        labels = [(int(shard.label_class[r]), float(shard.label_lateral_m[r]), float(shard.label_axial_m[r]))
                  for r in shard.labels_of(f)]
        xs.append(waveform_features(frame, waves))
        ys.extend(_targets(labels, waves, match_mm * 1e-3))
    x = np.concatenate(xs)
    y = np.asarray(ys, dtype=np.int64)
    if y.size < 20 or np.bincount(y, minlength=3)[0] < 10:
        raise ValueError(f"{weights}: the network found {y.size} waveforms ({int((y == 0).sum())} sources) in "
                         f"{n_frames} held-out frames, too few to fit the waveform head: train it longer")
    mean, std = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
    xt, yt = torch.from_numpy((x - mean) / std), torch.from_numpy(y)
    rng = np.random.default_rng(seed)
    members, losses = [], []
    for k in range(n_members):
        torch.manual_seed(seed + k)
        sample = torch.from_numpy(rng.integers(0, y.size, y.size))      # bootstrap
        mlp = _Mlp(x.shape[1], hidden)
        opt = torch.optim.Adam(mlp.parameters(), lr=1e-2, weight_decay=1e-4)
        for _ in range(steps):
            opt.zero_grad()
            loss = nn.functional.cross_entropy(mlp(xt[sample]), yt[sample])
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
        with torch.no_grad():
            losses.append(float(nn.functional.cross_entropy(mlp(xt), yt)))
        members.append({name: v.detach().tolist() for name, v in mlp.state_dict().items()})
    state = {"features": list(FEATURES), "classes": list(CLASSES), "hidden": hidden,
             "mean": mean.tolist(), "std": std.tolist(), "members": members,
             "frames": n_frames, "seed": seed, "match_mm": match_mm, "waveforms": int(y.size),
             "class_counts": np.bincount(y, minlength=3).tolist(), "log_loss": round(float(np.mean(losses)), 4)}
    payload = torch.load(weights, map_location="cpu", weights_only=True)
    payload.pop("score_calibration", None)   # the isotonic map of earlier files: the head replaces it
    payload["waveform_head"] = state
    torch.save(payload, weights)
    digest = sha256_of(weights)
    sidecar.write_text(f"{digest}  {weights.name}\n")
    return {k: state[k] for k in ("frames", "seed", "waveforms", "class_counts", "log_loss")} | {"sha256": digest}
