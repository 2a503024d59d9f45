"""The normalised signal at a detection's peak, the amplitude term of the selection rule.

The selection rule (0.4 * score + 0.6 * amplitude) exists because a detector's confidence does
not know how bright a waveform is: a faint proximal artifact can score as well as the tip. So
the amplitude is read from the channel data itself, not from any detector: the envelope along
the one-way arrival curve that a waveform apexing at (lateral, axial) would trace across the
elements, relative to the brightest envelope in the frame.

Per element, the largest envelope within ±`half_window_m` of the curve is taken, because a
1-2 mm source sends one pulse from each edge, ±d / 2 around the centre's arrival, and the
envelope between them can be nearly zero; the per-element values are averaged across the
aperture. A waveform whose apex (the element nearest it laterally) lies beyond the aperture's
edge was never recorded at its peak, and the study then ranks by score alone: amplitude 0.

The envelope is the quadrature of a narrowband signal at the probe's centre frequency,
sqrt(x[n]^2 + ((x[n+1] - x[n-1]) / (2 sin w0))^2): exact for a tone at w0 and within about
10 % across the P4-2v band, and four times cheaper than a Hilbert transform, so the call stays
well under a millisecond. Noise sets a floor: a curve through noise alone reads the typical
windowed noise peak over the frame's maximum (about 0.2 in a -5 dB frame whose brightest
source is at 40 mm, about 0.5 in a frame of pure noise), so compare amplitudes within a frame.
"""

from __future__ import annotations

import math
import threading
import weakref

import numpy as np
import numpy.typing as npt

from drivers.interfaces import ChannelFrame
from drivers.probe import P4_2V

__all__ = ["DEFAULT_CENTRE_FREQUENCY_HZ", "signal_amplitude"]

DEFAULT_CENTRE_FREQUENCY_HZ = P4_2V.centre_frequency_hz
DEFAULT_HALF_WINDOW_M = 1.5e-3         # covers both edge pulses of a 2.1 mm source, plus the pulse

_peak_lock = threading.Lock()
_peak_cache: weakref.WeakKeyDictionary[ChannelFrame, tuple[float, float]] = weakref.WeakKeyDictionary()


def _quadrature_gain(fs_hz: float, centre_frequency_hz: float) -> float:
    """1 / (2 sin w0): scales the central difference to the quadrature of a tone at w0."""
    w0 = 2 * math.pi * centre_frequency_hz / fs_hz
    return 0.5 / max(abs(math.sin(w0)), 0.05)


def _frame_peak_envelope(frame: ChannelFrame, centre_frequency_hz: float) -> float:
    """The frame's largest envelope, cached per frame: a detector asks once per detection."""
    with _peak_lock:
        hit = _peak_cache.get(frame)
    if hit is not None and hit[0] == centre_frequency_hz:
        return hit[1]
    x = frame.samples.astype(np.float32)
    k = np.float32(_quadrature_gain(frame.fs_hz, centre_frequency_hz))
    q = x[2:] - x[:-2]
    q *= k
    core = x[1:-1]
    e2 = np.square(core)
    e2 += np.square(q)
    peak = math.sqrt(float(e2.max())) if e2.size else 0.0
    with _peak_lock:
        _peak_cache[frame] = (centre_frequency_hz, peak)
    return peak


def _envelope_at(
    samples: npt.NDArray[np.int16], rows: npt.NDArray[np.int64], cols: npt.NDArray[np.int64], gain: float
) -> npt.NDArray[np.float64]:
    """Envelope at (row, col) pairs; rows must lie in 1..n_samples - 2."""
    x = samples[rows, cols].astype(np.float64)
    q = (samples[rows + 1, cols].astype(np.float64) - samples[rows - 1, cols]) * gain
    return np.sqrt(x * x + q * q)


def signal_amplitude(
    frame: ChannelFrame,
    lateral_m: float,
    axial_m: float,
    *,
    sound_speed_m_s: float | None = None,
    centre_frequency_hz: float = DEFAULT_CENTRE_FREQUENCY_HZ,
    half_window_m: float = DEFAULT_HALF_WINDOW_M,
) -> float:
    """Mean over elements of the envelope along (lateral, axial)'s arrival curve, / frame max; 0..1.

    The curve is drawn at `sound_speed_m_s`: the speed the position was placed with (None: the
    frame's assumed speed). Exactly 0 when |lateral_m| exceeds half the aperture (n_channels *
    pitch / 2): the apex was not recorded.
    """
    speed = frame.sound_speed_m_s if sound_speed_m_s is None else sound_speed_m_s
    n_ch, n_s = frame.n_channels, frame.n_samples
    if abs(lateral_m) > n_ch * frame.element_pitch_m / 2 or n_s < 3 or n_ch < 1:
        return 0.0
    peak = _frame_peak_envelope(frame, centre_frequency_hz)
    if peak <= 0.0:
        return 0.0
    xe = (np.arange(n_ch) - (n_ch - 1) / 2) * frame.element_pitch_m
    arrival = (np.hypot(lateral_m - xe, axial_m) / speed - frame.t0_s) * frame.fs_hz
    half = max(1, math.ceil(half_window_m / speed * frame.fs_hz))
    offsets = np.arange(-half, half + 1)
    rows = np.rint(arrival).astype(np.int64)[:, None] + offsets[None, :]
    inside = (rows >= 1) & (rows <= n_s - 2)
    cols = np.broadcast_to(np.arange(n_ch)[:, None], rows.shape)
    env = np.zeros(rows.shape)
    env[inside] = _envelope_at(
        frame.samples, rows[inside], cols[inside], _quadrature_gain(frame.fs_hz, centre_frequency_hz)
    )
    value = float(env.max(axis=1).mean()) / peak
    return min(max(value, 0.0), 1.0)
