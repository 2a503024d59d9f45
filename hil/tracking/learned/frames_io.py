"""`hil detect`: frames recorded anywhere, in one .npz, through a detector and the selection rule.

Input (`FRAMES.npz`): `channel_data` [N, samples, channels] int16 or float32 (row = time sample,
column = element; element i at lateral (i - (channels - 1) / 2) * pitch, depth 0; any number of
samples), `fs_hz` (scalar), `sound_speed_m_s` (scalar or [N]), `element_pitch_m` (scalar),
optional `t0_s` (scalar or [N]: time of sample 0 after the pulse; default 0).

Output (`DETECTIONS.jsonl`), one line per frame:
{"frame": i, "detections": [{"label", "lateral_mm", "axial_mm", "score", "amplitude", "sound_speed_m_s"}, ...],
 "tip": {"lateral_mm", "axial_mm", "score", "amplitude", "sound_speed_m_s"} | null}, `tip` being the selection
result (0.4 score + 0.6 amplitude; score alone at amplitude 0) of that frame alone. `sound_speed_m_s`
is the medium's speed the detection's own arrival times gave (null where they gave none), and the
position is placed with it; the frames' `sound_speed_m_s` is the scanner's assumed speed.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.interfaces import ChannelFrame
from hil.config import ConfigError, SelectionSpec
from hil.tracking.detection import Detection
from hil.tracking.selection import select_tip

__all__ = ["FramesFile", "detect_file", "detections_json", "load_frames_file"]


@dataclass(frozen=True)
class FramesFile:
    channel_data: npt.NDArray[Any]
    fs_hz: float
    sound_speed_m_s: npt.NDArray[np.float64]     # [N]
    element_pitch_m: float
    t0_s: npt.NDArray[np.float64]                # [N]

    @property
    def n_frames(self) -> int:
        return int(self.channel_data.shape[0])

    def frames(self) -> Iterator[ChannelFrame]:
        for i in range(self.n_frames):
            yield ChannelFrame(self.channel_data[i], self.fs_hz, float(self.sound_speed_m_s[i]),
                               self.element_pitch_m, float(self.t0_s[i]), i, i, 0)


def _scalar(path: Path, z: Any, key: str) -> float:
    a = np.asarray(z[key])
    if a.size != 1 or not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{path}: field {key!r} must be a number, got shape {a.shape} dtype {a.dtype}")
    v = float(a.reshape(-1)[0])
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{path}: field {key!r} must be positive and finite, got {v}")
    return v


def _per_frame(path: Path, z: Any, key: str, n: int, default: float | None, positive: bool) -> npt.NDArray[np.float64]:
    if key not in z:
        if default is None:
            raise ValueError(f"{path}: missing field {key!r}")
        return np.full(n, default)
    a = np.asarray(z[key])
    if not np.issubdtype(a.dtype, np.number) or a.size not in (1, n) or (a.ndim > 1 and a.size != 1):
        raise ValueError(f"{path}: field {key!r} must be a number or an array of {n} (one per frame), "
                         f"got shape {a.shape} dtype {a.dtype}")
    v = np.broadcast_to(a.astype(np.float64).reshape(-1), (n,)).copy()
    if not np.all(np.isfinite(v)) or (positive and np.any(v <= 0)):
        raise ValueError(f"{path}: field {key!r} must be finite{' and positive' if positive else ''}")
    return v


def load_frames_file(path: Path) -> FramesFile:
    """Read and check FRAMES.npz; ValueError naming the file and the field on anything wrong."""
    if not path.is_file():
        raise ValueError(f"{path}: file not found")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not an .npz archive (numpy.savez writes one)")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{path}: not a readable .npz ({exc})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not an .npz archive (a single array?)")
    with z:
        try:
            if "channel_data" not in z:
                raise ValueError(f"{path}: missing field 'channel_data'")
            data = z["channel_data"]
            if data.ndim != 3 or 0 in data.shape:
                raise ValueError(f"{path}: field 'channel_data' must be [N, samples, channels], got shape {data.shape}")
            if data.dtype == np.int16:
                pass
            elif data.dtype == np.float32:
                if not np.all(np.isfinite(data)):
                    raise ValueError(f"{path}: field 'channel_data' holds NaN or infinite values")
            else:
                raise ValueError(f"{path}: field 'channel_data' must be int16 or float32, got {data.dtype}")
            for key in ("fs_hz", "element_pitch_m"):
                if key not in z:
                    raise ValueError(f"{path}: missing field {key!r}")
            n = int(data.shape[0])
            return FramesFile(data, _scalar(path, z, "fs_hz"), _per_frame(path, z, "sound_speed_m_s", n, None, True),
                              _scalar(path, z, "element_pitch_m"), _per_frame(path, z, "t0_s", n, 0.0, False))
        except (zipfile.BadZipFile, OSError, EOFError) as exc:
            raise ValueError(f"{path}: corrupt .npz ({exc})") from None


def _det_json(d: Detection) -> dict[str, Any]:
    return {"label": d.label, "lateral_mm": round(1e3 * d.lateral_m, 4), "axial_mm": round(1e3 * d.axial_m, 4),
            "score": round(d.score, 5), "amplitude": round(d.amplitude, 5),
            "sound_speed_m_s": round(d.sound_speed_m_s, 2) if math.isfinite(d.sound_speed_m_s) else None}


def detections_json(frame_index: int, found: list[Detection], spec: SelectionSpec | None = None) -> dict[str, Any]:
    """One output line's object."""
    tip = select_tip(found, spec or SelectionSpec())
    tip_json = None
    if tip is not None:
        tip_json = {k: v for k, v in _det_json(tip).items() if k != "label"}
    return {"frame": frame_index, "detections": [_det_json(d) for d in found], "tip": tip_json}


def detect_file(frames_path: Path, out: Path, detector_name: str, precision: str = "auto",
                tip_lit_length_m: float = 0.0) -> int:
    """Run `detector_name` on every frame of `frames_path`, write JSON lines to `out`; frame count.

    `precision`: the learned network's arithmetic; `tip_lit_length_m`: the tool's (both
    `registry.make_detector`)."""
    from hil.tracking.learned.detector import LearnedDetector
    from hil.tracking.registry import make_detector

    ff = load_frames_file(frames_path)
    try:
        detector = make_detector(detector_name, precision=precision, tip_lit_length_m=tip_lit_length_m)
    except ConfigError as exc:
        raise ValueError(f"--detector: {exc}") from None
    inner = getattr(detector, "inner", detector)
    if isinstance(inner, LearnedDetector) and ff.channel_data.shape[2] != inner.config.n_channels:
        raise ValueError(f"{frames_path}: field 'channel_data' has {ff.channel_data.shape[2]} channels; detector "
                         f"{detector_name!r} was trained on {inner.config.n_channels}")
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w") as fh:
        for i, frame in enumerate(ff.frames()):
            fh.write(json.dumps(detections_json(i, detector.detect(frame))) + "\n")
    return ff.n_frames
