"""The medium's speed of sound, measured from one waveform's arrival times; and placing at a speed.

Why it can be measured at all: the laser pulse is time zero, so each element records the one-way
time t_i = |source - e_i| / c. Squared, c^2 t_i^2 = (x_i - x)^2 + z^2 is a parabola in the
element's lateral position x_i whose leading coefficient is 1 / c^2 wherever the source lies: the
curvature of the arrival curve across the 64 elements is what tells speed from depth. A Vantage
only knows the speed its sequence assumes (`ChannelFrame.sound_speed_m_s`), so every detector
first places a waveform with that speed and this module then fits (x, z, c) jointly.

How the times are read: with the waveform's arrival curve at the assumed speed as a first guess,
each element's signal is aligned along it and compared with the sum over elements (the waveform as
the array sees it); the phase of that comparison at the carrier is the element's residual delay,
finer than a sample. Residual delays within a half carrier period are unambiguous, which a first
guess from any speed in 1300-1800 m/s meets once the apex has been placed at that speed (the
placement absorbs most of a speed error into the apex position; what is left is the curvature).
The times read are then fitted with the parabola (weighted least squares in t^2, linear in its
three coefficients), and read again along the fitted curve, `iterations` times in all. Weights
are the elements' coherent energy, so dead or saturated elements and those the waveform does not
reach count for little.

Why a second, leading reading: a reflection arrives later than its source on every element (its
path, source to reflector to element, is never shorter than the direct one), and one that
arrives within the window blends into the elements' phases. Its delay behind the source varies
across the array, so the blend bends the times smoothly, which the fit reads as curvature: far
outside the aperture, where the curvature is a fraction of a cycle, 20-80 m/s off and the apex
2-5 mm away, with a small rms that no robust weighting flags. The window's leading part holds
the source's onset before the reflection's. Shorter, it is noisier: taken everywhere, it makes
the learned detector's median errors on Table I 35-65 % larger (`scripts/ablation.py`). So both
are read, and the leading one is taken only where the two disagree by more than a timing
discrepancy can explain: `leading_switch_ns` of rms timing scatter, times what a nanosecond of it
does to this fit's speed (`SpeedFit.speed_per_ns_m_s`). Why a time and not a speed: what a
nanosecond does to the speed depends on how much of the curve the array sees (0.5-1.5 m/s per ns
over Table I's frames, 5th to 95th percentile), so one speed switch is loose for some waveforms
and tight for others. Table I's dev frames (seeds 4242, 4243) put the switch at 6 ns: 2-6 ns
found as many sources (within one), 8 ns two fewer, and below 6 the placements outside the
aperture spread (the median distance of the nearest source detection, seed 4243: 0.117 mm at
6 ns, 0.160 mm at 2).

Why a tip lit along more than `POINT_SOURCE_MAX_LENGTH_M` of its length reads the full window
only (`for_tip`, from the rig's `tip_lit_length_mm`): such a tip is one waveform spread along its
lit length, the spread varying across the array with the angle each element sees it under, so
its onset is the lit length's near end, not its centre, and a window cut through it reads
12-19 m/s slow on a tip lit along 3 mm (`tests/test_sound_speed.py`). A reflection only ever adds later energy; a lit
length adds it on both sides, and the leading part then answers a different question.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace
from typing import Any

import numba
import numpy as np
import numpy.typing as npt

from drivers.interfaces import ChannelFrame
from drivers.probe import P4_2V
from hil.tracking.amplitude import DEFAULT_CENTRE_FREQUENCY_HZ, signal_amplitude
from hil.tracking.coherent import (
    MATCHED_FRACTIONAL_BANDWIDTH,
    Band,
    baseband,
    beamform_points,
    element_lateral_m,
    fine_apex,
    matched_band,
    turns_per_sample,
)
from hil.tracking.delay_kernel import PHASE_TABLE, check_baseband, delayed_loop
from hil.tracking.detection import Detection

__all__ = ["POINT_SOURCE_MAX_LENGTH_M", "SPEED_FIT", "SPEED_RANGE_M_S", "SpeedFit",
           "SpeedFitSettings", "compile_loops", "fit_speed", "for_tip", "place_at_speed", "speed_in_range",
           "with_measured_speed"]

SPEED_RANGE_M_S = (1300.0, 1800.0)    # what a header, a protocol number or an estimate may be


@dataclass(frozen=True)
class SpeedFitSettings:
    """The fit's tuned settings (part of the learned detector's `DetectorConfig`)."""

    iterations: int = 3                # readings of the arrival times, each followed by a parabola fit
    half_window_s: float = 1.2e-6      # each element's samples about its modelled arrival
    # the leading reading: the stack's common delay over +-the first, each element's phase over
    # the first to the second (samples before the modelled arrival)
    leading_window_s: tuple[float, float] = (1.6e-6, 0.5e-6)
    # the leading reading is taken where it differs from the full one by more than this much rms timing
    # scatter would move the full fit's speed; inf: the full window only (`for_tip`)
    leading_switch_ns: float = 6.0
    max_rms_cycles: float = 0.125      # a fit whose times scatter more than this (carrier cycles) did not lock on
    tukey_c: float = 4.685             # the biweight's cut-off, in robust standard deviations


SPEED_FIT = SpeedFitSettings()
# the longest source the leading reading is meant for: Table I's largest sphere (2.1 mm across)
POINT_SOURCE_MAX_LENGTH_M = 2.1e-3


def for_tip(settings: SpeedFitSettings, tip_lit_length_m: float) -> SpeedFitSettings:
    """`settings` for a tool whose tip is lit along `tip_lit_length_m`: beyond a point source's
    length, the full window only (the module's docstring says why)."""
    if tip_lit_length_m > POINT_SOURCE_MAX_LENGTH_M:
        return replace(settings, leading_switch_ns=math.inf)
    return settings


def speed_in_range(speed_m_s: float) -> bool:
    """Whether a speed (a header's, a protocol's) is one a medium of this kind can have; False for NaN."""
    return SPEED_RANGE_M_S[0] <= speed_m_s <= SPEED_RANGE_M_S[1]


@dataclass(frozen=True)
class SpeedFit:
    """A waveform's apex and the medium's speed, fitted together from its arrival times."""

    lateral_m: float
    axial_m: float
    speed_m_s: float
    rms_residual_s: float        # weighted rms of the arrival times about the fitted curve
    weight: float                # the fit's confidence in the speed: 1 / its variance (s^2/m^2)
    speed_per_ns_m_s: float      # the speed's SD per nanosecond of rms timing scatter: the geometry's part of it


def fit_speed(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, lateral_m: float,
              axial_m: float, settings: SpeedFitSettings = SPEED_FIT) -> SpeedFit | None:
    """(x, z, c) of the waveform whose apex lies at (`lateral_m`, `axial_m`) at the frame's speed.

    Each step reads the elements' arrival times about the current curve, then fits the parabola
    c^2 t_i^2 = (x_i - x)^2 + z^2 to them, which is linear in (1/c^2, x/c^2, (x^2 + z^2)/c^2).
    Why the parabola and not a linearised step on (x, z, c): far outside the aperture the curve
    bends little, and a linear step from the assumed speed overshoots by a cycle or more, where
    the carrier's phase no longer tells one cycle from the next; the parabola reproduces the times
    that were read whatever the start, so the second reading is already within a fraction of a cycle.
    This runs twice, over the full window and over its leading part, and the full one is returned
    unless they differ by more than `settings.leading_switch_ns` times the full fit's
    `speed_per_ns_m_s` (the module's docstring says why); with the switch at infinity the leading
    part is read only where the full window gives no fit.

    None when the arrival times do not determine a speed in `SPEED_RANGE_M_S` (too few elements
    reached, or times that scatter about every parabola).
    """
    check_baseband(iq, frame.n_samples, frame.n_channels)
    half = max(2, math.ceil(settings.half_window_s * frame.fs_hz))
    full = _fit(iq, frame, band, lateral_m, axial_m, settings, half, half)
    if full is not None and settings.leading_switch_ns == math.inf:
        return full                     # the full window only (`for_tip`): no leading reading to weigh
    lead_half = max(2, math.ceil(settings.leading_window_s[0] * frame.fs_hz))
    lead_last = min(-round(settings.leading_window_s[1] * frame.fs_hz), lead_half - 2)
    leading = _fit(iq, frame, band, lateral_m, axial_m, settings, lead_half, lead_last)
    if full is None or leading is None:
        return leading if full is None else full
    switch_m_s = settings.leading_switch_ns * full.speed_per_ns_m_s
    return leading if abs(leading.speed_m_s - full.speed_m_s) > switch_m_s else full


def _fit(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, lateral_m: float, axial_m: float,
         settings: SpeedFitSettings, half: int, last: int) -> SpeedFit | None:
    """One reading: the common delay over +-`half` samples, each element's phase over -`half`..`last`."""
    xe = element_lateral_m(frame).astype(np.float64)
    fc = band.carrier_bin * frame.fs_hz / band.n_samples
    # t^2 = a x_i^2 + b x_i + k, solved on scaled units (x in half-apertures, t in microseconds):
    # in metres and seconds the normal equations' condition number is near float64's limit
    length_m = max(float(np.abs(xe).max()), 1e-6)
    lo, hi = SPEED_RANGE_M_S
    ok, x, z, c, a, rms, inv_a_u = _fit_loop(
        np.ascontiguousarray(iq).reshape(-1), frame.n_samples, frame.n_channels, PHASE_TABLE,
        np.float32(turns_per_sample(band)), frame.fs_hz, frame.t0_s * frame.fs_hz,
        fc, xe, length_m, lateral_m, max(axial_m, 1e-3), frame.sound_speed_m_s, half, settings.iterations,
        settings.tukey_c, 0.9 * lo, 1.1 * hi, last)
    if not ok:
        return None
    # the variance of a (= slowness^2) from the times' scatter about the fitted parabola, per unit
    # (1 us) of scatter first: what the geometry alone makes of a timing error
    var_slowness_per_us = 1e-24 * inv_a_u / length_m**4 / (4.0 * a)     # slowness = sqrt(a)
    var_slowness = var_slowness_per_us * max(1e6 * rms, 1e-4) ** 2
    if not (lo <= c <= hi) or var_slowness <= 0 or rms * fc > settings.max_rms_cycles:
        return None
    return SpeedFit(x, z, c, rms, 1.0 / var_slowness, 1e-3 * c * c * math.sqrt(var_slowness_per_us))


@numba.njit(cache=True, nogil=True)
def _fit_loop(flat: Any, n_samples: int, n_channels: int, phase: Any, turns_per_sample: Any, fs_hz: float,
              t0_samples: float, fc_hz: float, xe: Any, length_m: float, x: float, z: float, c: float, half: int,
              iterations: int, tukey_c: float, c_min: float, c_max: float, last: int
              ) -> tuple[bool, float, float, float, float, float, float]:
    """`fit_speed`'s readings and parabola fits, compiled: (ok, x, z, c, a (s^2/m^2), rms (s), inv(normal)[0, 0]).

    Why compiled: a reading and its fit are some forty small array operations on 64 elements, and
    their overheads, not the arithmetic, were most of the fit's time (a fit per detection per frame).
    """
    n = xe.shape[0]
    k_taps = 2 * half + 1
    u = xe / length_m
    delays = np.empty((k_taps, n), dtype=np.float32)
    aligned = np.empty((k_taps, n), dtype=np.complex64)
    arrival = np.empty(n)
    residual = np.empty(n)
    w = np.empty(n)
    measured = np.empty(n)
    normal = np.zeros((3, 3))
    coef = np.zeros(3)
    a = 0.0
    for _ in range(iterations):
        for i in range(n):
            arrival[i] = math.hypot(x - xe[i], z) / c
            centre = arrival[i] * fs_hz - t0_samples
            for k in range(k_taps):
                delays[k, i] = np.float32(centre + (k - half))
        delayed_loop(flat, delays, n_samples, n_channels, 1, phase, turns_per_sample, True, aligned)
        # each element against the stack (the sum over elements): its phase at the carrier is minus
        # its delay; the stack's envelope centroid is the delay common to every element
        stack = np.zeros(k_taps, dtype=np.complex128)
        for k in range(k_taps):
            for i in range(n):
                stack[k] += aligned[k, i]
        power_total = 0.0
        power_tau = 0.0
        for k in range(k_taps):
            pk = stack[k].real ** 2 + stack[k].imag ** 2
            power_total += pk
            power_tau += pk * (k - half)
        common_s = power_tau / power_total / fs_hz if power_total > 0 else 0.0
        peak = 0.0
        for i in range(n):
            g = 0j
            for k in range(half + last + 1):            # taps -half .. last
                g += stack[k].conjugate() * aligned[k, i]
            w[i] = g.real ** 2 + g.imag ** 2
            peak = max(peak, w[i])
            residual[i] = common_s - math.atan2(g.imag, g.real) / (2 * math.pi * fc_hz)
        if not peak > 0:
            return False, x, z, c, a, 0.0, 0.0
        w /= peak                                       # the elements' coherent energy, 0..1
        w *= _biweight(residual, w, tukey_c)
        # weighted least squares in t^2 (microseconds): an error dt in a time is 2 t dt in its square
        normal[:] = 0.0
        rhs = np.zeros(3)
        for i in range(n):
            measured[i] = 1e6 * (arrival[i] + residual[i])
            wt = w[i] / max(4.0 * measured[i] ** 2, 1e-30)
            row = (u[i] * u[i], u[i], 1.0)
            for p in range(3):
                rhs[p] += row[p] * wt * measured[i] ** 2
                for q in range(3):
                    normal[p, q] += row[p] * wt * row[q]
        solved, coef = _solve3(normal, rhs)
        if not solved:
            return False, x, z, c, a, 0.0, 0.0
        a, b, kk = 1e-12 * coef[0] / length_m**2, 1e-12 * coef[1] / length_m, 1e-12 * coef[2]   # s^2/m^2, s^2/m, s^2
        if not a > 0:
            return False, x, z, c, a, 0.0, 0.0
        x = -b / (2.0 * a)
        z2 = kk / a - x * x
        if not z2 > 0:
            return False, x, z, c, a, 0.0, 0.0
        z, c = math.sqrt(z2), 1.0 / math.sqrt(a)
        if not c_min <= c <= c_max:
            return False, x, z, c, a, 0.0, 0.0
    # the times' weighted scatter about the fitted parabola
    spread = 0.0
    total_w = 0.0
    for i in range(n):
        fitted = math.sqrt(max(coef[0] * u[i] * u[i] + coef[1] * u[i] + coef[2], 0.0))
        spread += w[i] * (measured[i] - fitted) ** 2
        total_w += w[i]
    rms = 1e-6 * math.sqrt(spread / max(total_w, 1e-30))
    solved, first = _solve3(normal, np.array([1.0, 0.0, 0.0]))
    return solved, x, z, c, a, rms, first[0]


@numba.njit(cache=True, nogil=True)
def _solve3(matrix: Any, rhs: Any) -> tuple[bool, Any]:
    """A 3 x 3 system by Gaussian elimination with partial pivoting; False where a pivot is zero."""
    m = matrix.copy()
    v = rhs.copy()
    for col in range(3):
        pivot = col
        for r in range(col + 1, 3):
            if abs(m[r, col]) > abs(m[pivot, col]):
                pivot = r
        if m[pivot, col] == 0.0:
            return False, v
        if pivot != col:
            for q in range(3):
                m[col, q], m[pivot, q] = m[pivot, q], m[col, q]
            v[col], v[pivot] = v[pivot], v[col]
        for r in range(col + 1, 3):
            f = m[r, col] / m[col, col]
            for q in range(col, 3):
                m[r, q] -= f * m[col, q]
            v[r] -= f * v[col]
    for r in range(2, -1, -1):
        acc = v[r]
        for q in range(r + 1, 3):
            acc -= m[r, q] * v[q]
        v[r] = acc / m[r, r]
    return True, v


@numba.njit(cache=True, nogil=True)
def _weighted_median(values: Any, w: Any) -> float:
    order = np.argsort(values)
    cum = np.cumsum(w[order])
    return float(values[order[np.searchsorted(cum, cum[-1] / 2)]])


@numba.njit(cache=True, nogil=True)
def _biweight(residual_s: Any, w: Any, tukey_c: float) -> Any:
    """Tukey's biweight on the residuals about their weighted median.

    Why: where another waveform (a reflection a few millimetres away) overlaps this one on some
    elements, their phases are those of the mixture; those elements are outliers of the curve,
    and a plain least-squares fit bends towards them.
    """
    dev = np.abs(residual_s - _weighted_median(residual_s, w))
    scale = max(1.4826 * _weighted_median(dev, w), 2e-9)
    out = np.zeros_like(residual_s)
    for i in range(residual_s.shape[0]):
        v = dev[i] / (tukey_c * scale)
        if v < 1.0:
            out[i] = (1.0 - v * v) ** 2
    return out


@functools.cache
def compile_loops() -> None:
    """Compile every numba loop the detectors run (or load it from numba's cache), on a blank frame.

    Why: numba compiles a loop at its first call, and a detector's first frame would pay for it:
    seconds on a machine that has not compiled them yet, a few hundred milliseconds to load them
    from the cache. `make_detector` calls this, so the cost falls before a run connects its
    devices, not on the first pulse. Once per process.
    """
    frame = ChannelFrame(np.zeros((1024, P4_2V.n_elements), dtype=np.int16), P4_2V.fs_hz, 1540.0, P4_2V.pitch_m,
                         0.0, 0, 0, 0)
    band = matched_band(frame.n_samples, frame.fs_hz, DEFAULT_CENTRE_FREQUENCY_HZ, MATCHED_FRACTIONAL_BANDWIDTH)
    iq = baseband(frame, band)
    beamform_points(iq, frame, band, np.zeros(1), np.full(1, 0.03))
    fit_speed(iq, frame, band, 0.0, 0.03)


def place_at_speed(lateral_m: float, axial_m: float, speed_m_s: float, new_speed_m_s: float,
                   element_lateral_m: npt.NDArray[np.float64], iterations: int = 3) -> tuple[float, float]:
    """The apex whose arrival curve at `new_speed_m_s` best matches that of (x, z) at `speed_m_s`.

    Why: a detection is placed with its own speed estimate, which is noisy; the tracker places the
    tip with the run's pooled estimate instead. The arrival times are what was measured; only their
    reading as a position changes. Least squares over the elements, Gauss-Newton from the
    parabola's closed form (x' = x c'^2 / c^2).
    """
    xe = element_lateral_m
    if speed_m_s == new_speed_m_s:
        return lateral_m, axial_m
    t = np.hypot(lateral_m - xe, axial_m) / speed_m_s
    ratio = (new_speed_m_s / speed_m_s) ** 2
    x = lateral_m * ratio
    s = ratio * (lateral_m**2 + axial_m**2) + (ratio - 1.0) * float(np.mean(xe**2))
    z = math.sqrt(max(s - x * x, 1e-8))
    target = new_speed_m_s * t
    for _ in range(iterations):
        dist = np.hypot(x - xe, z)
        jac = np.stack([(x - xe) / dist, z / dist], axis=1)
        step, *_ = np.linalg.lstsq(jac, target - dist, rcond=None)
        x += float(step[0])
        z = max(z + float(step[1]), 1e-4)
    return x, z


def with_measured_speed(frame: ChannelFrame, found: list[Detection], iq: npt.NDArray[np.complex64] | None = None,
                        band: Band | None = None, focus_first: bool = False,
                        settings: SpeedFitSettings = SPEED_FIT,
                        centre_frequency_hz: float = DEFAULT_CENTRE_FREQUENCY_HZ) -> list[Detection]:
    """Each detection placed at the speed its own arrival times give, with that speed and the amplitude there.

    A detection whose times do not determine a speed keeps the position placed with the frame's
    assumed speed, and NaN as its speed. Every detection's `amplitude` is read here, where it
    finally lies and at the speed it was placed with (`signal_amplitude`), whatever the detector
    put there. Why: the selection rule weighs that amplitude, and ranks a detection beyond the
    aperture's edge (amplitude 0) by its score alone; a fit that moves a detection across the edge
    must move it across that rule too, or a detection reported inside the aperture competes with
    the amplitude term of one placed outside. `focus_first`: the positions are rough (a program of
    one's own may place an apex on a waveform's edge rather than its centre): the beamformer
    focuses each one at the assumed speed before the fit, which needs a start within a fraction
    of a cycle.
    """
    if not found:
        return found
    if band is None:
        band = matched_band(frame.n_samples, frame.fs_hz, DEFAULT_CENTRE_FREQUENCY_HZ, MATCHED_FRACTIONAL_BANDWIDTH)
    if iq is None:
        iq = baseband(frame, band)
    out = []
    for d in found:
        x, z = d.lateral_m, d.axial_m
        if focus_first:
            apex = fine_apex(iq, frame, band, x, z)
            x, z = apex.lateral_m, apex.axial_m
        fit = fit_speed(iq, frame, band, x, z, settings)
        placed = (replace(d, sound_speed_m_s=math.nan) if fit is None else
                  replace(d, lateral_m=fit.lateral_m, axial_m=fit.axial_m, sound_speed_m_s=fit.speed_m_s))
        amplitude = signal_amplitude(frame, placed.lateral_m, placed.axial_m,
                                     sound_speed_m_s=None if fit is None else fit.speed_m_s,
                                     centre_frequency_hz=centre_frequency_hz)
        out.append(replace(placed, amplitude=amplitude))
    return out
