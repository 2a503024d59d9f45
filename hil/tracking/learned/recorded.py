"""`hil dataset --from-recordings`: the rig's own calibrated runs as training data for the detector.

Why: in a hardware-in-the-loop rig every recorded frame already has a label. After `hil calibrate`,
the robot's tool tip at the pulse instant, moved into the probe frame with the calibration the run
used, is where the tip was; so each sweep a lab records is training data for its own bench (its
tool, holder, medium, scanner noise), which the project's forward model only approximates.

What a label is, and only what a real rig knows:
- the frame's pulse time is the header stamp of `/scanner/channel_data`; the acquisition already
  added the calibrated scanner lag (`hil.calibration`'s `lag_ms`) to the scanner's stamps before
  recording them (or took the trigger box's pulse time), so the stamp is used as it is and the
  lag is reported in the manifest, not applied a second time;
- the robot's `base` -> `tool_tip` (`/tf`, 500 Hz) is interpolated linearly to that time and moved
  into `probe` with the recording's `/tf_static` `base` -> `probe`: the label is its (lateral,
  axial);
- the medium's speed, which targets need to place the label's first arrival, is not known to a
  rig: the run's own estimate is used (the speed its valid tips were placed with at the end, as
  `report.json`'s `sound_speed.estimated_m_s`), and the header's speed is kept as the assumed one;
- `/sim/truth` is never read (a recording with it removed gives the same dataset, tested).

Frames are left out, and counted in the manifest by reason, when:
- `off_plan`: the robot was not moving as the recorded protocol planned: its tip more than
  `PLAN_TOLERANCE_M` off the planned sweep segment (in the plane, at the planned depth, within the
  sweep's length), faster than the planned speed (`SPEED_SLACK`), or after an `abort` event;
- `gap`: the recording has a gap there: no `/tf` sample within `MAX_POSE_GAP_NS` on both sides of
  the pulse, or a frame without its frame info;
- `outside_area`: the label lies outside the area the detector covers (`COVERED_LATERAL_M`,
  `COVERED_AXIAL_M`: Table I's, where the network was trained).

Only the tip is labelled (class source); nothing is known of the other waveforms (the holder, a
wall's reflection), so training treats them as described in `docs/finetune.md`: not the source
outside the label's target Gaussian, and unknown for the artifact class.

A recording is refused whole (`RecordingRefused`, naming it) before anything is written when it is
corrupt (cut short, a bad chunk CRC), has no `base` -> `probe` on `/tf_static`, used the rig's
nominal pose instead of a calibration, has no speed estimate, or was made on another rig (name or
frame geometry) than the first.

Output: the `hil dataset` format (`dataset.py`), `manifest.json` with `"variant": "recorded"` and
`"recordings"` (each source recording by name with its SHA-256, rig, seed, calibration, lag, speed
and counts), and shards that hold, beside the `Shard` fields, `frame_recording` int32 [N] (index
into `recordings`), `frame_stamp_ns` int64 [N] (the pulse stamp) and `label_elevation_m` [M].
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml
from mcap.exceptions import McapError
from mcap.reader import SeekingReader

from hil.checksums import sha256_file
from hil.config import Protocol
from hil.recording.reader import Recording, read_metadata, read_recording
from hil.tracking.learned.dataset import CLASS_SOURCE, DEFAULT_SHARD_FRAMES, FORMAT, Shard

__all__ = [
    "COVERED_AXIAL_M",
    "COVERED_LATERAL_M",
    "RECORDED_VARIANT",
    "LabelledRun",
    "RecordingRefused",
    "label_recording",
    "write_recorded_dataset",
]

RECORDED_VARIANT = "recorded"
COVERED_LATERAL_M = (-74.3e-3, 74.3e-3)    # Table I's lateral range: where the network was trained
COVERED_AXIAL_M = (20e-3, 100e-3)          # ... and its depths
MAX_POSE_GAP_NS = 10_000_000               # a pulse needs a /tf sample this near on each side (500 Hz: 2 ms)
PLAN_TOLERANCE_M = 1.0e-3                  # the tip this far off the planned segment is not moving as planned
SPEED_SLACK = 1.25                         # ... nor faster than this times the planned speed (+ 1 mm/s)
SPEED_WINDOW_NS = 20_000_000               # the tip's speed: over +- this around the pulse
EXCLUSIONS = ("off_plan", "gap", "outside_area")


class RecordingRefused(ValueError):
    """A recording that cannot give labels; the message names it."""


@dataclass
class LabelledRun:
    """One recording's kept frames and labels, and what its manifest entry says."""

    shard: Shard
    stamps_ns: npt.NDArray[np.int64]
    elevation_m: npt.NDArray[np.float64]
    entry: dict[str, Any]
    geometry: tuple[int, int, float, float] = (0, 0, 0.0, 0.0)   # samples, channels, fs_hz, pitch_m
    excluded: dict[str, int] = field(default_factory=dict)


