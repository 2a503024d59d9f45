"""Scoring a recording the way `recording.md` defines it, from the recording alone.

For each valid tip, the robot's tool tip at the nearest `/tf` sample, moved into `probe` with the
`/tf_static` calibration, is the reference; displacements are each series minus its own mean over
the valid frames, and the mean absolute error per axis is the study's MAE. In simulation the
error against `/sim/truth` is reported too, without removing the mean.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from hil.recording.reader import Recording, nearest_index, read_recording

__all__ = ["read_run", "score_recording", "score_run", "write_report"]


def read_run(path: Path) -> Recording:
    """The recording's series a score needs; ValueError when it has no calibration to score against."""
    run = read_recording(path)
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


def score_recording(path: Path) -> dict[str, Any]:
    run = read_run(path)
    report = score_run(run)
    report["without_validity"] = score_run(run, use_validity=False)
    return report


def write_report(path: Path, report: dict[str, Any]) -> None:
    path.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
