"""The receive electronics' own contributions to a frame: a noise floor and the laser's pickup.

Both are there whatever the acoustic signal is, unlike k-Wave's addNoise (noise scaled to the
frame's signal), which the forward model keeps for the study's training sets:

- the noise floor: the front end's input noise, white at the preamplifier and shaped by the
  receive band, so it is band-passed white noise, independent on each channel. Drawing a fresh
  band-passed trace per channel would need a filter per frame (more than the frame budget), so
  a frame reads a block of rows at a random offset of a table made once, 2^16 rows of one
  independent band-passed sequence per channel, with a random sign: a contiguous read, about a
  twentieth of the cost of gathering a window per channel. Two frames of a run share (shifted)
  noise only where their offsets fall within a frame's length, about 3 % of pairs;
- the laser's pickup: the Q-switch's high-voltage edge couples into every receive channel at
  once, a common-mode burst at the laser's instant (t = 0 after the trigger) that rings down
  within a couple of microseconds, seen through the same receive band.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float32]

NOISE_TABLE_ROWS = 1 << 16


@dataclass(frozen=True)
class Electronics:
    """What the receive chain adds to every frame, in ADC counts; zeros add nothing."""

    noise_floor_counts: float = 0.0                 # rms of the band-passed floor
    noise_band_hz: tuple[float, float] = (1.7e6, 3.7e6)
    pickup_counts: float = 0.0                      # peak of the common-mode burst at t = 0
    pickup_ring_s: float = 1.0e-6                   # 1/e decay time of its ringing
    pickup_frequency_hz: float = 2.7e6              # its ringing frequency, inside the receive band

    @property
    def active(self) -> bool:
        return self.noise_floor_counts > 0 or self.pickup_counts != 0


@functools.lru_cache(maxsize=2)
def noise_table(fs_hz: float, band_hz: tuple[float, float], n_samples: int, n_channels: int) -> FloatArray:
    """(rows + n_samples, n_channels) band-passed white Gaussian noise, unit rms, each column independent.

    A fixed seed: the same table on every machine. Built once per process (about 17 MB for 64
    channels) at unit rms, whatever the floor: a frame scales the rows it takes, so a floor drawn
    per frame (`hil dataset --rig`'s jitter) does not build the table again.
    """
    n = NOISE_TABLE_ROWS + n_samples
    white = np.random.default_rng(20260).standard_normal((n, n_channels), dtype=np.float32)
    spectrum = np.fft.rfft(white, axis=0)
    f = np.fft.rfftfreq(n, 1.0 / fs_hz)
    lo, hi = band_hz
    # a raised-cosine edge a tenth of the band wide, so the noise has no long ringing tails
    edge = 0.1 * (hi - lo)
    weight = np.clip((f - (lo - edge / 2)) / edge, 0, 1) * np.clip(((hi + edge / 2) - f) / edge, 0, 1)
    weight = 0.5 - 0.5 * np.cos(np.pi * weight)
    seq = np.fft.irfft(spectrum * weight[:, None], n, axis=0)
    seq /= np.sqrt(np.mean(seq * seq, axis=0, keepdims=True))
    table: FloatArray = np.ascontiguousarray(seq, dtype=np.float32)
    table.setflags(write=False)
    return table


@functools.lru_cache(maxsize=16)
def pickup_trace(n_samples: int, fs_hz: float, peak_counts: float, ring_s: float, frequency_hz: float) -> FloatArray:
    """The common-mode burst: a decaying sine from t = 0, peak `peak_counts`, zero past 8 decay times."""
    n = min(n_samples, math.ceil(8 * ring_s * fs_hz) + 1)
    t = np.arange(n) / fs_hz
    burst = np.exp(-t / ring_s) * np.sin(2 * np.pi * frequency_hz * t + np.pi / 2)
    out = np.zeros(n_samples, dtype=np.float32)
    out[:n] = peak_counts * burst / np.abs(burst).max()
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=16)
def _pickup_burst(n_samples: int, fs_hz: float, peak_counts: float, ring_s: float, frequency_hz: float) -> FloatArray:
    """`pickup_trace` up to its last nonzero sample, as a column (rows, 1) to add to every channel."""
    trace = pickup_trace(n_samples, fs_hz, peak_counts, ring_s, frequency_hz)
    n = int(np.flatnonzero(trace).max()) + 1 if np.any(trace) else 0
    burst: FloatArray = trace[:n, None]
    return burst


def add_electronics(frames: FloatArray, fs_hz: float, electronics: Electronics, rng: np.random.Generator) -> None:
    """Add the floor and the pickup to `frames` (frames, samples, channels), in place.

    The floor draws one offset and one sign per frame from `rng`, in frame order.
    """
    n_frames, n_samples, n_ch = frames.shape
    if electronics.noise_floor_counts > 0:
        table = noise_table(fs_hz, electronics.noise_band_hz, n_samples, n_ch)
        offsets: list[int]
        signs: list[int]
        if n_frames == 1:           # the same draws as with size=1, without its array's cost
            offsets, signs = [int(rng.integers(0, NOISE_TABLE_ROWS))], [int(rng.integers(0, 2)) * 2 - 1]
        else:
            offsets = [int(v) for v in np.asarray(rng.integers(0, NOISE_TABLE_ROWS, size=n_frames))]
            signs = [int(v) * 2 - 1 for v in np.asarray(rng.integers(0, 2, size=n_frames))]
        for j in range(n_frames):
            scale = np.float32(signs[j] * electronics.noise_floor_counts)
            frames[j] += table[offsets[j] : offsets[j] + n_samples] * scale
    if electronics.pickup_counts != 0:
        burst = _pickup_burst(n_samples, fs_hz, electronics.pickup_counts, electronics.pickup_ring_s,
                              electronics.pickup_frequency_hz)
        frames[:, : burst.shape[0], :] += burst
