"""The learned detector's second stage: each waveform the network found, placed and classified.

Why a second stage: the network finds waveforms and tells sources from artifacts, but it reads
an apex outside the aperture (most of Table I's lateral range) only roughly, and there it
spreads its heat along the waveform's arrival circle as a row of weak peaks. So:

1. placement: every network peak, strongest first, is handed to the coherent beamformer
   (`coherent.refine_apex`), which finds the apex near it knowing the sound speed; peaks on the
   arc an earlier peak's search already covered are merged into that waveform, not re-searched;
   where two waveforms overlap (a bright reflection a few mm from its source), the brighter one
   is subtracted from the data (`coherent.without_waveform`) and the other looked for beside it:
   at a peak's own place when its patch walked more than `walk_m` (`_own_place`), and
   above the strongest waveform when the network calls it an artifact with no source near it
   (`companion_search`);
2. classification: a small head (`WaveformHead`, five MLPs with one hidden layer of 16) turns, per waveform,
   the network's source and artifact evidence and what the beamformer measured (coherence, the
   absorber strength the waveform implies once the probe's directivity and spreading are divided
   out, relative to the frame's strongest, depth behind it, inside or outside the aperture, and
   how many other focused waveforms the frame holds and how strong the strongest is, and how
   much better it focuses as a delayed reflection than as a source: `coherent.reflection_coherence`;
   whether it was found beside another, and whether its arrival curve runs ahead of or behind a
   neighbour's on every element, as a source's runs ahead of its reflection's: `_lead_m`) into
   P(source), P(artifact), P(nothing). Trained with log loss on held-out rendered frames, those
   are probabilities: a detection's `score` is the probability of its label, which is what the
   validity rule's 0.7 means.

The head is fitted after the network (`head_fit.fit_head`, the last step of `hil train`) and stored
in the weights file (`waveform_head`), so the checksum covers it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from drivers import probe
from drivers.interfaces import ChannelFrame
from hil.tracking.coherent import (
    REFLECTION_SHIFTS_M,
    Apex,
    Band,
    baseband,
    beamform_points,
    fine_apex,
    matched_band,
    refine_apex,
    reflection_coherence,
    without_waveform,
)
from hil.tracking.learned.detector_config import DETECTOR_CONFIG
from hil.tracking.learned.model import ModelConfig, RawDetection, evidence_at, first_arrival_s

__all__ = ["CLASSES", "FEATURES", "Waveform", "WaveformHead", "companion_search", "locate_waveforms",
           "placement_band", "waveform_features"]

CONFIG = DETECTOR_CONFIG           # every tuned setting below; the weights file carries it (`detector_config`)
SEARCH = CONFIG.search
PLACE = CONFIG.placement
SCALE = CONFIG.features
FEATURES = SCALE.names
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
    companion: bool = False               # placed beside another (`_own_place`, `companion_search`), not from a peak


def _covered(w: Waveform, d: RawDetection, frame: ChannelFrame) -> bool:
    """Whether peak `d` would lead back to waveform `w`: near its apex, or on the circle it searched.

    The network spreads the heat of an apex outside the aperture along the waveform's arrival
    circle (centred on the nearest array edge, radius c x first arrival): `refine_apex` searched
    all of that circle for `w`, so a later peak on it would find the same apex.
    """
    if math.hypot(d.lateral_m - w.apex.lateral_m, d.axial_m - w.apex.axial_m) < PLACE.covered_m:
        return True
    half_aperture = frame.n_channels * frame.element_pitch_m / 2
    x0, t0 = w.rough[0], w.first_arrival_s
    if abs(x0) <= half_aperture or abs(d.lateral_m) <= half_aperture or (x0 > 0) != (d.lateral_m > 0):
        return False
    return abs(d.first_arrival_s - t0) * frame.sound_speed_m_s < SEARCH.radial_m


def _element_lateral_m(frame: ChannelFrame) -> npt.NDArray[np.float64]:
    return probe.element_lateral_m(frame.n_channels, frame.element_pitch_m)


def _receive_gain(frame: ChannelFrame, lateral_m: float, axial_m: float) -> float:
    """Sum over elements of directivity x obliquity / distance: what a unit absorber there gives."""
    dx = lateral_m - _element_lateral_m(frame)
    rho = np.maximum(np.hypot(dx, axial_m), 1e-6)
    directivity = np.abs(np.sinc(PLACE.element_width_m * PLACE.centre_frequency_hz / frame.sound_speed_m_s * dx / rho))
    return float(np.sum(directivity * np.maximum(axial_m / rho, 0.0) / rho))


def _implied_strength(frame: ChannelFrame, apex: Apex) -> float:
    """The absorber strength an apex's image peak implies once directivity and spreading are divided out."""
    gain = _receive_gain(frame, apex.lateral_m, apex.axial_m)
    return apex.magnitude / gain if gain > 0 else 0.0


