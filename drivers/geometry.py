"""Rigid transforms between the rig's frames (`base`, `tool_tip`, `probe`), in SI units.

Rig and calibration files give poses as `translation_mm` and `rotation_deg`, extrinsic x-y-z
Euler angles (rotate about the fixed x, then y, then z: R = Rz Ry Rx); the UR controller uses
rotation vectors; ROS uses quaternions (x, y, z, w). A transform keeps its rotation as a 3x3
matrix, and every conversion goes through `scipy.spatial.transform.Rotation`, so the conventions
are those of a library many others check rather than hand-written formulas.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]

EULER_SEQUENCE = "xyz"   # lower case: extrinsic (fixed axes), as the rig and calibration files give them


def _matrix(rotation: Rotation) -> FloatArray:
    return np.asarray(rotation.as_matrix(), dtype=np.float64)


def _three(values: npt.ArrayLike) -> tuple[float, float, float]:
    a, b, c = (float(v) for v in np.asarray(values, dtype=np.float64).reshape(3))
    return (a, b, c)


def rotation_from_euler_xyz_deg(rotation_deg: Sequence[float]) -> FloatArray:
    return _matrix(Rotation.from_euler(EULER_SEQUENCE, [float(a) for a in rotation_deg], degrees=True))


def euler_xyz_deg_from_rotation(rotation: FloatArray) -> tuple[float, float, float]:
    """Extrinsic x-y-z angles in degrees; at gimbal lock (y = ±90°) only x ± z is defined: z is 0, x carries it."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        angles = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_euler(EULER_SEQUENCE, degrees=True)
    return _three(angles)


def rotation_from_rotation_vector(rotvec: Sequence[float]) -> FloatArray:
    return _matrix(Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)))


def rotation_vector_from_rotation(rotation: FloatArray) -> tuple[float, float, float]:
    """The axis times the angle (radians, 0..pi), as the UR controller takes a TCP orientation."""
    return _three(Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_rotvec())


def quaternion_xyzw_from_rotation(rotation: FloatArray) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) with w >= 0, so the same rotation always gives the same four numbers."""
    q = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat(canonical=True)
    x, y, z, w = (float(v) for v in np.asarray(q, dtype=np.float64))
    return (x, y, z, w)


def quaternions_xyzw_from_rotation_vectors(rotvecs: npt.ArrayLike) -> FloatArray:
    """(n, 3) rotation vectors -> (n, 4) unit quaternions (x, y, z, w), w >= 0, in one `Rotation`.

    Why a batch: a pose stream brings 500 rotation vectors a second, and a `Rotation` per pose costs
    far more than the arithmetic.
    """
    q = Rotation.from_rotvec(np.asarray(rotvecs, dtype=np.float64).reshape(-1, 3)).as_quat(canonical=True)
    return np.asarray(q, dtype=np.float64).reshape(-1, 4)


def rotation_from_quaternion_xyzw(x: float, y: float, z: float, w: float) -> FloatArray:
    """The rotation of a quaternion (x, y, z, w); it need not be of unit length."""
    return _matrix(Rotation.from_quat([float(x), float(y), float(z), float(w)]))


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
