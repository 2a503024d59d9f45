"""Coherent delay-and-sum at a handful of points: the fine stage of every detector.

Why it is shared: the delay-and-sum baseline uses it to re-image a few millimetres around each
coarse peak, and the learned detector uses it to place the apex of each waveform the network
found. A network reads an apex inside the aperture well, but one outside it only from the tilt
of the visible part of its arrival curve, where a degree of angle is a millimetre of position at
60 mm; the beamformer, told the sound speed, measures that tilt across all 64 elements at once.

Everything is on baseband IQ: the band-passed analytic signal demodulated by a carrier bin
(`baseband`), so a fractional delay is a linear interpolation of a slowly varying signal; the
carrier phase of the exact delay is restored per element from a lookup table before summing.
Coherence, |sum z_i| / sum |z_i| at the image maximum, is near 1 for a waveform that follows a
point's arrival curve and about 0.25-0.4 for noise, sidelobes and grating lobes.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import scipy.fft

from drivers import probe
from drivers.interfaces import ChannelFrame
from hil.tracking.amplitude import DEFAULT_CENTRE_FREQUENCY_HZ
from hil.tracking.delay_kernel import PHASE_TABLE, check_baseband, delayed_baseband

__all__ = [
    "MATCHED_FRACTIONAL_BANDWIDTH",
    "Apex",
    "ApexSearch",
    "Band",
    "CoherentPatch",
    "arc_search",
    "baseband",
    "beamform_points",
    "centroid",
    "element_lateral_m",
    "fine_apex",
    "lateral_half_window_m",
    "matched_band",
    "patch",
    "refine_apex",
    "reflection_coherence",
    "turns_per_sample",
    "without_waveform",
]

MATCHED_FRACTIONAL_BANDWIDTH = probe.P4_2V.fractional_bandwidth   # -6 dB, of the matched band-pass before demodulation


@dataclass(frozen=True)
class Band:
    """The matched band-pass over the rfft bins (times 2: analytic signal) and the carrier bin."""

    weights: npt.NDArray[np.complex64]
    carrier_bin: int
    n_samples: int


@functools.lru_cache(maxsize=16)
def matched_band(n_samples: int, fs_hz: float, centre_frequency_hz: float, fractional_bandwidth: float) -> Band:
    m = n_samples // 2 + 1
    carrier_bin = min(round(centre_frequency_hz * n_samples / fs_hz), m - 1)
    freqs = np.fft.rfftfreq(n_samples, 1 / fs_hz)
    sigma_f = fractional_bandwidth * centre_frequency_hz / (2 * math.sqrt(2 * math.log(2)))
    weights = 2 * np.exp(-0.5 * ((freqs - centre_frequency_hz) / sigma_f) ** 2)
    weights[0] = 0.0
    w = weights.astype(np.complex64)
    w.setflags(write=False)
    return Band(w, carrier_bin, n_samples)


def turns_per_sample(band: Band) -> float:
    """`PHASE_TABLE` steps the carrier turns through in one sample: the phase of a delay is its entry."""
    return band.carrier_bin / band.n_samples * len(PHASE_TABLE)


def baseband(frame: ChannelFrame, band: Band) -> npt.NDArray[np.complex64]:
    """Band-passed analytic signal, demodulated by the carrier bin; two zero rows after it.

    The zero rows are where delays that fall off the recording point.
    """
    n = frame.n_samples
    spectrum = scipy.fft.rfft(frame.samples.astype(np.float32), axis=0, workers=1)
    spectrum *= band.weights[:, None]
    shifted = np.empty((n + 2, frame.n_channels), dtype=np.complex64)
    k, m = band.carrier_bin, spectrum.shape[0]
    # bins k..m-1 go to 0..m-1-k (positive baseband), bins 1..k-1 wrap to n-k+1..n-1, the rest is zero
    shifted[: m - k] = spectrum[k:]
    shifted[m - k : n - k + 1] = 0
    shifted[n - k + 1 : n] = spectrum[1:k]
    shifted[n:] = 0
    out = scipy.fft.ifft(shifted[:n], axis=0, workers=1, overwrite_x=True)
    if not np.shares_memory(out, shifted):     # pocketfft works in place here; copying onto itself cost 0.5 ms
        shifted[:n] = out
    return shifted


@functools.lru_cache(maxsize=32)
def _unit_grid(n: int) -> npt.NDArray[np.float64]:
    """n points from -1 to 1: grids are scaled from it (np.linspace's own overhead, 20 us a call, added up)."""
    grid = np.linspace(-1.0, 1.0, n)
    grid.setflags(write=False)
    return grid


def lateral_half_window_m(frame: ChannelFrame, lateral_m: float, axial_m: float, at_least_m: float,
                          centre_frequency_hz: float = DEFAULT_CENTRE_FREQUENCY_HZ) -> float:
    """Half-width of a fine patch around a point: 1.5 lateral resolutions there (it coarsens with range)."""
    wavelength = frame.sound_speed_m_s / centre_frequency_hz
    reach = 1.5 * wavelength * math.hypot(lateral_m, axial_m) / (frame.n_channels * frame.element_pitch_m)
    return max(at_least_m, reach)


def element_lateral_m(frame: ChannelFrame) -> npt.NDArray[np.float32]:
    """The frame's element positions (`probe.element_lateral_m`) in float32, as the beamformer sums in it."""
    return probe.element_lateral_m(frame.n_channels, frame.element_pitch_m).astype(np.float32)


_element_lateral_m = element_lateral_m


def _delayed(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band,
             s: npt.NDArray[np.float32], carrier: bool = True, element_step: int = 1) -> npt.NDArray[np.complex64]:
    """Per element, the baseband at delay `s` (samples, last axis = element), carrier restored."""
    check_baseband(iq, frame.n_samples, frame.n_channels)
    return delayed_baseband(iq, s, element_step, PHASE_TABLE, turns_per_sample(band), carrier)


def _delays(frame: ChannelFrame, sq_distance: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
    s = np.sqrt(sq_distance)                                                  # metres
    s *= np.float32(frame.fs_hz / frame.sound_speed_m_s)
    s -= np.float32(frame.t0_s * frame.fs_hz)                                 # samples
    return s


@dataclass(frozen=True)
class CoherentPatch:
    """A beamformed window: magnitude (axial rows, lateral columns), its axes, peak coherence."""

    image: npt.NDArray[np.float32]
    lateral_m: npt.NDArray[np.float64]
    axial_m: npt.NDArray[np.float64]
    coherence: float


def patch(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band,
          lateral_m: npt.NDArray[np.float64], axial_m: npt.NDArray[np.float64]) -> CoherentPatch:
    """Coherent image on the grid lateral x axial, and the coherence at its maximum."""
    ax = np.maximum(axial_m, 1e-4)
    xe = _element_lateral_m(frame)
    dx2 = np.square(lateral_m.astype(np.float32)[:, None] - xe[None, :])       # (x, ch)
    z2 = np.square(ax.astype(np.float32))                                       # (z,)
    a = _delayed(iq, frame, band, _delays(frame, z2[:, None, None] + dx2[None, :, :]))
    img = np.abs(a.sum(axis=2))
    iz, ix = np.unravel_index(int(np.argmax(img)), img.shape)
    magnitude_sum = float(np.abs(a[iz, ix]).sum())
    coherence = float(img[iz, ix]) / magnitude_sum if magnitude_sum > 0 else 0.0
    return CoherentPatch(img.astype(np.float32), lateral_m, ax, coherence)


def beamform_points(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band,
                    lateral_m: npt.NDArray[np.float64], axial_m: npt.NDArray[np.float64],
                    coherent: bool = True, element_step: int = 1) -> npt.NDArray[np.float32]:
    """Delay-and-sum at arbitrary points (any matching shapes), for searches off a grid.

    Coherent: |sum z_i|. Incoherent: sum |z_i|, the envelopes summed, whose image of a point is
    a few times wider: a search grid can be that much coarser without stepping over the peak.
    `element_step`: use every n-th element only (a search needs the peak's place, not its value).
    """
    xe = _element_lateral_m(frame)[::element_step]
    x = lateral_m.astype(np.float32)[..., None]
    z = np.maximum(axial_m, 1e-4).astype(np.float32)[..., None]
    a = _delayed(iq, frame, band, _delays(frame, np.square(x - xe) + np.square(z)), carrier=coherent,
                 element_step=element_step)
    summed = np.abs(a.sum(axis=-1)) if coherent else np.abs(a).sum(axis=-1)
    out: npt.NDArray[np.float32] = summed.astype(np.float32)
    return out


def centroid(p: CoherentPatch, fraction: float) -> tuple[float, float]:
    """Energy centroid above `fraction` of the patch maximum.

    A uniformly heated sphere's one-way image is a ring of which the aperture sees the near and
    far arcs; the centroid of both lands on the centre, not on whichever edge is brighter.
    """
    peak = float(p.image.max())
    w = np.square(p.image.astype(np.float64)) - (fraction * peak) ** 2
    np.maximum(w, 0, out=w)
    total = float(w.sum())
    if total <= 0:
        return float(p.lateral_m[p.lateral_m.size // 2]), float(p.axial_m[p.axial_m.size // 2])
    return float(w.sum(axis=0) @ p.lateral_m) / total, float(w.sum(axis=1) @ p.axial_m) / total


@dataclass(frozen=True)
class ApexSearch:
    """Where `refine_apex` looks for an apex outside the aperture, and how finely.

    Outside the aperture the search runs along the circle centred on the nearest array edge
    whose radius is the waveform's first arrival time times the sound speed: that time is what
    any reader of channel data gets right, while the apex's angle (its lateral position) is read
    only from the tilt of the arrival curve and can be wrong by tens of millimetres. So the whole
    quarter circle beyond the edge is searched (plus `inward_deg` back under the array),
    incoherently (envelopes summed: wide lobes, so coarse steps); then a coherent fine patch.
    """

    arc_step_m: float = 1.0e-3
    inward_deg: float = 10.0
    edge_margin_m: float = 3e-3           # rough apexes this close inside the edge are searched too
    retry_below_coherence: float = 0.8    # an inside apex focusing worse is searched for beyond the edge
    focused: float = 0.5                  # coherence of a waveform (noise and lobes: 0.25-0.4)
    radial_m: float = 2.0e-3              # half-width across the circle
    radial_step_m: float = 0.5e-3
    element_step: int = 4                 # the search sums every 4th element's envelope
    candidates: int = 2                   # arc maxima given a fine patch each
    candidate_separation_m: float = 4e-3
    fine_half_width_m: tuple[float, float] = (1.5e-3, 2.0e-3)   # (lateral at least, axial)
    fine_points: tuple[int, int] = (11, 17)
    centroid_fraction: float = 0.3
    centre_frequency_hz: float = DEFAULT_CENTRE_FREQUENCY_HZ


@dataclass(frozen=True)
class Apex:
    """A waveform's apex placed by the beamformer: position, coherence, and the image's peak."""

    lateral_m: float
    axial_m: float
    coherence: float
    magnitude: float          # |sum| at the fine patch's maximum, in counts


def arc_search(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, radius_m: float,
               side: int, search: ApexSearch | None = None) -> list[tuple[float, float]]:
    """The brightest points (incoherent) near the circle of `radius_m` about the edge on `side` (+1 / -1).

    Up to `search.candidates` maxima along the arc, at least `search.candidate_separation_m`
    apart, brightest first: at low SNR the envelope sum's maximum can sit on a noise bump.
    """
    cfg = search or ApexSearch()
    edge = side * probe.outer_element_lateral_m(frame.n_channels, frame.element_pitch_m)
    radius = max(radius_m, 1e-3)
    lo, hi = -math.radians(cfg.inward_deg), math.pi / 2
    n_arc = max(3, math.ceil((hi - lo) * radius / cfg.arc_step_m) + 1)
    n_rad = 2 * round(cfg.radial_m / cfg.radial_step_m) + 1
    phi = np.linspace(lo, hi, n_arc)
    r = radius + cfg.radial_m * _unit_grid(n_rad)
    xs = edge + side * r[:, None] * np.sin(phi)[None, :]
    zs = r[:, None] * np.cos(phi)[None, :]
    mag = beamform_points(iq, frame, band, xs, zs, coherent=False, element_step=cfg.element_step)
    best_row = np.argmax(mag, axis=0)                        # per angle, the best radius
    along = mag[best_row, np.arange(n_arc)]
    picked: list[int] = []
    gap = max(1, round(cfg.candidate_separation_m / (radius * (hi - lo) / max(n_arc - 1, 1))))
    for j in np.argsort(-along, kind="stable").tolist():
        if len(picked) == cfg.candidates:
            break
        if all(abs(j - k) >= gap for k in picked):
            picked.append(j)
    return [(float(xs[best_row[j], j]), float(zs[best_row[j], j])) for j in picked]


def fine_apex(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, lateral_m: float,
              axial_m: float, search: ApexSearch | None = None) -> Apex:
    """The centroid of a coherent patch around a point, as wide as the lateral resolution there.

    When the patch's maximum lies in its outer half (the start was on a neighbour's flank), the
    patch is taken once more around that maximum.
    """
    cfg = search or ApexSearch()
    x0, z0 = lateral_m, axial_m
    for attempt in range(2):
        half_x = lateral_half_window_m(frame, x0, z0, cfg.fine_half_width_m[0], cfg.centre_frequency_hz)
        half_z = cfg.fine_half_width_m[1]
        lat = x0 + half_x * _unit_grid(cfg.fine_points[0])
        ax = z0 + half_z * _unit_grid(cfg.fine_points[1])
        p = patch(iq, frame, band, lat, ax)
        iz, ix = np.unravel_index(int(np.argmax(p.image)), p.image.shape)
        mx, mz = float(lat[ix]), float(p.axial_m[iz])
        if attempt == 0 and (abs(mx - x0) > half_x / 2 or abs(mz - z0) > half_z / 2):
            x0, z0 = mx, mz
            continue
        break
    x, z = centroid(p, cfg.centroid_fraction)
    return Apex(x, z, p.coherence, float(p.image.max()))


def refine_apex(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, lateral_m: float,
                axial_m: float, first_arrival_s: float | None = None, search: ApexSearch | None = None) -> Apex:
    """The coherent image's apex near a rough one.

    Inside the aperture the rough apex is focused where it is; when it focuses poorly there, the
    circle beyond the edge on its side is searched too (see `ApexSearch`), and the better focused
    of the candidates wins. Outside the aperture, and within `edge_margin_m` of its edge, only
    the circle is searched: there the rough apex's angle means little.

    `first_arrival_s`: the one-way time from the apex to the nearest element, when the caller
    knows it better than the rough position does.
    """
    cfg = search or ApexSearch()
    half_aperture = frame.n_channels * frame.element_pitch_m / 2
    side = 1 if lateral_m >= 0 else -1
    edge = side * probe.outer_element_lateral_m(frame.n_channels, frame.element_pitch_m)
    radius = (first_arrival_s * frame.sound_speed_m_s if first_arrival_s is not None
              else math.hypot(lateral_m - edge, axial_m))
    tried: list[Apex] = []
    if abs(lateral_m) <= half_aperture - cfg.edge_margin_m:
        tried.append(fine_apex(iq, frame, band, lateral_m, axial_m, cfg))
        if tried[0].coherence >= cfg.retry_below_coherence:
            return tried[0]
    for x, z in arc_search(iq, frame, band, radius, side, cfg):
        tried.append(fine_apex(iq, frame, band, x, z, cfg))
        if tried[-1].coherence >= cfg.retry_below_coherence:
            break
    return max(tried, key=lambda a: a.coherence)


REFLECTION_SHIFTS_M = (0.0, 1e-3, 2e-3, 4e-3, 7e-3, 11e-3, 15e-3)


def reflection_coherence(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, lateral_m: float,
                         axial_m: float, shifts_m: tuple[float, ...] = REFLECTION_SHIFTS_M,
                         axial_slack_m: float = 0.5e-3) -> npt.NDArray[np.float32]:
    """Per hypothesised delay s, the coherence of the waveform as a reflection with that delay.

    A reflection artifact is the waveform of a source at the reflector, delayed by the extra path
    s: its arrival curve is (|reflector - element| + s) / c, flatter than a source's at the
    apparent apex, since the reflector lies s shallower. Focusing on the apex with each s (s = 0
    is a source) and comparing coherences reads that curvature, whatever the amplitudes: a
    physics cue for source against artifact. Each hypothesis takes its best coherence over
    ±`axial_slack_m` of the apex depth.
    """
    xe = _element_lateral_m(frame)
    s = np.asarray(shifts_m, dtype=np.float32)[:, None, None]
    dz = (axial_slack_m * _unit_grid(5)).astype(np.float32)[None, :, None]
    depth = np.maximum(np.float32(axial_m) + dz - s, np.float32(1e-4))
    path = np.sqrt(np.square(np.float32(lateral_m) - xe)[None, None, :] + np.square(depth)) + s
    delay = path * np.float32(frame.fs_hz / frame.sound_speed_m_s) - np.float32(frame.t0_s * frame.fs_hz)
    a = _delayed(iq, frame, band, delay.astype(np.float32))
    num = np.abs(a.sum(axis=-1))
    den = np.maximum(np.abs(a).sum(axis=-1), 1e-12)
    coh: npt.NDArray[np.float32] = (num / den).max(axis=1).astype(np.float32)
    return coh


def without_waveform(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, lateral_m: float,
                     axial_m: float, shift_m: float = 0.0, half_width_m: float = 2.5e-3) -> npt.NDArray[np.complex64]:
    """A copy of `iq` with one waveform subtracted: the same pulse on every element, each with its own gain.

    Why: a second waveform whose arrival curve runs a millimetre or two ahead of or behind a
    brighter one is drowned by it in any patch near both; with the brighter one gone, the fainter
    one focuses where it is. The curve is a source's at the apex (`shift_m` = 0) or a reflection's
    (`reflection_coherence`'s model: a source `shift_m` shallower, delayed by `shift_m`). Along it,
    ±`half_width_m` of path, the data aligned across elements are fitted with rank 1 (the pulse
    times a complex gain per element), and that model is taken out. Zeroing the band
    instead was tried: it also cuts the part of the other pulse that overlaps, which then read
    0.8-1.3 mm shallow, and leaves the edges of the brighter one, which focus as a phantom.
    """
    n_s, n_ch = frame.n_samples, frame.n_channels
    xe = _element_lateral_m(frame).astype(np.float64)
    depth = max(axial_m - shift_m, 1e-4)
    centre = ((np.hypot(lateral_m - xe, depth) + shift_m) * (frame.fs_hz / frame.sound_speed_m_s)
              - frame.t0_s * frame.fs_hz)                                       # samples, per element
    half = math.ceil(half_width_m * frame.fs_hz / frame.sound_speed_m_s)
    tau = np.arange(-half, half + 1, dtype=np.float64)
    carrier = 2j * np.pi * band.carrier_bin / n_s
    # the aligned data: per element, the baseband at centre + tau, carrier restored (as `_delayed`)
    aligned = _delayed(iq, frame, band, (centre[None, :] + tau[:, None]).astype(np.float32)).astype(np.complex128)
    # the pulse: the aligned sum over elements, then power iterations towards the first singular
    # vector (an SVD cost 0.4-0.6 ms; three iterations reach the same model to 1e-4 here)
    pulse = aligned.sum(axis=1)
    for _ in range(3):
        pulse = aligned @ (aligned.conj().T @ pulse)
        pulse /= max(float(np.linalg.norm(pulse)), 1e-30)
    model = np.outer(pulse, pulse.conj() @ aligned)                            # (tau, element): gain per element
    model *= np.outer(np.exp(-carrier * tau), np.exp(-carrier * centre))      # carrier off: baseband again
    # back onto the integer rows each element's window covers (baseband varies slowly: linear is enough)
    rows = np.ceil(centre - half)[None, :] + np.arange(2 * half, dtype=np.float64)[:, None]   # (k, element)
    t = rows - centre[None, :] + half                                          # 0 .. 2 half, on tau's grid
    j = np.minimum(t.astype(np.int64), 2 * half - 1)
    frac = t - j
    cols = np.arange(n_ch)[None, :]
    value = model[j, cols] * (1.0 - frac) + model[j + 1, cols] * frac
    inside = (rows >= 0) & (rows < n_s)
    out = iq.copy()
    out[rows[inside].astype(np.int64), np.broadcast_to(cols, rows.shape)[inside]] -= value[inside].astype(np.complex64)
    return out