def placement_band(frame: ChannelFrame) -> Band:
    """The matched band the placement beamforms in (the same for `baseband` computed ahead)."""
    return matched_band(frame.n_samples, frame.fs_hz, PLACE.centre_frequency_hz, PLACE.fractional_bandwidth)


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
    half_aperture = frame.n_channels * frame.element_pitch_m / 2
    for d in peaks:
        hit = next((w for w in found if w.apex.coherence >= SEARCH.retry_below_coherence and _covered(w, d, frame)),
                   None)
        if hit is None:
            apex = refine_apex(iq, frame, band, d.lateral_m, d.axial_m, d.first_arrival_s, SEARCH)
            own = _own_place(iq, frame, band, d, apex, half_aperture)
            if own is not None:
                # the peak's evidence stays at its own place; the apex its patch walked to is kept beside it
                if _nearest(found, apex) is None:
                    found.append(_beside(apex, frame, cfg))
                apex = own
            hit = _nearest(found, apex)
            if hit is None:
                found.append(Waveform(apex, (d.lateral_m, d.axial_m), d.first_arrival_s, list(d.evidence), 1))
                continue
            if apex.coherence > hit.apex.coherence:      # the same waveform, better focused from here
                hit.apex, hit.rough, hit.first_arrival_s = apex, (d.lateral_m, d.axial_m), d.first_arrival_s
        hit.evidence = [max(a, b) for a, b in zip(hit.evidence, d.evidence, strict=True)]
        hit.peaks += 1
    for w in found:
        _measure(w, iq, frame, band, out, cfg)
    lone = _lone_artifact(found)
    if lone is not None:
        hidden = companion_search(iq, frame, band, lone)
        if hidden is not None and _nearest(found, hidden) is None:
            found.append(_beside(hidden, frame, cfg))
            _measure(found[-1], iq, frame, band, out, cfg)
    return found


def _beside(apex: Apex, frame: ChannelFrame, cfg: ModelConfig) -> Waveform:
    """A waveform found beside another rather than from its own network peak (evidence: `_measure`'s)."""
    t = float(first_arrival_s(apex.lateral_m, apex.axial_m, frame.sound_speed_m_s, cfg))
    return Waveform(apex, (apex.lateral_m, apex.axial_m), t, [0.0, 0.0], 0, companion=True)


def _nearest(found: list[Waveform], apex: Apex, within_m: float = PLACE.same_waveform_m) -> Waveform | None:
    """The waveform already found within `within_m` of `apex`: the same waveform."""
    return next((w for w in found if math.hypot(apex.lateral_m - w.apex.lateral_m,
                                                apex.axial_m - w.apex.axial_m) < within_m), None)


def _own_place(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, d: RawDetection, apex: Apex,
               half_aperture_m: float) -> Apex | None:
    """A second waveform at a peak's own place, when its patch walked to a brighter neighbour.

    Why: two waveforms a few millimetres apart under the array (a bright reflection beside its
    source) share their patches, and `refine_apex` follows whichever focuses better; the network
    saw the other one too, and its evidence would land on the wrong waveform. With the walked-to
    waveform subtracted (`coherent.without_waveform`), a patch at the peak's place finds the other
    one when it is there (focused to `PLACE.own_focused`, and at least `PLACE.companion_relative` as bright).
    Farther than `PLACE.own_edge_m` beyond the array's edge the network's lateral reading is rough and a
    walk is what `refine_apex` is for: no second look there.
    """
    walked = math.hypot(apex.lateral_m - d.lateral_m, apex.axial_m - d.axial_m)
    if abs(d.lateral_m) > half_aperture_m + PLACE.own_edge_m or walked <= PLACE.walk_m:
        return None
    q = without_waveform(iq, frame, band, apex.lateral_m, apex.axial_m)
    own = fine_apex(q, frame, band, d.lateral_m, d.axial_m, SEARCH)
    if (own.coherence < PLACE.own_focused or own.magnitude < PLACE.companion_relative * apex.magnitude
            or math.hypot(own.lateral_m - apex.lateral_m, own.axial_m - apex.axial_m) <= PLACE.walk_m):
        return None
    return own


