"""Spatial calibration: where the probe sits in `base`, from matched tip positions.

The robot reports the tool tip in `base`; the detector localises it in the probe's image plane,
(lateral, axial) with elevation 0 by construction. The rigid transform p_base = R p_probe + t
that best maps the localised points onto the robot's is the least-squares (Kabsch) solution: the
SVD of the cross-covariance of the centred point sets, with the sign of the smallest singular
direction fixed so that R is a rotation, never a reflection. Points in one plane are enough (the
plane's normal follows from two in-plane directions), points on one line are not.

The detector sees only the image plane, so the elevation of a point is not measured but made
zero: the robot searches along the elevation direction for the offset where the tip's signal
amplitude peaks (the elevation beam profile is close to a Gaussian, so log amplitude is a
parabola in the offset), and only the tip at that offset is paired with a localisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers.geometry import RigidTransform

FloatArray = npt.NDArray[np.float64]

__all__ = [
    "DegeneratePointSet",
    "ElevationFitError",
    "RigidFit",
    "fit_elevation_peak",
    "pose_difference",
    "solve_rigid",
    "solve_rigid_robust",
]

MIN_POINTS = 3
# A point set is collinear when its second principal extent is below this fraction of the first
# (or below 10 µm): the rotation about that line is then unobservable.
COLLINEAR_RATIO = 1e-3
COLLINEAR_ABS_M = 1e-5


class DegeneratePointSet(ValueError):
    """The points cannot determine a rigid transform (too few, mismatched, or on one line)."""


class ElevationFitError(ValueError):
    """The amplitude profile of an elevation search has no usable peak."""


@dataclass(frozen=True)
class RigidFit:
    """The solved `probe` in `base`, and how well it maps the probe points onto the base points."""

    probe_in_base: RigidTransform
    residuals_m: FloatArray          # per used point: |R p_probe + t - p_base|
    inliers: npt.NDArray[np.bool_]   # over the points given; all True without outlier rejection

    @property
    def n_points(self) -> int:
        return int(self.inliers.sum())

    @property
    def rms_residual_mm(self) -> float:
        return float(math.sqrt(float(np.mean(np.square(self.residuals_m))))) * 1000.0

    @property
    def max_residual_mm(self) -> float:
        return float(np.max(self.residuals_m)) * 1000.0


def _as_points(name: str, points: npt.ArrayLike) -> FloatArray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise DegeneratePointSet(f"{name}: expected an (n, 3) array of points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise DegeneratePointSet(f"{name}: points must be finite")
    return p


def check_point_set(name: str, points: FloatArray) -> None:
    """Refuse fewer than 3 points, or points that all lie on one line (or on one point)."""
    if len(points) < MIN_POINTS:
        raise DegeneratePointSet(
            f"{name}: {len(points)} point(s); a rigid transform needs at least {MIN_POINTS} non-collinear points"
        )
    centred = points - points.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] < COLLINEAR_ABS_M:
        raise DegeneratePointSet(f"{name}: all {len(points)} points coincide; the pattern must span a plane")
    if s[1] < max(COLLINEAR_RATIO * s[0], COLLINEAR_ABS_M):
        raise DegeneratePointSet(
            f"{name}: the {len(points)} points are collinear (spread across the line "
            f"{s[1] / math.sqrt(len(points)) * 1e3:.4f} mm vs {s[0] / math.sqrt(len(points)) * 1e3:.2f} mm along it); "
            "the rotation about that line is unobservable: the pattern must span a plane"
        )


def solve_rigid(base_points_m: npt.ArrayLike, probe_points_m: npt.ArrayLike) -> RigidFit:
    """Least-squares `probe` in `base` from matched points: base ≈ R @ probe + t (Kabsch, SVD)."""
    base = _as_points("base points", base_points_m)
    probe = _as_points("probe points", probe_points_m)
    if len(base) != len(probe):
        raise DegeneratePointSet(f"{len(base)} base points but {len(probe)} probe points: they must be matched pairs")
    check_point_set("base points", base)
    check_point_set("probe points", probe)
    cb, cp = base.mean(axis=0), probe.mean(axis=0)
    h = (probe - cp).T @ (base - cb)
    u, _s, vt = np.linalg.svd(h)
    d = 1.0 if np.linalg.det(vt.T @ u.T) >= 0 else -1.0
    rotation = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    translation = cb - rotation @ cp
    transform = RigidTransform(np.asarray(rotation, dtype=np.float64), np.asarray(translation, dtype=np.float64))
    residuals = np.linalg.norm(transform.apply(probe) - base, axis=1)
    return RigidFit(transform, residuals, np.ones(len(base), dtype=bool))


def solve_rigid_robust(
    base_points_m: npt.ArrayLike,
    probe_points_m: npt.ArrayLike,
    *,
    k_sigma: float = 3.5,
    floor_mm: float = 0.1,
    max_rejected_fraction: float = 0.3,
) -> RigidFit:
    """`solve_rigid` with iterative outlier rejection.

    Each round drops the single worst point if its residual exceeds both `floor_mm` and
    `k_sigma` robust standard deviations (1.4826 x the median residual) of the others, then
    solves again; at most `max_rejected_fraction` of the points are dropped, and never so many
    that fewer than 4 remain.
    """
    base = _as_points("base points", base_points_m)
    probe = _as_points("probe points", probe_points_m)
    fit = solve_rigid(base, probe)
    keep = np.ones(len(base), dtype=bool)
    max_drop = min(int(max_rejected_fraction * len(base)), max(len(base) - 4, 0))
    while int((~keep).sum()) < max_drop:
        worst = int(np.argmax(fit.residuals_m))
        others = np.delete(fit.residuals_m, worst)
        sigma = 1.4826 * float(np.median(others))
        limit = max(floor_mm / 1000.0, k_sigma * sigma)
        if fit.residuals_m[worst] <= limit:
            break
        index = np.flatnonzero(keep)[worst]
        trial = keep.copy()
        trial[index] = False
        try:
            refit = solve_rigid(base[trial], probe[trial])
        except DegeneratePointSet:
            break
        keep, fit = trial, refit
    return RigidFit(fit.probe_in_base, fit.residuals_m, keep)


def pose_difference(estimate: RigidTransform, reference: RigidTransform) -> dict[str, float]:
    """`estimate` seen from `reference`'s probe frame, per probe axis (mm and degrees).

    translation: where the estimated probe origin lies in the reference probe frame; rotation:
    the components of the rotation vector of reference⁻¹ ∘ estimate about the reference's
    lateral (x), elevation (y) and axial (z) axes. About elevation is the in-plane rotation;
    about lateral and axial tilt the image plane (out-of-plane).
    """
    delta = reference.inverse().compose(estimate)
    tx, ty, tz = delta.translation_mm()
    rx, ry, rz = (math.degrees(v) for v in delta.rotation_vector())
    return {
        "lateral_mm": tx, "elevation_mm": ty, "axial_mm": tz,
        "about_lateral_deg": rx, "about_elevation_deg": ry, "about_axial_deg": rz,
    }


def fit_elevation_peak(offsets_m: npt.ArrayLike, amplitudes: npt.ArrayLike, min_fraction: float = 0.15) -> float:
    """The offset where a Gaussian amplitude profile peaks: a parabola fitted to log amplitude.

    Uses the samples above `min_fraction` of the largest (the tails sink into the noise floor on
    a real probe), weighted by amplitude. Refuses a profile whose maximum sits at the edge of
    the scanned range (the peak lies outside it), or with fewer than 3 usable samples.
    """
    o = np.asarray(offsets_m, dtype=np.float64)
    a = np.asarray(amplitudes, dtype=np.float64)
    if o.shape != a.shape or o.ndim != 1:
        raise ElevationFitError("offsets and amplitudes must be matching 1-D arrays")
    order = np.argsort(o)
    o, a = o[order], a[order]
    ok = np.isfinite(a) & (a > 0)
    if not ok.any():
        raise ElevationFitError("no signal at any elevation offset")
    top = float(a[ok].max())
    i_top = int(np.flatnonzero(ok & (a == top))[0])
    if i_top in (0, len(o) - 1):
        raise ElevationFitError(
            f"the amplitude peaks at the edge of the scanned range ({o[i_top] * 1e3:+.2f} mm): the image plane is "
            "outside it"
        )
    use = ok & (a >= min_fraction * top)
    if int(use.sum()) < 3:
        # a very narrow beam: the top sample and its two neighbours
        use = np.zeros_like(ok)
        use[i_top - 1 : i_top + 2] = True
        use &= ok
        if int(use.sum()) < 3:
            raise ElevationFitError("fewer than 3 samples with signal around the peak")
    x, y, w = o[use], np.log(a[use]), a[use] / top
    scale = float(np.ptp(x)) or 1.0
    xc = (x - o[i_top]) / scale
    c2, c1, _c0 = np.polyfit(xc, y, 2, w=w)
    if not c2 < 0:
        raise ElevationFitError("the amplitude profile is not peaked (the fitted parabola opens upwards)")
    peak = float(o[i_top] + scale * (-c1 / (2.0 * c2)))
    lo, hi = float(o[use].min()), float(o[use].max())
    if not lo <= peak <= hi:
        raise ElevationFitError(f"the fitted peak ({peak * 1e3:+.2f} mm) lies outside the samples used")
    return peak
