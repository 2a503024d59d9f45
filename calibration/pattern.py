"""The calibration pattern and the measurements made along it, independent of any rig.

Positions are in the probe frame (m). The procedure that moves the robot along the pattern and
localises the tip lives in `hil.calibration_procedure`; what it asks of this module is where to
go (`search_points`, `grid_points`), where the image plane should be next (`predict_offset`), how
to search along elevation until the amplitude peak is bracketed (`find_image_plane`, given a
function that measures the amplitude at a set of offsets) and how bright the tip is in a frame
(`coherent_amplitude`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.signal import hilbert

from calibration.spatial import ElevationFitError, RigidFit, fit_elevation_peak, pose_difference
from calibration.temporal import LagEstimate
from drivers.geometry import RigidTransform
from drivers.interfaces import ChannelFrame

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "CalibrationResult", "CalibrationSpec", "ElevationPeak", "PointMeasurement", "coherent_amplitude",
    "find_image_plane", "grid_points", "predict_offset", "search_points",
]


@dataclass(frozen=True)
class CalibrationSpec:
    """The pattern and its timing. Positions are in the probe frame (mm), relative to the sweep centre."""

    grid_lateral_fractions: tuple[float, ...] = (-1.0, -0.5, 0.0, 0.5, 1.0)   # of half the sweep length
    grid_axial_offsets_mm: tuple[float, ...] = (-10.0, 0.0, 10.0)
    search_lateral_fractions: tuple[float, ...] = (-0.8, 0.0, 0.8)
    search_axial_offsets_mm: tuple[float, ...] = (-8.0, 8.0)
    coarse_half_range_mm: float = 6.0
    coarse_step_mm: float = 1.0
    coarse_frames: int = 2
    max_elevation_offset_mm: float = 15.0        # how far a search may wander from the nominal plane
    fine_half_range_mm: float = 1.5
    fine_step_mm: float = 0.5
    fine_frames: int = 4
    dwell_frames: int = 6
    min_frames: int = 3                           # accepted frames a point needs
    periodic_amplitude_mm: float = 10.0
    periodic_speed_mm_s: float = 20.0
    periodic_accel_mm_s2: float = 200.0
    periodic_cycles: int = 3
    periodic_lead_in_s: float = 0.3
    max_lag_ms: float = 500.0


@dataclass(frozen=True)
class PointMeasurement:
    kind: str                   # "search" (in the plane by the elevation peak) or "grid"
    base_m: FloatArray          # the robot's tool tip (base)
    probe_m: FloatArray         # the localised tip: (lateral, 0, axial)
    n_frames: int               # frames accepted of those taken
    n_taken: int
    spread_mm: float            # rms scatter of the accepted localisations
    elevation_offset_mm: float | None = None   # search points: the peak, along the nominal elevation axis


@dataclass
class CalibrationResult:
    fit: RigidFit
    points: list[PointMeasurement]
    lag: LagEstimate | None
    nominal: RigidTransform
    searches_failed: list[str] = field(default_factory=list)

    @property
    def probe_in_base(self) -> RigidTransform:
        return self.fit.probe_in_base

    def misalignment(self) -> dict[str, float]:
        return pose_difference(self.fit.probe_in_base, self.nominal)


def _pattern(centre_m: tuple[float, float], sweep_length_m: float, lateral_fractions: Sequence[float],
             axial_offsets_mm: Sequence[float]) -> list[tuple[float, float]]:
    cx, cz = centre_m
    h = sweep_length_m / 2.0
    return [(cx + f * h, max(cz + dz / 1000.0, 0.01)) for dz in axial_offsets_mm for f in lateral_fractions]


def search_points(centre_m: tuple[float, float], sweep_length_m: float,
                  spec: CalibrationSpec) -> list[tuple[float, float]]:
    """(lateral, axial) of the elevation searches, spread over the sweep region around (lateral, axial) `centre_m`."""
    return _pattern(centre_m, sweep_length_m, spec.search_lateral_fractions, spec.search_axial_offsets_mm)


def grid_points(centre_m: tuple[float, float], sweep_length_m: float,
                spec: CalibrationSpec) -> list[tuple[float, float]]:
    """(lateral, axial) of the in-plane grid: the sweep's length, and around its depth."""
    return _pattern(centre_m, sweep_length_m, spec.grid_lateral_fractions, spec.grid_axial_offsets_mm)