def _measure(w: Waveform, iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, out: torch.Tensor,
             cfg: ModelConfig) -> None:
    """What the head reads besides the network's peaks: implied strength, reflection fit, heat at the apex."""
    w.strength = _implied_strength(frame, w.apex)
    coh = reflection_coherence(iq, frame, band, w.apex.lateral_m, w.apex.axial_m)
    best = int(np.argmax(coh))
    w.reflection = (float(coh[best] - coh[0]), REFLECTION_SHIFTS_M[best])
    w.apex_evidence = evidence_at(out, w.apex.lateral_m, w.apex.axial_m, frame.sound_speed_m_s, cfg)
    if w.peaks == 0:            # found beside another: the network's evidence is its heat at the apex
        w.evidence = [max(a, b) for a, b in zip(w.evidence, w.apex_evidence, strict=True)]


def _lone_artifact(waveforms: list[Waveform], reach_m: float = PLACE.lone_reach_m) -> Waveform | None:
    """The strongest focused waveform, when the network calls it an artifact and no focused waveform
    it calls a source lies within `reach_m`: a reflection whose source the network did not find."""
    focused = [w for w in waveforms if w.apex.coherence >= FOCUSED]
    if not focused:
        return None
    top = max(focused, key=lambda w: w.strength)
    if top.evidence[0] >= top.evidence[1]:
        return None
    if any(w.evidence[0] >= w.evidence[1] and math.hypot(w.apex.lateral_m - top.apex.lateral_m,
                                                         w.apex.axial_m - top.apex.axial_m) <= reach_m
           for w in focused):
        return None
    return top


def companion_search(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, w: Waveform) -> Apex | None:
    """The best focused apex near waveform `w` once `w` itself is taken out of the data, or None.

    Why: where a bright reflection's arrival curve runs a millimetre or two behind its source's,
    the network sees one waveform (the reflection) and every patch near both re-centres on the
    brighter ridge. A reflection's apex lies d (1 + sin a) deeper than its source for a reflector
    at distance d and angle a from it: never shallower, so the box reaches up, not down. With `w`
    subtracted (`coherent.without_waveform`, along its best reflection model), a coherent grid
    over the box finds the source, and a fine patch places it. What the subtraction leaves of `w`
    itself focuses too, but faintly: a companion must be `COMPANION_RELATIVE` as bright as `w`
    in the image and `COMPANION_STRENGTH` as strong once spreading and directivity are divided out
    (the image gate measured on 200 sweep scenes with a bright reflection: rendered without their source, 2
    residues passed that; rendered whole, 59 of the 85 sources within 8 mm of it were found).
    """
    q = without_waveform(iq, frame, band, w.apex.lateral_m, w.apex.axial_m, w.reflection[1])
    xs = w.apex.lateral_m + np.arange(-PLACE.companion_lateral_m, PLACE.companion_lateral_m + 1e-9,
                                      PLACE.companion_step_m)
    zs = w.apex.axial_m + np.arange(PLACE.companion_axial_m[0], PLACE.companion_axial_m[1] + 1e-9,
                                    PLACE.companion_step_m)
    zs = zs[zs > PLACE.companion_min_axial_m]
    if zs.size == 0:
        return None
    lat, ax = np.meshgrid(xs, zs)
    image = beamform_points(q, frame, band, lat, ax, element_step=PLACE.companion_element_step)
    k = int(np.argmax(image))
    apex = fine_apex(q, frame, band, float(lat.flat[k]), float(ax.flat[k]), SEARCH)
    if apex.coherence < FOCUSED or apex.magnitude < PLACE.companion_relative * w.apex.magnitude:
        return None
    return apex if _implied_strength(frame, apex) >= PLACE.companion_strength * w.strength else None


