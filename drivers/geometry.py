"""Rigid transforms between the rig's frames (`base`, `tool_tip`, `probe`), in SI units.

Rig and calibration files give poses as `translation_mm` and `rotation_deg`, extrinsic x-y-z
Euler angles (rotate about the fixed x, then y, then z: R = Rz Ry Rx); the UR controller uses
rotation vectors; ROS uses quaternions. All three convert through the 3x3 matrix here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def rotation_from_euler_xyz_deg(rotation_deg: Sequence[float]) -> FloatArray:
    rx, ry, rz = (math.radians(float(a)) for a in rotation_deg)
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    r_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    r_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return np.asarray(r_z @ r_y @ r_x, dtype=np.float64)


def euler_xyz_deg_from_rotation(rotation: FloatArray) -> tuple[float, float, float]:
    r = np.asarray(rotation, dtype=np.float64)
    sy = -r[2, 0]
    ry = math.asin(max(-1.0, min(1.0, sy)))
    if abs(sy) < 1 - 1e-9:
        rx = math.atan2(r[2, 1], r[2, 2])
        rz = math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: put everything in rz
        rx = 0.0
        rz = math.atan2(-r[0, 1], r[1, 1])
    return (math.degrees(rx), math.degrees(ry), math.degrees(rz))


def rotation_from_rotation_vector(rotvec: Sequence[float]) -> FloatArray:
    v = np.asarray(rotvec, dtype=np.float64)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.asarray(np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx), dtype=np.float64)


def quaternion_xyzw_from_rotation(rotation: FloatArray) -> tuple[float, float, float, float]:
    r = np.asarray(rotation, dtype=np.float64)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    if w < 0:
        x, y, z, w = -x, -y, -z, -w
    return (float(x), float(y), float(z), float(w))


def rotation_from_quaternion_xyzw(x: float, y: float, z: float, w: float) -> FloatArray:
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ], dtype=np.float64)


def rotation_vector_from_rotation(rotation: FloatArray) -> tuple[float, float, float]:
    x, y, z, w = quaternion_xyzw_from_rotation(rotation)
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return (0.0, 0.0, 0.0)
    angle = 2.0 * math.atan2(s, w)
    return (x / s * angle, y / s * angle, z / s * angle)


@dataclass(frozen=True)
class RigidTransform:
    """`child` expressed in `parent`: p_parent = rotation @ p_child + translation_m."""

    rotation: FloatArray
    translation_m: FloatArray

    @staticmethod
    def identity() -> RigidTransform:
        return RigidTransform(np.eye(3), np.zeros(3))

    @staticmethod
    def from_mm_deg(translation_mm: Sequence[float], rotation_deg: Sequence[float]) -> RigidTransform:
        return RigidTransform(
            rotation_from_euler_xyz_deg(rotation_deg), np.asarray(translation_mm, dtype=np.float64) / 1000.0
        )

    @staticmethod
    def from_rotation_vector(translation_m: Sequence[float], rotvec: Sequence[float]) -> RigidTransform:
        return RigidTransform(rotation_from_rotation_vector(rotvec), np.asarray(translation_m, dtype=np.float64))

    @staticmethod
    def from_ros(translation: object, rotation: object) -> RigidTransform:
        """From a ROS `geometry_msgs/Transform`'s translation (x, y, z) and rotation quaternion."""
        t, q = translation, rotation
        return RigidTransform(
            rotation_from_quaternion_xyzw(q.x, q.y, q.z, q.w),  # type: ignore[attr-defined]
            np.array([t.x, t.y, t.z], dtype=np.float64),  # type: ignore[attr-defined]
        )

    @staticmethod
    def from_matrix(matrix: npt.ArrayLike) -> RigidTransform:
        m = np.asarray(matrix, dtype=np.float64)
        return RigidTransform(m[:3, :3].copy(), m[:3, 3].copy())

    def matrix(self) -> FloatArray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation_m
        return m

    def translation_mm(self) -> tuple[float, float, float]:
        x, y, z = (float(v) * 1000.0 for v in self.translation_m)
        return (x, y, z)

    def rotation_deg(self) -> tuple[float, float, float]:
        return euler_xyz_deg_from_rotation(self.rotation)

    def quaternion_xyzw(self) -> tuple[float, float, float, float]:
        return quaternion_xyzw_from_rotation(self.rotation)

    def rotation_vector(self) -> tuple[float, float, float]:
        return rotation_vector_from_rotation(self.rotation)

    def inverse(self) -> RigidTransform:
        r_t = self.rotation.T
        return RigidTransform(r_t, -(r_t @ self.translation_m))

    def compose(self, other: RigidTransform) -> RigidTransform:
        """self ∘ other: maps other's child frame into self's parent frame."""
        return RigidTransform(self.rotation @ other.rotation, self.rotation @ other.translation_m + self.translation_m)

    def apply(self, points_m: npt.ArrayLike) -> FloatArray:
        """Map points (shape (3,) or (n, 3)) from the child frame into the parent frame."""
        p = np.asarray(points_m, dtype=np.float64)
        return np.asarray(p @ self.rotation.T + self.translation_m, dtype=np.float64)
