"""Scoring a recording the way `recording.md` defines it, from the recording alone.

For each valid tip, the robot's tool tip at the nearest `/tf` sample, moved into `probe` with the
`/tf_static` calibration, is the reference; displacements are each series minus its own mean over
the valid frames, and the mean absolute error per axis is the study's MAE. In simulation the
error against `/sim/truth` is reported too, without removing the mean.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from mcap_ros2.reader import read_ros2_messages

from drivers.geometry import RigidTransform

FloatArray = npt.NDArray[np.float64]


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


@dataclass
class RecordedRun:
    """The series a score needs, read back from one MCAP file."""

    tf_t_ns: npt.NDArray[np.int64]
    tip_in_base_m: FloatArray
    probe_in_base: RigidTransform
    tip_t_ns: npt.NDArray[np.int64]
    tip_detected: npt.NDArray[np.bool_]
    tip_valid: npt.NDArray[np.bool_]
    tip_lateral_axial_m: FloatArray
    tip_score: FloatArray
    detector: str
    truth_t_ns: npt.NDArray[np.int64]
    truth_probe_m: FloatArray
    n_frames: int
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    assumed_speed_m_s: FloatArray = field(default_factory=lambda: np.zeros(0))   # each frame's header
    tip_speed_m_s: FloatArray = field(default_factory=lambda: np.zeros(0))       # the speed each tip was placed with
    chosen_speed_m_s: dict[int, float] = field(default_factory=dict)             # stamp -> the tip detection's own


def read_run(path: Path) -> RecordedRun:
    tf_t: list[int] = []
    tf_p: list[tuple[float, float, float]] = []
    probe: RigidTransform | None = None
    tips: list[tuple[int, bool, bool, float, float, float, str, float]] = []
    truth: list[tuple[int, float, float, float]] = []
    n_frames = 0
    assumed: list[float] = []
    chosen_speed: dict[int, float] = {}
    topics = ["/tf", "/tf_static", "/tracking/tip", "/sim/truth", "/scanner/frame_info", "/detection/detections"]
    for m in read_ros2_messages(str(path), topics=topics):
        topic, msg = m.channel.topic, m.ros_msg
        if topic == "/tf":
            for tr in msg.transforms:
                if (tr.header.frame_id, tr.child_frame_id) == ("base", "tool_tip"):
                    v = tr.transform.translation
                    tf_t.append(_stamp_ns(tr.header))
                    tf_p.append((v.x, v.y, v.z))
        elif topic == "/tf_static":
            for tr in msg.transforms:
                if (tr.header.frame_id, tr.child_frame_id) == ("base", "probe"):
                    v, q = tr.transform.translation, tr.transform.rotation
                    probe = RigidTransform.from_ros(v, q)
        elif topic == "/tracking/tip":
            tips.append((_stamp_ns(msg.header), bool(msg.detected), bool(msg.valid), float(msg.lateral_m),
                         float(msg.axial_m), float(msg.score), str(msg.detector),
                         float(getattr(msg, "sound_speed_m_s", math.nan))))   # recordings before the field: NaN
        elif topic == "/sim/truth":
            truth.append((_stamp_ns(msg.header), msg.point.x, msg.point.y, msg.point.z))
        elif topic == "/scanner/frame_info":
            n_frames += 1
            assumed.append(float(msg.sound_speed_m_s))
        elif topic == "/detection/detections":
            k = int(getattr(msg, "chosen", -1))
            if 0 <= k < len(msg.detections):
                chosen_speed[_stamp_ns(msg.header)] = float(getattr(msg.detections[k], "sound_speed_m_s", math.nan))
    if probe is None:
        raise ValueError(f"{path}: no base -> probe transform on /tf_static")
    order = np.argsort(np.asarray(tf_t, dtype=np.int64), kind="stable")
    tips.sort(key=lambda x: x[0])
    truth.sort(key=lambda x: x[0])
    return RecordedRun(
        tf_t_ns=np.asarray(tf_t, dtype=np.int64)[order],
        tip_in_base_m=np.asarray(tf_p, dtype=np.float64).reshape(-1, 3)[order],
        probe_in_base=probe,
        tip_t_ns=np.asarray([t[0] for t in tips], dtype=np.int64),
        tip_detected=np.asarray([t[1] for t in tips], dtype=bool),
        tip_valid=np.asarray([t[2] for t in tips], dtype=bool),
        tip_lateral_axial_m=np.asarray([(t[3], t[4]) for t in tips], dtype=np.float64).reshape(-1, 2),
        tip_score=np.asarray([t[5] for t in tips], dtype=np.float64),
        detector=tips[0][6] if tips else "",
        truth_t_ns=np.asarray([t[0] for t in truth], dtype=np.int64),
        truth_probe_m=np.asarray([t[1:] for t in truth], dtype=np.float64).reshape(-1, 3),
        n_frames=n_frames,
        assumed_speed_m_s=np.asarray(assumed, dtype=np.float64),
        tip_speed_m_s=np.asarray([t[7] for t in tips], dtype=np.float64),
        chosen_speed_m_s=chosen_speed,
    )



def nearest_index(t_ref: npt.NDArray[np.int64], t: npt.NDArray[np.int64]) -> npt.NDArray[np.intp]:
    """Index into sorted `t_ref` of the sample nearest each of `t`."""
    i = np.clip(np.searchsorted(t_ref, t), 1, len(t_ref) - 1)
    left_closer = (t - t_ref[i - 1]) <= (t_ref[i] - t)
    return np.where(left_closer, i - 1, i)


def robot_tip_in_probe_m(run: RecordedRun, t_ns: npt.NDArray[np.int64]) -> FloatArray:
    """The robot's tool tip in `probe` at the `/tf` sample nearest each time."""
    idx = nearest_index(run.tf_t_ns, t_ns)
    return run.probe_in_base.inverse().apply(run.tip_in_base_m[idx])