def _check_intact(path: Path) -> None:
    """Refuse a file that is cut short or has a damaged chunk: every chunk read, every CRC checked."""
    try:
        with path.open("rb") as f:
            reader = SeekingReader(f, validate_crcs=True)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise RecordingRefused(f"{path}: corrupt recording: no summary (cut short? `hil recover` "
                                       "rewrites its complete chunks)")
            n = sum(1 for _ in reader.iter_messages())
            if n != summary.statistics.message_count:
                raise RecordingRefused(f"{path}: corrupt recording: {n} messages read, the summary "
                                       f"counts {summary.statistics.message_count}")
    except RecordingRefused:
        raise
    except (McapError, OSError, ValueError, EOFError, KeyError, IndexError) as exc:
        raise RecordingRefused(f"{path}: corrupt recording ({type(exc).__name__}: {exc})") from None
    except Exception as exc:  # zstd and struct raise their own types for a damaged chunk
        raise RecordingRefused(f"{path}: corrupt recording ({type(exc).__name__}: {exc})") from None


def _json_field(record: dict[str, str], key: str) -> Any:
    try:
        return json.loads(record[key])
    except (KeyError, json.JSONDecodeError):
        return record.get(key)


def _estimated_speed_m_s(run: Recording) -> float | None:
    """The speed the run's last valid tip was placed with: report.json's `sound_speed.estimated_m_s`."""
    tips = run.tips
    if len(tips.sound_speed_m_s) != len(tips):
        return None
    placed = tips.sound_speed_m_s[tips.valid]
    placed = placed[np.isfinite(placed)]
    return float(placed[-1]) if placed.size else None


