"""The study's sweep on the default simulated rig, seed 0, scored from its recording: the figures
the README states for it, each with a stated margin.

Claimed (`hil run protocols/lateral_sweep.yaml --seed 0`): 600 frames at 10 Hz; rejection 0.67 %
(the validity window's first 4 frames); MAE against the robot 0.011 mm lateral, 0.100 mm axial
(the axial part is the uncalibrated 0.6° tilt of the simulated probe); against the simulator's
truth 0.011 / 0.010 mm (each tip placed with the run's pooled speed estimate).
Margins: rejection up to one tip lost (each costs about 5 frames of the
window), so at most 1.2 %; each MAE within 0.003 mm (about a quarter of the lateral figure: one
tip a few millimetres off among the 596 moves a lateral MAE by 0.006 mm) and the axial MAE against
the robot within 0.005 mm. The same seed gives the same frames anywhere; only
the detector's arithmetic (bfloat16 or float32, by CPU) moves the figures, by far less than that.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.config import load_protocol, load_rig
from hil.session import RunRequest, execute_run, prepare_run

ROOT = Path(__file__).resolve().parents[1]
PROTOCOL = ROOT / "protocols" / "lateral_sweep.yaml"
SIM_RIG = ROOT / "protocols" / "sim_rig.yaml"


@pytest.fixture(scope="module")
def sweep_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "run"
    req = RunRequest(PROTOCOL, load_protocol(PROTOCOL), SIM_RIG, load_rig(SIM_RIG), None, out, 0, False)
    result = execute_run(prepare_run(req))
    assert result.cause is None
    return json.loads((out / "report.json").read_text())


def test_the_default_sweep_has_its_frames_at_10_hz(sweep_report):
    r = sweep_report
    assert (r["n_frames"], r["n_tip_estimates"], r["dropped_frames"]) == (600, 600, 0)
    assert r["frame_rate_hz"] == pytest.approx(10.0, abs=0.01)
    assert r["detector"] == "amplitude_aware"


def test_the_default_sweep_rejects_what_it_claims(sweep_report):
    r = sweep_report
    assert 4 / 600 <= r["rejection_rate"] <= 0.012, r["rejection_rate"]       # claimed 0.67 %


@pytest.mark.parametrize(("key", "claimed_mm", "margin_mm"), [
    ("mae_lateral_mm", 0.011, 0.003),
    ("mae_axial_mm", 0.100, 0.005),
    ("truth_mae_lateral_mm", 0.011, 0.003),
    ("truth_mae_axial_mm", 0.010, 0.003),
])
def test_the_default_sweep_is_as_accurate_as_it_claims(sweep_report, key, claimed_mm, margin_mm):
    assert sweep_report[key] == pytest.approx(claimed_mm, abs=margin_mm), key