def score_run(run: RecordedRun, use_validity: bool = True) -> dict[str, Any]:
    """The study's figures; `use_validity=False` scores every detected frame instead."""
    n = len(run.tip_t_ns)
    keep = run.tip_valid if use_validity else run.tip_detected
    span_s = (run.tip_t_ns[-1] - run.tip_t_ns[0]) / 1e9 if n > 1 else 0.0
    out: dict[str, Any] = {
        "detector": run.detector,
        "n_frames": int(run.n_frames),
        "n_tip_estimates": int(n),
        "n_valid": int(keep.sum()),
        "rejection_rate": round(float(1 - keep.sum() / n), 4) if n else 1.0,
        "frame_rate_hz": round((n - 1) / span_s, 3) if span_s > 0 else 0.0,
    }
    if keep.sum() >= 2:
        t = run.tip_t_ns[keep]
        p = run.tip_lateral_axial_m[keep] * 1e3
        r = robot_tip_in_probe_m(run, t)[:, [0, 2]] * 1e3
        err = np.abs((p - p.mean(0)) - (r - r.mean(0)))
        out["mae_lateral_mm"], out["mae_axial_mm"] = (round(float(e), 4) for e in err.mean(0))
        out["sd_lateral_mm"], out["sd_axial_mm"] = (round(float(e), 4) for e in err.std(0))
        if len(run.truth_t_ns):
            k = nearest_index(run.truth_t_ns, t) if len(run.truth_t_ns) > 1 else np.zeros(len(t), dtype=np.intp)
            terr = np.abs(p - run.truth_probe_m[k][:, [0, 2]] * 1e3)
            out["truth_mae_lateral_mm"], out["truth_mae_axial_mm"] = (round(float(e), 4) for e in terr.mean(0))
            out["truth_p95_lateral_mm"], out["truth_p95_axial_mm"] = (
                round(float(e), 4) for e in np.percentile(terr, 95, axis=0)
            )
    return out


def sound_speed_summary(run: RecordedRun) -> dict[str, Any]:
    """What the run assumed and what it measured of the medium's speed (m/s).

    `estimated_m_s`: the speed the last valid tip was placed with (with `tracking.sound_speed:
    estimate`, the run's pooled estimate at its end); `sd_m_s` and `frames`: the spread and number
    of the valid tips' own measurements.
    """
    finite = run.assumed_speed_m_s[np.isfinite(run.assumed_speed_m_s)]
    assumed = float(np.median(finite)) if finite.size else math.nan
    valid_t = run.tip_t_ns[run.tip_valid]
    own = np.asarray([run.chosen_speed_m_s.get(int(t), math.nan) for t in valid_t], dtype=np.float64)
    own = own[np.isfinite(own)]
    placed = run.tip_speed_m_s[run.tip_valid] if run.tip_speed_m_s.size == run.tip_valid.size else np.zeros(0)
    placed = placed[np.isfinite(placed)]

    def r(v: float) -> float | None:
        return round(v, 2) if math.isfinite(v) else None

    return {"assumed_m_s": r(assumed), "estimated_m_s": r(float(placed[-1])) if placed.size else None,
            "sd_m_s": r(float(own.std())) if own.size >= 2 else None, "frames": int(own.size)}


def score_recording(path: Path) -> dict[str, Any]:
    run = read_run(path)
    report = score_run(run)
    report["sound_speed"] = sound_speed_summary(run)
    report["without_validity"] = score_run(run, use_validity=False)
    return report


def write_report(path: Path, report: dict[str, Any]) -> None:
    path.write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