def _lead_m(a: Waveform, b: Waveform, element_lateral_m: npt.NDArray[np.float64]) -> float:
    """How far (path, m) `a`'s arrival curve runs ahead of `b`'s on the element where it leads least.

    Each curve is the waveform's best fit (`Waveform.reflection`: a source, or a reflection with
    its delay). A reflection's path (source -> reflector -> element) is never shorter than its
    source's own (the triangle inequality): a source leads its reflection on every element, and
    the lead is >= 0; two unrelated waveforms cross, and neither leads.
    """
    return float(np.min(_arrival_path_m(b, element_lateral_m) - _arrival_path_m(a, element_lateral_m)))


def _leads(a: Waveform, b: Waveform, element_lateral_m: npt.NDArray[np.float64]) -> float:
    """1 when `a` leads `b` on every element (as a source leads its reflection), 0 when it falls
    `PLACE.lead_slack_m` behind somewhere, linear between. The margin itself says little: where an
    element lies on the line from the reflector through the source the lead is 0 however far
    apart they are, so the sign is the feature."""
    return min(max(_lead_m(a, b, element_lateral_m) / PLACE.lead_slack_m + 1.0, 0.0), 1.0)


def _arrival_path_m(w: Waveform, element_lateral_m: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    shift = w.reflection[1]
    path: npt.NDArray[np.float64] = np.hypot(w.apex.lateral_m - element_lateral_m,
                                             max(w.apex.axial_m - shift, 1e-4)) + shift
    return path


def _edge_position(apex: Apex, half_aperture_m: float) -> tuple[float, float]:
    """Where the apex lies against the array's nearer edge: (how far beyond it over the depth, 0 under
    the array; the signed distance from it in 10 mm, negative under the array).

    How well an apex is placed depends on how much of its arrival curve the array records: the
    curvature of a waveform whose apex lies 3 mm beyond the edge at 40 mm depth is seen nearly
    whole, that of one 50 mm beyond is not. The head had only inside/outside, and so gave the
    first kind the doubt the second earns (P(nothing) up to 0.98 for a tip placed within 0.05 mm).
    """
    beyond_m = abs(apex.lateral_m) - half_aperture_m
    lo, hi = SCALE.edge_range
    return (min(max(beyond_m / max(apex.axial_m, 1e-3), 0.0), SCALE.edge_angle_max),
            min(max(beyond_m / SCALE.edge_scale_m, lo), hi))


def waveform_features(frame: ChannelFrame, waveforms: list[Waveform]) -> npt.NDArray[np.float32]:
    """(waveforms, len(FEATURES)) in the order of `FEATURES`."""
    if not waveforms:
        return np.zeros((0, len(FEATURES)), dtype=np.float32)
    strongest = max(waveforms, key=lambda w: w.strength)
    top = max(strongest.strength, 1e-12)
    half_aperture = frame.n_channels * frame.element_pitch_m / 2
    xe = _element_lateral_m(frame)
    rows = []
    for w in waveforms:
        rel = w.strength / top
        others = [o.strength / top for o in waveforms if o is not w and o.apex.coherence >= FOCUSED]
        near = [o for o in waveforms if o is not w and o.apex.coherence >= FOCUSED
                and math.hypot(o.apex.lateral_m - w.apex.lateral_m,
                               o.apex.axial_m - w.apex.axial_m) <= PLACE.lead_reach_m
                and PLACE.lead_strength_ratio * w.strength <= o.strength <= w.strength / PLACE.lead_strength_ratio]
        ahead = max((_leads(w, o, xe) for o in near), default=0.0)
        behind = max((_leads(o, w, xe) for o in near), default=0.0)
        rows.append([
            w.evidence[0], w.evidence[1], w.apex.coherence, rel, math.log(max(rel, SCALE.log_strength_floor)),
            float(np.clip((w.apex.axial_m - strongest.apex.axial_m) / SCALE.depth_scale_m, -SCALE.depth_clip,
                          SCALE.depth_clip)),
            float(abs(w.apex.lateral_m) > half_aperture), w.apex.axial_m / SCALE.axial_scale_m,
            min(w.peaks, SCALE.peaks_cap) / SCALE.peaks_cap, min(len(others), SCALE.others_cap) / SCALE.others_cap,
            max(others, default=0.0), w.reflection[0], w.reflection[1] / SCALE.reflection_shift_scale_m,
            *w.apex_evidence, float(w.companion), ahead, behind,
            *_edge_position(w.apex, half_aperture),
        ])
    return np.asarray(rows, dtype=np.float32)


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
