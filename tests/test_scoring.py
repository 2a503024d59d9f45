"""hil.scoring on series made by hand: what the study's MAE is, and what it is not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.geometry import RigidTransform
from hil.recording.reader import Recording, TipSeries
from hil.scoring import score_run


def _recording(tracked_mm: np.ndarray, robot_mm: np.ndarray, valid: np.ndarray,
               truth_mm: np.ndarray | None = None) -> Recording:
    """Tips at 10 Hz; the robot at 500 Hz holding each frame's position; the probe frame = base."""
    n = len(tracked_mm)
    t = np.arange(n, dtype=np.int64) * 100_000_000
    tf_t = np.arange(n * 50, dtype=np.int64) * 2_000_000
    robot_xyz = np.zeros((n * 50, 3))
    robot_xyz[:, 0] = np.repeat(robot_mm[:, 0], 50) / 1e3
    robot_xyz[:, 2] = np.repeat(robot_mm[:, 1], 50) / 1e3
    tips = TipSeries(t, np.arange(n, dtype=np.int64), np.ones(n, bool), valid, tracked_mm[:, 0] / 1e3,
                     tracked_mm[:, 1] / 1e3, np.full(n, 0.9), np.full(n, 0.8), "hand")
    truth_t, truth = np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    if truth_mm is not None:
        truth_t, truth = t, np.column_stack([truth_mm[:, 0], np.zeros(n), truth_mm[:, 1]]) / 1e3
    return Recording(Path("hand.mcap"), n, RigidTransform.identity(), tf_t, robot_xyz, tips, truth_t, truth, [])


def test_mae_removes_each_series_mean_and_the_truth_error_does_not():
    n = 40
    robot = np.column_stack([np.linspace(-10, 10, n), np.full(n, 40.0)])
    wobble = np.where(np.arange(n) % 2, 0.02, -0.02)                     # ±0.02 mm about the robot
    tracked = robot + np.array([0.5, -1.0]) + np.column_stack([wobble, 2 * wobble])   # + a constant offset
    valid = np.ones(n, bool)
    valid[:3] = False
    tracked[:3] = 99.0                                                    # not valid: never scored
    score = score_run(_recording(tracked, robot, valid, truth_mm=robot))
    # the offset is a calibration's business: the study's MAE is of the displacements
    assert score["mae_lateral_mm"] == pytest.approx(0.02, abs=1e-3)
    assert score["mae_axial_mm"] == pytest.approx(0.04, abs=2e-3)
    assert score["truth_mae_lateral_mm"] == pytest.approx(0.5, abs=1e-3)      # against the truth: no mean removed
    assert score["truth_mae_axial_mm"] == pytest.approx(1.0, abs=2e-3)
    assert score["n_valid"] == n - 3 and score["rejection_rate"] == pytest.approx(3 / n, abs=1e-4)
    # without the validity rule the three wild frames count
    assert score_run(_recording(tracked, robot, valid), use_validity=False)["mae_lateral_mm"] > 1.0