def _interpolate(t_ref: npt.NDArray[np.int64], values: npt.NDArray[np.float64], t: npt.NDArray[np.int64]
                 ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """`values` (n, 3) at times `t`, linearly; and whether a sample lies within `MAX_POSE_GAP_NS` each side."""
    if len(t_ref) < 2:
        return np.full((len(t), 3), np.nan), np.zeros(len(t), dtype=bool)
    i = np.clip(np.searchsorted(t_ref, t, side="right"), 1, len(t_ref) - 1)
    t0, t1 = t_ref[i - 1], t_ref[i]
    ok = (t >= t0) & (t <= t1) & (t - t0 <= MAX_POSE_GAP_NS) & (t1 - t <= MAX_POSE_GAP_NS)
    w = ((t - t0) / np.maximum(t1 - t0, 1)).astype(np.float64)[:, None]
    out: npt.NDArray[np.float64] = values[i - 1] * (1.0 - w) + values[i] * w
    return out, ok


def label_recording(path: Path, progress: Callable[[str], None] | None = None) -> LabelledRun:
    """One recording's labelled frames (checks first; `RecordingRefused` names what is wrong)."""
    path = Path(path)
    if not path.is_file():
        raise RecordingRefused(f"{path}: no such recording")
    _check_intact(path)
    metadata = read_metadata(path)
    run_meta = metadata.get("hil.run")
    if not run_meta or not run_meta.get("protocol"):
        raise RecordingRefused(f"{path}: no hil.run metadata with the protocol: not a hil recording")
    try:
        protocol = Protocol.model_validate(yaml.safe_load(run_meta["protocol"]))
    except Exception as exc:
        raise RecordingRefused(f"{path}: the recorded protocol does not load: {exc}") from None
    calibration = metadata.get("hil.calibration", {})
    if progress is not None:
        progress(f"reading {path.name}")
    run = read_recording(path, channel_data=True, detections=False)
    if run.probe_in_base is None:
        raise RecordingRefused(f"{path}: no base -> probe calibration on /tf_static: its frames cannot be labelled")
    source = _json_field(calibration, "source")
    if source in (None, "nominal"):
        raise RecordingRefused(f"{path}: the run used the rig's nominal probe pose, not a calibration "
                               "(hil calibrate, then hil run --calibration FILE): its labels would be biased")
    speed = _estimated_speed_m_s(run)
    if speed is None:
        raise RecordingRefused(f"{path}: no valid tip with a speed on /tracking/tip: the run has no estimate of "
                               "the medium's speed to place the labels with")
    frames = run.channel_data
    assert frames is not None
    n_samples, n_channels = frames.shape
    t = np.asarray(frames.t_ns, dtype=np.int64)
    infos = [run.frame_info.get(int(s)) for s in t]
    has_info = np.array([i is not None for i in infos], dtype=bool)
    fs = {float(i.fs_hz) for i in infos if i is not None}
    pitch = {float(i.element_pitch_m) for i in infos if i is not None}
    if len(fs) > 1 or len(pitch) > 1:
        raise RecordingRefused(f"{path}: the frames change sampling rate or pitch within the run ({fs}, {pitch})")
    if not fs:
        raise RecordingRefused(f"{path}: no frame with its /scanner/frame_info")
    fs_hz, pitch_m = fs.pop(), pitch.pop()

    tip_base, pose_ok = _interpolate(run.tool_tip_t_ns, run.tool_tip_in_base_m, t)
    tip = run.probe_in_base.inverse().apply(tip_base).reshape(-1, 3)
    before, _ = _interpolate(run.tool_tip_t_ns, run.tool_tip_in_base_m, t - SPEED_WINDOW_NS)
    after, _ = _interpolate(run.tool_tip_t_ns, run.tool_tip_in_base_m, t + SPEED_WINDOW_NS)
    speed_m_s = np.linalg.norm(after - before, axis=1) / (2 * SPEED_WINDOW_NS / 1e9)

    sweep = protocol.sweep
    centre = np.asarray(sweep.centre_mm, dtype=np.float64) / 1000.0
    half = sweep.length_mm / 2000.0
    with np.errstate(invalid="ignore"):
        off_line = np.hypot(tip[:, 1] - centre[1], tip[:, 2] - centre[2])
        along = np.abs(tip[:, 0] - centre[0])
        on_plan = ((off_line <= PLAN_TOLERANCE_M) & (along <= half + PLAN_TOLERANCE_M)
                   & (speed_m_s <= SPEED_SLACK * sweep.speed_mm_s / 1000.0 + 1e-3))
    aborts = [e.t_ns for e in run.events if e.code == "abort"]
    if aborts:
        on_plan &= t < min(aborts)
    lat_lo, lat_hi = COVERED_LATERAL_M
    ax_lo, ax_hi = COVERED_AXIAL_M
    with np.errstate(invalid="ignore"):
        inside = (tip[:, 0] >= lat_lo) & (tip[:, 0] <= lat_hi) & (tip[:, 2] >= ax_lo) & (tip[:, 2] <= ax_hi)
    gap = ~(pose_ok & has_info)
    off_plan = ~gap & ~on_plan
    outside = ~gap & on_plan & ~inside
    keep = ~gap & on_plan & inside
    excluded = {"off_plan": int(off_plan.sum()), "gap": int(gap.sum()), "outside_area": int(outside.sum())}

    idx = np.flatnonzero(keep)
    data = np.empty((idx.size, n_samples, n_channels), dtype=np.int16)
    for row, k in enumerate(idx):
        data[row] = np.frombuffer(frames.data[k], dtype="<i2").reshape(n_samples, n_channels)
    kept_infos = [run.frame_info[int(t[k])] for k in idx]
    n = idx.size
    shard = Shard(
        channel_data=data, fs_hz=fs_hz, element_pitch_m=pitch_m,
        sound_speed_m_s=np.full(n, speed, dtype=np.float64),
        t0_s=np.array([float(i.t0_s) for i in kept_infos], dtype=np.float64),
        snr_db=np.full(n, np.nan),
        label_frame=np.arange(n, dtype=np.int32), label_class=np.full(n, CLASS_SOURCE, dtype=np.int8),
        label_lateral_m=tip[idx, 0].copy(), label_axial_m=tip[idx, 2].copy(),
        label_amplitude=np.full(n, np.nan), label_diameter_m=np.full(n, np.nan),
        assumed_sound_speed_m_s=np.array([float(i.sound_speed_m_s) for i in kept_infos], dtype=np.float64),
    )
    entry: dict[str, Any] = {
        "recording": path.name if path.name != "recording.mcap" else f"{path.parent.name}/{path.name}",
        "sha256": sha256_file(path),
        "rig_name": run_meta.get("rig_name", ""),
        "mode": run_meta.get("mode", ""),
        "seed": run_meta.get("seed", ""),
        "protocol": protocol.name,
        "detector": run_meta.get("detector", ""),
        "calibration": {k: _json_field(calibration, k) for k in calibration},
        "lag_ms": _json_field(calibration, "lag_ms"),
        "label_sound_speed_m_s": round(speed, 3),
        "frames_recorded": int(len(t)),
        "frames": int(n),
        "excluded": excluded,
    }
    return LabelledRun(shard, t[idx], tip[idx, 1].copy(), entry, (n_samples, n_channels, fs_hz, pitch_m), excluded)


def _concat(runs: list[LabelledRun]) -> tuple[Shard, npt.NDArray[np.int32], npt.NDArray[np.int64],
                                              npt.NDArray[np.float64]]:
    shards = [r.shard for r in runs]
    offsets = np.cumsum([0] + [s.n_frames for s in shards])
    assert all(s.assumed_sound_speed_m_s is not None for s in shards)
    shard = Shard(
        channel_data=np.concatenate([s.channel_data for s in shards]),
        fs_hz=shards[0].fs_hz, element_pitch_m=shards[0].element_pitch_m,
        sound_speed_m_s=np.concatenate([s.sound_speed_m_s for s in shards]),
        t0_s=np.concatenate([s.t0_s for s in shards]), snr_db=np.concatenate([s.snr_db for s in shards]),
        label_frame=np.concatenate([s.label_frame + o for s, o in zip(shards, offsets, strict=False)]).astype(np.int32),
        label_class=np.concatenate([s.label_class for s in shards]),
        label_lateral_m=np.concatenate([s.label_lateral_m for s in shards]),
        label_axial_m=np.concatenate([s.label_axial_m for s in shards]),
        label_amplitude=np.concatenate([s.label_amplitude for s in shards]),
        label_diameter_m=np.concatenate([s.label_diameter_m for s in shards]),
        assumed_sound_speed_m_s=np.concatenate([s.assumed_sound_speed_m_s for s in shards
                                                if s.assumed_sound_speed_m_s is not None]),
    )
    source = np.concatenate([np.full(r.shard.n_frames, k, dtype=np.int32) for k, r in enumerate(runs)])
    stamps = np.concatenate([r.stamps_ns for r in runs])
    elevation = np.concatenate([r.elevation_m for r in runs])
    return shard, source, stamps, elevation


def _slice(shard: Shard, lo: int, hi: int) -> Shard:
    """Frames lo..hi of a shard whose frame k has exactly label row k (a recorded shard)."""
    assert shard.assumed_sound_speed_m_s is not None
    return Shard(shard.channel_data[lo:hi], shard.fs_hz, shard.element_pitch_m, shard.sound_speed_m_s[lo:hi],
                 shard.t0_s[lo:hi], shard.snr_db[lo:hi], (shard.label_frame[lo:hi] - lo).astype(np.int32),
                 shard.label_class[lo:hi], shard.label_lateral_m[lo:hi], shard.label_axial_m[lo:hi],
                 shard.label_amplitude[lo:hi], shard.label_diameter_m[lo:hi], shard.assumed_sound_speed_m_s[lo:hi])


def write_recorded_dataset(recordings: list[Path], out: Path, shard_frames: int = DEFAULT_SHARD_FRAMES,
                           progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Label every recording, then write `out` (manifest + shards); nothing is written when one is refused."""
    if not recordings:
        raise RecordingRefused("no recording given")
    if shard_frames < 1:
        raise ValueError("shard size must be positive")
    runs: list[LabelledRun] = []
    first_rig: tuple[str, Path] | None = None
    for path in recordings:
        run = label_recording(path, progress)
        rig_name = str(run.entry["rig_name"])
        if first_rig is None:
            first_rig = (rig_name, Path(path))
        elif rig_name != first_rig[0]:
            raise RecordingRefused(f"{path}: made on rig {rig_name!r}, {first_rig[1]} on rig {first_rig[0]!r}: "
                                   "one dataset holds one rig's recordings")
        if runs and run.geometry != runs[0].geometry:
            raise RecordingRefused(f"{path}: frames of {run.geometry} (samples, channels, fs_hz, pitch_m), "
                                   f"{recordings[0]} has {runs[0].geometry}: another scanner setup")
        runs.append(run)
    if sum(r.shard.n_frames for r in runs) == 0:
        raise RecordingRefused(f"{', '.join(map(str, recordings))}: no frame could be labelled "
                               f"(excluded: {[r.excluded for r in runs]})")
    whole, source, stamps, elevation = _concat(runs)
    out.mkdir(parents=True, exist_ok=True)
    names: list[str] = []
    for index, lo in enumerate(range(0, whole.n_frames, shard_frames)):
        hi = min(lo + shard_frames, whole.n_frames)
        name = f"shard-{index:05d}.npz"
        with (out / name).open("wb") as fh:
            np.savez(fh, **asdict(_slice(whole, lo, hi)), frame_recording=source[lo:hi],
                     frame_stamp_ns=stamps[lo:hi], label_elevation_m=elevation[lo:hi])
        names.append(name)
    n_samples, n_channels, fs_hz, pitch_m = runs[0].geometry
    totals = {k: sum(r.excluded[k] for r in runs) for k in EXCLUSIONS}
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "variant": RECORDED_VARIANT,
        "source": "recordings",
        "frames": int(whole.n_frames),
        "shard_frames": shard_frames,
        "shards": names,
        "rig_name": first_rig[0] if first_rig else "",
        "excluded": totals,
        "labels": {"class": "source (the robot's tool tip; nothing else is labelled)",
                   "position": "base -> tool_tip (/tf) at the pulse stamp, linear, in probe via /tf_static",
                   "sound_speed": "the run's estimate (the speed its last valid tip was placed with)",
                   "covered_lateral_m": list(COVERED_LATERAL_M), "covered_axial_m": list(COVERED_AXIAL_M),
                   "plan_tolerance_m": PLAN_TOLERANCE_M, "max_pose_gap_ns": MAX_POSE_GAP_NS},
        "recordings": [r.entry for r in runs],
        "geometry": {"n_elements": n_channels, "pitch_m": pitch_m, "fs_hz": fs_hz, "n_samples": n_samples},
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
