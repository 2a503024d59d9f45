"""hil.recording.messages: the recorded messages hold what was measured, each field its own value."""

from __future__ import annotations

import math

import pytest

from drivers.geometry import quaternion_xyzw_from_rotation, rotation_from_rotation_vector
from drivers.interfaces import PoseSample, TcpPose
from hil.recording.messages import tf_tool_tips


def test_each_pose_samples_tf_message_holds_its_own_position_orientation_and_stamp() -> None:
    poses = [PoseSample(1_500_000_123, TcpPose(0.1, -0.2, 0.3, 0.0, math.pi / 2, 0.0)),
             PoseSample(2_000_000_000, TcpPose(-0.4, 0.5, 0.6, 0.3, -0.2, 1.1))]
    messages = tf_tool_tips(poses)
    assert tf_tool_tips([]) == []
    for sample, message in zip(poses, messages, strict=True):
        (tf,) = message["transforms"]
        assert tf["header"] == {"stamp": {"sec": sample.t_ns // 10**9, "nanosec": sample.t_ns % 10**9},
                                "frame_id": "base"}
        assert tf["child_frame_id"] == "tool_tip"
        t, q = tf["transform"]["translation"], tf["transform"]["rotation"]
        assert (t["x"], t["y"], t["z"]) == sample.pose.position_m
        want = quaternion_xyzw_from_rotation(rotation_from_rotation_vector(sample.pose[3:6]))
        assert (q["x"], q["y"], q["z"], q["w"]) == pytest.approx(want, abs=1e-12)
