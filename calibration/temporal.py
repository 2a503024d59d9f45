"""Temporal calibration: the lag between the scanner's frame stamps and the robot's pose stamps.

While the robot moves the tip back and forth along the probe's lateral axis, the tracked
lateral position (stamped by the scanner, 10 Hz) and the robot's lateral position (stamped by
the controller, 500 Hz, moved into `probe` with the spatial calibration) are the same signal
shifted in time. The robot series is resampled at each frame stamp plus a trial lag; the lag
that maximises the normalised cross-correlation is the scanner's lag behind the robot clock
(a frame stamped s was taken at s + lag), refined below the trial step by a parabola through
the peak and its two neighbours. The motion must not be a pure line at constant speed (the
turnarounds are what pins the lag), and the trial range must stay under half its period.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = ["LagEstimate", "LagEstimationError", "estimate_lag"]


class LagEstimationError(ValueError):
    """The two series cannot give a lag (too short, no motion, peak at the edge of the range)."""


@dataclass(frozen=True)
class LagEstimate:
    lag_s: float            # add to a scanner stamp to get the robot-clock time of the frame
    correlation: float      # normalised cross-correlation at the peak (1 = identical shapes)
    n_frames: int
    rms_error_m: float      # tracked minus robot lateral position after the lag (and the mean) is removed

    @property
    def lag_ms(self) -> float:
        return self.lag_s * 1000.0


def _correlation(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = float(np.sqrt(np.dot(a, a) * np.dot(b, b)))
    return float(np.dot(a, b)) / den if den > 0 else 0.0


def estimate_lag(
    frame_t_ns: npt.ArrayLike,
    tracked_m: npt.ArrayLike,
    robot_t_ns: npt.ArrayLike,
    robot_m: npt.ArrayLike,
    *,
    max_lag_s: float = 0.5,
    step_s: float = 0.001,
    outlier_floor_m: float = 0.1e-3,
    rounds: int = 8,
) -> LagEstimate:
    """The lag (s) such that tracked(t) ≈ robot(t + lag), from the cross-correlation peak.

    A frame whose tracked position misses the robot's (at the lag found) by more than
    `outlier_floor_m` and 6 robust standard deviations (a reflection artifact chosen over the
    tip, say) is dropped and the lag solved again, for up to `rounds` rounds.
    """
    ft = np.asarray(frame_t_ns, dtype=np.int64)
    x = np.asarray(tracked_m, dtype=np.float64)
    rt = np.asarray(robot_t_ns, dtype=np.int64)
    r = np.asarray(robot_m, dtype=np.float64)
    if ft.shape != x.shape or rt.shape != r.shape or ft.ndim != 1 or rt.ndim != 1:
        raise LagEstimationError("stamps and positions must be matching 1-D arrays")
    if len(ft) < 10 or len(rt) < 10:
        raise LagEstimationError(f"{len(ft)} frames and {len(rt)} robot samples: need at least 10 of each")
    if max_lag_s <= 0 or step_s <= 0 or step_s > max_lag_s:
        raise LagEstimationError("need 0 < step_s <= max_lag_s")
    order = np.argsort(rt, kind="stable")
    rt, r = rt[order], r[order]
    if float(np.ptp(x)) <= 0 or float(np.ptp(r)) <= 0:
        raise LagEstimationError("no motion in one of the series: the lag is unobservable")
    # times relative to the first robot sample, in seconds, so float64 keeps sub-µs resolution
    t0 = int(rt[0])
    fts = (ft - t0) / 1e9
    rts = (rt - t0) / 1e9
    keep = np.ones(len(x), dtype=bool)
    for _ in range(max(rounds, 1)):
        estimate = _estimate(fts[keep], x[keep], rts, r, max_lag_s, step_s)
        fitted = np.interp(fts + estimate.lag_s, rts, r)
        err = (x - fitted) - float(np.median((x - fitted)[keep]))
        spread = 1.4826 * float(np.median(np.abs(err[keep])))
        new_keep = np.abs(err) <= max(outlier_floor_m, 6.0 * spread)
        if np.array_equal(new_keep, keep) or int(new_keep.sum()) < 10:
            break
        keep = new_keep
    return estimate


def _estimate(fts: npt.NDArray[np.float64], x: npt.NDArray[np.float64], rts: npt.NDArray[np.float64],
              r: npt.NDArray[np.float64], max_lag_s: float, step_s: float) -> LagEstimate:
    lags = np.arange(-max_lag_s, max_lag_s + step_s / 2, step_s)
    corr = np.array([_correlation(x, np.interp(fts + lag, rts, r)) for lag in lags])
    i = int(np.argmax(corr))
    if i == 0 or i == len(lags) - 1:
        raise LagEstimationError(
            f"the correlation peaks at the edge of the ±{max_lag_s * 1e3:.0f} ms range: the lag is larger, or the "
            "motion is not periodic enough"
        )
    c_m, c_0, c_p = corr[i - 1], corr[i], corr[i + 1]
    den = c_m - 2.0 * c_0 + c_p
    shift = 0.5 * (c_m - c_p) / den if den < 0 else 0.0
    lag = float(lags[i] + float(np.clip(shift, -1.0, 1.0)) * step_s)
    fitted = np.interp(fts + lag, rts, r)
    err = (x - x.mean()) - (fitted - fitted.mean())
    return LagEstimate(lag, float(_correlation(x, fitted)), len(fts), float(np.sqrt(np.mean(err * err))))
