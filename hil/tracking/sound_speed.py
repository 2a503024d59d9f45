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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from drivers.interfaces import ChannelFrame
from hil.tracking.amplitude import DEFAULT_CENTRE_FREQUENCY_HZ
from hil.tracking.coherent import (
    MATCHED_FRACTIONAL_BANDWIDTH,
    Band,
    aligned_waveform,
    baseband,
    element_lateral_m,
    fine_apex,
    matched_band,
)
from hil.tracking.detection import Detection

__all__ = ["SPEED_FIT", "SPEED_RANGE_M_S", "SpeedFit", "SpeedFitSettings", "fit_speed", "place_at_speed",
           "speed_in_range", "with_measured_speed"]

SPEED_RANGE_M_S = (1300.0, 1800.0)    # what a header, a protocol number or an estimate may be


@dataclass(frozen=True)
class SpeedFitSettings:
    """The fit's tuned settings (part of the learned detector's `DetectorConfig`)."""

    iterations: int = 3                # readings of the arrival times, each followed by a parabola fit
    half_window_s: float = 1.2e-6      # each element's samples about its modelled arrival
    max_rms_cycles: float = 0.125      # a fit whose times scatter more than this (carrier cycles) did not lock on
    tukey_c: float = 4.685             # the biweight's cut-off, in robust standard deviations


SPEED_FIT = SpeedFitSettings()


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


def fit_speed(iq: npt.NDArray[np.complex64], frame: ChannelFrame, band: Band, lateral_m: float,
              axial_m: float, settings: SpeedFitSettings = SPEED_FIT) -> SpeedFit | None:
    """(x, z, c) of the waveform whose apex lies at (`lateral_m`, `axial_m`) at the frame's speed.

    Each step reads the elements' arrival times about the current curve, then fits the parabola
    c^2 t_i^2 = (x_i - x)^2 + z^2 to them, which is linear in (1/c^2, x/c^2, (x^2 + z^2)/c^2).
    Why the parabola and not a linearised step on (x, z, c): far outside the aperture the curve
    bends little, and a linear step from the assumed speed overshoots by a cycle or more, where
    the carrier's phase no longer tells one cycle from the next; the parabola reproduces the times
    that were read whatever the start, so the second reading is already within a fraction of a cycle.

    None when the arrival times do not determine a speed in `SPEED_RANGE_M_S` (too few elements
    reached, or times that scatter about every parabola).
    """
    xe = element_lateral_m(frame).astype(np.float64)
    fc = band.carrier_bin * frame.fs_hz / band.n_samples
    x, z, c = lateral_m, max(axial_m, 1e-3), frame.sound_speed_m_s
    half = max(2, math.ceil(settings.half_window_s * frame.fs_hz))
    # t^2 = a x_i^2 + b x_i + k, solved on scaled units (x in half-apertures, t in microseconds):
    # in metres and seconds the normal equations' condition number is near float64's limit
    length_m = max(float(np.abs(xe).max()), 1e-6)
    u = xe / length_m
    design = np.stack([u * u, u, np.ones_like(u)], axis=1)
    for _ in range(settings.iterations):
        arrival_s = np.hypot(x - xe, z) / c
        g, common_s = aligned_waveform(iq, frame, band, arrival_s, half)
        energy = np.abs(g)
        if float(energy.max()) <= 0.0:
            return None
        w = energy ** 2
        w /= float(w.max())
        residual_s = common_s - np.angle(g) / (2 * math.pi * fc)        # measured minus modelled
        w *= _robust_weights(residual_s, w, settings.tukey_c)
        measured_us = 1e6 * (arrival_s + residual_s)
        # weighted least squares in t^2: an error dt in a time is 2 t dt in its square
        wt = w / np.maximum(4.0 * measured_us**2, 1e-30)
        normal = design.T @ (design * wt[:, None])
        try:
            a_u, b_u, k_u = np.linalg.solve(normal, design.T @ (wt * measured_us**2))
        except np.linalg.LinAlgError:
            return None
        a, b, k = 1e-12 * a_u / length_m**2, 1e-12 * b_u / length_m, 1e-12 * k_u    # back to s^2/m^2, s^2/m, s^2
        if not a > 0:
            return None
        x = -b / (2.0 * a)
        z2 = k / a - x * x
        if not z2 > 0:
            return None
        z, c = math.sqrt(z2), 1.0 / math.sqrt(a)
        if not SPEED_RANGE_M_S[0] * 0.9 <= c <= SPEED_RANGE_M_S[1] * 1.1:
            return None
    # the times' scatter about the fitted parabola, and from it the variance of a (= slowness^2)
    fitted_us = np.sqrt(np.maximum(design @ np.array([a_u, b_u, k_u]), 0.0))
    rms = 1e-6 * math.sqrt(float(w @ (measured_us - fitted_us) ** 2) / max(float(w.sum()), 1e-30))
    try:
        var_a_u = float(np.linalg.inv(normal)[0, 0]) * max(1e6 * rms, 1e-4) ** 2
    except np.linalg.LinAlgError:
        return None
    var_slowness = 1e-24 * var_a_u / length_m**4 / (4.0 * a)            # slowness = sqrt(a)
    if not (SPEED_RANGE_M_S[0] <= c <= SPEED_RANGE_M_S[1]) or var_slowness <= 0 or rms * fc > settings.max_rms_cycles:
        return None
    return SpeedFit(x, z, c, rms, 1.0 / var_slowness)


def _robust_weights(residual_s: npt.NDArray[np.float64], w: npt.NDArray[np.float64],
                    tukey_c: float) -> npt.NDArray[np.float64]:
    """Tukey's biweight on the residuals about their weighted median.

    Why: where another waveform (a reflection a few millimetres away) overlaps this one on some
    elements, their phases are those of the mixture; those elements are outliers of the curve,
    and a plain least-squares fit bends towards them.
    """
    order = np.argsort(residual_s)
    cum = np.cumsum(w[order])
    centre = float(residual_s[order][np.searchsorted(cum, cum[-1] / 2)])
    dev = np.abs(residual_s - centre)
    order = np.argsort(dev)
    cum = np.cumsum(w[order])
    scale = max(1.4826 * float(dev[order][np.searchsorted(cum, cum[-1] / 2)]), 2e-9)
    u = dev / (tukey_c * scale)
    out: npt.NDArray[np.float64] = np.where(u < 1.0, np.square(1.0 - np.square(u)), 0.0)
    return out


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
                        settings: SpeedFitSettings = SPEED_FIT) -> list[Detection]:
    """Each detection placed at the speed its own arrival times give, with that speed.

    A detection whose times do not determine a speed keeps the position placed with the frame's
    assumed speed, and NaN as its speed. `focus_first`: the positions are rough (a program of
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
        if fit is None:
            out.append(replace(d, sound_speed_m_s=math.nan))
        else:
            out.append(replace(d, lateral_m=fit.lateral_m, axial_m=fit.axial_m, sound_speed_m_s=fit.speed_m_s))
    return out