def predict_offset(found: Sequence[tuple[float, float, float]], lateral: float, axial: float) -> float:
    """Where the image plane should be at (lateral, axial), from the (lateral, axial, offset) found so far."""
    if not found:
        return 0.0
    f = np.array(found)
    if len(f) >= 3:
        design = np.column_stack([np.ones(len(f)), f[:, 0], f[:, 1]])
        if np.linalg.matrix_rank(design) == 3:
            coef, *_ = np.linalg.lstsq(design, f[:, 2], rcond=None)
            return float(coef[0] + coef[1] * lateral + coef[2] * axial)
    return float(f[:, 2].mean())


@dataclass(frozen=True)
class ElevationPeak:
    offset_m: float             # the fine fit: where the image plane is, along the nominal elevation axis
    coarse_offset_m: float


ProfileFn = Callable[[FloatArray, int], FloatArray]
"""Mean tip amplitude at each elevation offset (m), over so many frames each; 0 where nothing was seen."""


def find_image_plane(profile: ProfileFn, predicted_m: float, spec: CalibrationSpec) -> ElevationPeak:
    """A coarse scan, widened towards the peak until the peak lies inside it, then a fine one around it.

    Raises `ElevationFitError` when no peak is found within `max_elevation_offset_mm`.
    """
    s = spec
    limit = s.max_elevation_offset_mm / 1000.0
    half, step = s.coarse_half_range_mm / 1000.0, s.coarse_step_mm / 1000.0
    centre = float(np.clip(predicted_m, -limit + half, limit - half))
    offsets: list[float] = []
    amps: list[float] = []
    while True:
        todo = [o for o in np.arange(centre - half, centre + half + step / 2, step)
                if abs(o) <= limit + 1e-9 and not any(abs(o - q) < step / 4 for q in offsets)]
        if todo:
            offsets += [float(o) for o in todo]
            amps += list(profile(np.array(todo), s.coarse_frames))
        o_arr, a_arr = np.array(offsets), np.array(amps)
        top = float(o_arr[int(np.argmax(a_arr))])
        if a_arr.max() > 0 and top - o_arr.min() >= step / 2 and o_arr.max() - top >= step / 2:
            break
        if a_arr.max() <= 0 or not todo:
            raise ElevationFitError(f"no amplitude peak within ±{s.max_elevation_offset_mm} mm of the nominal plane")
        centre = float(np.clip(top, -limit + half, limit - half))
    coarse = fit_elevation_peak(o_arr, a_arr)
    fh, fs = s.fine_half_range_mm / 1000.0, s.fine_step_mm / 1000.0
    fine_offsets = np.clip(np.arange(coarse - fh, coarse + fh + fs / 2, fs), -limit, limit)
    peak = fit_elevation_peak(fine_offsets, profile(fine_offsets, s.fine_frames))
    return ElevationPeak(peak, coarse)


def coherent_amplitude(frame: ChannelFrame, lateral_m: float, axial_m: float, half_window_m: float = 1.5e-3) -> float:
    """The tip's signal strength, in ADC counts: the largest envelope of the delay-and-sum trace
    along the one-way arrival curve of (lateral, axial), over a window covering both edge pulses.

    Unlike the tracker's amplitude (relative to the frame's brightest envelope, so always near 1
    for a lone tip) this is absolute, and coherent over the aperture, so noise averages down.
    """
    samples = frame.samples.astype(np.float64)
    n_s, n_ch = samples.shape
    analytic = hilbert(samples, axis=0)
    xe = (np.arange(n_ch) - (n_ch - 1) / 2) * frame.element_pitch_m
    arrival = (np.hypot(lateral_m - xe, axial_m) / frame.sound_speed_m_s - frame.t0_s) * frame.fs_hz
    half = max(1, math.ceil(half_window_m / frame.sound_speed_m_s * frame.fs_hz))
    idx = arrival[None, :] + np.arange(-half, half + 1)[:, None]
    i0 = np.floor(idx).astype(np.int64)
    inside = (i0 >= 0) & (i0 < n_s - 1)
    i0 = np.clip(i0, 0, n_s - 2)
    frac = idx - i0
    cols = np.arange(n_ch)[None, :]
    trace = (analytic[i0, cols] * (1 - frac) + analytic[i0 + 1, cols] * frac) * inside
    return float(np.abs(trace.sum(axis=1)).max())
