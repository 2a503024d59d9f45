"""Reading a calibration file and deciding whether a run may use it.

The file is written by `hil calibrate`; a run refuses one made for another rig or one whose
residual is over the protocol's limit, because a wrong probe pose silently biases every score.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.geometry import RigidTransform
from hil.config import ConfigError, Protocol, Rig


@dataclass(frozen=True)
class ProbeCalibration:
    probe_in_base: RigidTransform
    source: str                      # the file, or "nominal"
    rig_name: str
    rms_residual_mm: float | None
    lag_ms: float
    raw: dict[str, Any]

    def metadata(self) -> dict[str, Any]:
        return {
            "source": self.source, "rig": self.rig_name, "rms_residual_mm": self.rms_residual_mm,
            "lag_ms": self.lag_ms, "translation_mm": list(self.probe_in_base.translation_mm()),
            "rotation_deg": list(self.probe_in_base.rotation_deg()),
        }


def nominal_calibration(rig: Rig) -> ProbeCalibration:
    pose = rig.nominal_probe_pose_in_base
    return ProbeCalibration(pose.transform(), "nominal", rig.name, None, 0.0, {})


def load_calibration(path: Path, rig: Rig, protocol: Protocol) -> ProbeCalibration:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: calibration file not found")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON (line {exc.lineno}): {exc.msg}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a JSON object")
    for key in ("rig", "probe_pose_in_base"):
        if key not in data:
            raise ConfigError(f"{path}: {key}: required field is missing")
    if data["rig"] != rig.name:
        raise ConfigError(f"{path}: rig: made for rig {data['rig']!r}, this run is on rig {rig.name!r}")
    residual = data.get("rms_residual_mm")
    if residual is not None and float(residual) > protocol.max_calibration_residual_mm:
        raise ConfigError(
            f"{path}: rms_residual_mm: {residual} mm is over the protocol's max_calibration_residual_mm "
            f"({protocol.max_calibration_residual_mm} mm); calibrate again"
        )
    pose = data["probe_pose_in_base"]
    try:
        if "matrix" in data:
            transform = RigidTransform.from_matrix(np.asarray(data["matrix"], dtype=float))
        else:
            transform = RigidTransform.from_mm_deg(pose["translation_mm"], pose["rotation_deg"])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ConfigError(f"{path}: probe_pose_in_base: needs translation_mm and rotation_deg ({exc})") from exc
    return ProbeCalibration(transform, str(path), rig.name, None if residual is None else float(residual),
                            float(data.get("lag_ms", 0.0)), data)
