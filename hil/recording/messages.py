"""Builders of the recorded messages, as plain dicts in the shape of their ROS 2 definitions."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from drivers.geometry import RigidTransform, quaternions_xyzw_from_rotation_vectors
from drivers.interfaces import ChannelFrame, LaserPulse, PoseSample
from hil.tracking.detection import Detection
from hil.tracking.tracker import TipEstimate

BASE_FRAME = "base"
TOOL_TIP_FRAME = "tool_tip"
PROBE_FRAME = "probe"


def stamp(t_ns: int) -> dict[str, int]:
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(t_ns: int, frame_id: str) -> dict[str, Any]:
    return {"stamp": stamp(t_ns), "frame_id": frame_id}


def transform_stamped(t_ns: int, parent: str, child: str, transform: RigidTransform) -> dict[str, Any]:
    return _transform_stamped(t_ns, parent, child, transform.translation_m, transform.quaternion_xyzw())


def _transform_stamped(t_ns: int, parent: str, child: str, translation_m: Iterable[float],
                       quaternion_xyzw: Iterable[float]) -> dict[str, Any]:
    tx, ty, tz = (float(v) for v in translation_m)
    qx, qy, qz, qw = (float(v) for v in quaternion_xyzw)
    return {
        "header": header(t_ns, parent),
        "child_frame_id": child,
        "transform": {
            "translation": {"x": tx, "y": ty, "z": tz},
            "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
        },
    }


def tf_tool_tips(samples: Sequence[PoseSample]) -> list[dict[str, Any]]:
    """One `/tf` message per pose sample, the tool tip in `base`.

    The quaternions of all the samples in one conversion (rotation vector to quaternion directly):
    a run records 500 poses a second, and two conversions per pose through a rotation matrix, each
    a `Rotation` of its own, cost more than everything else the pose stream needs.
    """
    if not samples:
        return []
    quats = quaternions_xyzw_from_rotation_vectors([s.pose[3:6] for s in samples])
    return [{"transforms": [_transform_stamped(s.t_ns, BASE_FRAME, TOOL_TIP_FRAME, s.pose.position_m, q)]}
            for s, q in zip(samples, quats.tolist(), strict=True)]


def tf_static_probe(t_ns: int, probe_in_base: RigidTransform) -> dict[str, Any]:
    return {"transforms": [transform_stamped(t_ns, BASE_FRAME, PROBE_FRAME, probe_in_base)]}


def channel_image(frame: ChannelFrame, pulse_t_ns: int) -> dict[str, Any]:
    samples = np.ascontiguousarray(frame.samples, dtype="<i2")
    height, width = samples.shape
    return {
        "header": header(pulse_t_ns, PROBE_FRAME),
        "height": height,
        "width": width,
        "encoding": "16SC1",
        "is_bigendian": 0,
        "step": 2 * width,
        "data": samples.tobytes(),
    }


def frame_info(frame: ChannelFrame, pulse_t_ns: int, pulse_id: int | None = None,
               pulse_paired: bool = False) -> dict[str, Any]:
    return {
        "header": header(pulse_t_ns, PROBE_FRAME),
        "frame_counter": frame.frame_counter,
        "pulse_id": frame.pulse_id if pulse_id is None else pulse_id,
        "scanner_stamp_ns": frame.t_ns,
        "fs_hz": frame.fs_hz,
        "sound_speed_m_s": frame.sound_speed_m_s,
        "element_pitch_m": frame.element_pitch_m,
        "t0_s": frame.t0_s,
        "n_samples": frame.n_samples,
        "n_channels": frame.n_channels,
        "scanner_pulse_id": frame.pulse_id,
        "pulse_paired": pulse_paired,
    }


def laser_pulse(pulse: LaserPulse) -> dict[str, Any]:
    return {
        "header": header(pulse.t_ns, "laser"),
        "pulse_id": pulse.pulse_id,
        "energy_mj": float(pulse.energy_mj) if pulse.energy_mj is not None else math.nan,
    }


def detections(t_ns: int, frame_sequence: int, detector: str, found: list[Detection],
               chosen: int = -1) -> dict[str, Any]:
    return {
        "header": header(t_ns, PROBE_FRAME),
        "frame_sequence": frame_sequence,
        "detector": detector,
        "detections": [
            {"label": d.label, "lateral_m": float(d.lateral_m), "axial_m": float(d.axial_m),
             "score": float(d.score), "amplitude": float(d.amplitude), "sound_speed_m_s": float(d.sound_speed_m_s)}
            for d in found
        ],
        "chosen": int(chosen),
    }


def tip_estimate(t_ns: int, tip: TipEstimate) -> dict[str, Any]:
    return {
        "header": header(t_ns, PROBE_FRAME), "frame_sequence": tip.frame_sequence, "detected": tip.detected,
        "valid": tip.valid, "lateral_m": float(tip.lateral_m), "axial_m": float(tip.axial_m),
        "score": float(tip.score), "amplitude": float(tip.amplitude), "detector": tip.detector,
        "sound_speed_m_s": float(tip.sound_speed_m_s),
    }


def event(t_ns: int, level: str, code: str, text: str) -> dict[str, Any]:
    return {"header": header(t_ns, ""), "level": level, "code": code, "text": text}


def point_stamped(t_ns: int, frame_id: str, xyz_m: tuple[float, float, float]) -> dict[str, Any]:
    x, y, z = (float(v) for v in xyz_m)
    return {"header": header(t_ns, frame_id), "point": {"x": x, "y": y, "z": z}}
