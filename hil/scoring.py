"""Scoring a recording the way `recording.md` defines it, from the recording alone.

For each valid tip, the robot's tool tip at the nearest `/tf` sample, moved into `probe` with the
`/tf_static` calibration, is the reference; displacements are each series minus its own mean over
the valid frames, and the mean absolute error per axis is the study's MAE. In simulation the
error against `/sim/truth` is reported too, without removing the mean.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from hil.recording.reader import Recording, nearest_index, read_recording

__all__ = ["read_run", "score_recording", "score_run", "write_report"]


def read_run(path: Path) -> Recording:
    """The recording's series a score needs; ValueError when it has no calibration to score against."""
    run = read_recording(path, detections=True)
    if run.probe_in_base is None:
        raise ValueError(f"{path}: no base -> probe transform on /tf_static")
    return run


def score_run(run: Recording, use_validity: bool = True) -> dict[str, Any]:
    """The study's figures; `use_validity=False` scores every detected frame instead."""
    tips = run.tips
    n = len(tips)
    keep = tips.valid if use_validity else tips.detected
    span_s = (tips.t_ns[-1] - tips.t_ns[0]) / 1e9 if n > 1 else 0.0
    out: dict[str, Any] = {
        "detector": tips.detector,
        "n_frames": int(run.n_frames),
        "n_tip_estimates": int(n),
        "n_valid": int(keep.sum()),
        "rejection_rate": round(float(1 - keep.sum() / n), 4) if n else 1.0,
        "frame_rate_hz": round((n - 1) / span_s, 3) if span_s > 0 else 0.0,
    }
    if keep.sum() >= 2:
        t = tips.t_ns[keep]
        p = tips.lateral_axial_m[keep] * 1e3
        r = run.robot_tip_in_probe_m(t)[:, [0, 2]] * 1e3
        err = np.abs((p - p.mean(0)) - (r - r.mean(0)))
        out["mae_lateral_mm"], out["mae_axial_mm"] = (round(float(e), 4) for e in err.mean(0))
        out["sd_lateral_mm"], out["sd_axial_mm"] = (round(float(e), 4) for e in err.std(0))
        if len(run.truth_t_ns):
            k = nearest_index(run.truth_t_ns, t) if len(run.truth_t_ns) > 1 else np.zeros(len(t), dtype=np.intp)
            terr = np.abs(p - run.truth_in_probe_m[k][:, [0, 2]] * 1e3)
            out["truth_mae_lateral_mm"], out["truth_mae_axial_mm"] = (round(float(e), 4) for e in terr.mean(0))
            out["truth_p95_lateral_mm"], out["truth_p95_axial_mm"] = (
                round(float(e), 4) for e in np.percentile(terr, 95, axis=0)
            )
    return out


def sound_speed_summary(run: Recording) -> dict[str, Any]:
    """What the run assumed and what it measured of the medium's speed (m/s).

    `estimated_m_s`: the speed the last valid tip was placed with (with `tracking.sound_speed:
    estimate`, the run's pooled estimate at its end); `sd_m_s` and `frames`: the spread and number
    of the valid tips' own measurements (the tracked detection's, from `/detection/detections`).
    """
    headers = np.asarray([float(i.sound_speed_m_s) for i in run.frame_info.values()], dtype=np.float64)
    headers = headers[np.isfinite(headers)]
    tips = run.tips
    own = []
    for t in tips.t_ns[tips.valid]:
        k = run.chosen.get(int(t), -1)
        found = run.detections.get(int(t), [])
        if 0 <= k < len(found):
            own.append(float(getattr(found[k], "sound_speed_m_s", math.nan)))
    measured = np.asarray(own, dtype=np.float64)
    measured = measured[np.isfinite(measured)]
    placed = tips.sound_speed_m_s[tips.valid] if len(tips.sound_speed_m_s) == len(tips) else np.zeros(0)
    placed = placed[np.isfinite(placed)]

    def r(v: float) -> float | None:
        return round(v, 2) if math.isfinite(v) else None

    return {"assumed_m_s": r(float(np.median(headers))) if headers.size else None,
            "estimated_m_s": r(float(placed[-1])) if placed.size else None,
            "sd_m_s": r(float(measured.std())) if measured.size >= 2 else None, "frames": int(measured.size)}


def score_recording(path: Path) -> dict[str, Any]:
    run = read_run(path)
    report = score_run(run)
    report["sound_speed"] = sound_speed_summary(run)
    report["without_validity"] = score_run(run, use_validity=False)
    return report


def write_report(path: Path, report: dict[str, Any]) -> None:
    path.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
