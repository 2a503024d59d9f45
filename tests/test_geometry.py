"""drivers.geometry: the rig's pose conventions against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.geometry import (
    RigidTransform,
    euler_xyz_deg_from_rotation,
    quaternion_xyzw_from_rotation,
    quaternions_xyzw_from_rotation_vectors,
    rotation_from_euler_xyz_deg,
    rotation_from_quaternion_xyzw,
    rotation_from_rotation_vector,
    rotation_vector_from_rotation,
)

S = math.sqrt(0.5)
RX90 = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
RY90 = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
RZ90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])


@pytest.mark.parametrize(("euler_deg", "matrix"), [
    ((90, 0, 0), RX90),
    ((0, 90, 0), RY90),
    ((0, 0, 90), RZ90),
    # extrinsic x then z: Rz @ Rx (the intrinsic reading, Rx @ Rz, is another matrix)
    ((90, 0, 90), RZ90 @ RX90),
    ((90, 90, 0), RY90 @ RX90),
    ((0, 0, 0), np.eye(3)),
])
def test_euler_angles_are_extrinsic_xyz(euler_deg, matrix):
    assert np.allclose(rotation_from_euler_xyz_deg(euler_deg), matrix, atol=1e-12)
    assert not np.allclose(RZ90 @ RX90, RX90 @ RZ90)


@pytest.mark.parametrize("euler_deg", [(10.0, -20.0, 30.0), (-170.0, 45.0, 179.0), (0.6, 2.2, -3.1)])
def test_euler_angles_come_back_from_the_matrix(euler_deg):
    assert euler_xyz_deg_from_rotation(rotation_from_euler_xyz_deg(euler_deg)) == pytest.approx(euler_deg, abs=1e-9)


@pytest.mark.parametrize(("euler_deg", "x_deg"), [((10.0, 90.0, 20.0), -10.0), ((10.0, -90.0, 20.0), 30.0)])
def test_gimbal_lock_puts_the_rest_in_x(euler_deg, x_deg):
    r = rotation_from_euler_xyz_deg(euler_deg)
    rx, ry, rz = euler_xyz_deg_from_rotation(r)
    assert (rx, ry, rz) == pytest.approx((x_deg, euler_deg[1], 0.0), abs=1e-9)   # at y = ±90° only x ∓ z counts
    assert np.allclose(rotation_from_euler_xyz_deg((rx, ry, rz)), r, atol=1e-9)


@pytest.mark.parametrize(("matrix", "quaternion"), [
    (np.eye(3), (0.0, 0.0, 0.0, 1.0)),
    (RZ90, (0.0, 0.0, S, S)),
    (RX90, (S, 0.0, 0.0, S)),
    (RZ90.T, (0.0, 0.0, -S, S)),                        # -90° about z, w kept >= 0
    (np.diag([1.0, -1.0, -1.0]), (1.0, 0.0, 0.0, 0.0)),  # 180° about x
    (RZ90 @ RX90, (0.5, 0.5, 0.5, 0.5)),                # 120° about (1, 1, 1)
])
def test_quaternions_are_xyzw_with_w_not_negative(matrix, quaternion):
    assert quaternion_xyzw_from_rotation(matrix) == pytest.approx(quaternion, abs=1e-12)
    assert np.allclose(rotation_from_quaternion_xyzw(*quaternion), matrix, atol=1e-12)


def test_a_quaternion_need_not_be_of_unit_length():
    assert np.allclose(rotation_from_quaternion_xyzw(0.0, 0.0, 2.0, 2.0), RZ90, atol=1e-12)


@pytest.mark.parametrize(("rotvec", "matrix"), [
    ((0.0, 0.0, math.pi / 2), RZ90),
    ((math.pi / 2, 0.0, 0.0), RX90),
    ((0.0, math.pi, 0.0), np.diag([-1.0, 1.0, -1.0])),   # the UR's tool pointing down
    ((0.0, 0.0, 0.0), np.eye(3)),
    ((2 * math.pi / 3 / math.sqrt(3),) * 3, RZ90 @ RX90),
])
def test_rotation_vectors_are_axis_times_angle(rotvec, matrix):
    assert np.allclose(rotation_from_rotation_vector(rotvec), matrix, atol=1e-12)
    back = rotation_vector_from_rotation(matrix)
    assert np.allclose(rotation_from_rotation_vector(back), matrix, atol=1e-12)
    assert np.linalg.norm(back) <= math.pi + 1e-12


def test_a_small_rotation_vector_comes_back_as_it_went():
    v = (1e-9, -2e-9, 3e-9)
    assert rotation_vector_from_rotation(rotation_from_rotation_vector(v)) == pytest.approx(v, rel=1e-6, abs=1e-18)


def test_transforms_compose_invert_and_map_points():
    a = RigidTransform.from_mm_deg((100.0, -50.0, 300.0), (0.0, 0.0, 90.0))
    assert a.translation_mm() == pytest.approx((100.0, -50.0, 300.0))
    assert np.allclose(a.apply([0.01, 0.0, 0.0]), [0.1, -0.04, 0.3])      # x of the child is y of the parent
    assert np.allclose(a.compose(a.inverse()).matrix(), np.eye(4), atol=1e-12)
    assert a.rotation_deg() == pytest.approx((0.0, 0.0, 90.0), abs=1e-9)
    assert a.quaternion_xyzw() == pytest.approx((0.0, 0.0, S, S))
    assert a.rotation_vector() == pytest.approx((0.0, 0.0, math.pi / 2))
    b = RigidTransform.from_rotation_vector((0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0))
    assert np.allclose(a.compose(b).rotation, RZ90 @ RX90)


def test_from_ros_reads_a_geometry_msgs_transform():
    class V:
        def __init__(self, **kw):
            self.__dict__.update(kw)

    t = RigidTransform.from_ros(V(x=0.1, y=0.2, z=0.3), V(x=0.0, y=0.0, z=S, w=S))
    assert np.allclose(t.rotation, RZ90) and np.allclose(t.translation_m, [0.1, 0.2, 0.3])


def test_a_batch_of_rotation_vectors_gives_each_ones_quaternion() -> None:
    rng = np.random.default_rng(9)
    axes = rng.standard_normal((200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rotvecs = axes * rng.uniform(0.0, np.pi, (200, 1))
    rotvecs[0] = [0.0, 0.0, 0.0]
    rotvecs[1] = [np.pi, 0.0, 0.0]                              # w = 0: the sign convention's edge
    quats = quaternions_xyzw_from_rotation_vectors(rotvecs)
    assert quats.shape == (200, 4) and np.all(quats[:, 3] >= 0)
    for rv, q in zip(rotvecs, quats, strict=True):
        one = quaternion_xyzw_from_rotation(rotation_from_rotation_vector(rv))
        # the same quaternion, or at w = 0 its negative (both have w >= 0 there)
        assert np.allclose(q, one, atol=1e-12) or (np.allclose(q, -np.asarray(one), atol=1e-12) and abs(q[3]) < 1e-12)
    assert quaternions_xyzw_from_rotation_vectors(np.zeros((0, 3))).shape == (0, 4)

