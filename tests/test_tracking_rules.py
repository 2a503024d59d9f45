"""The selection and validity rules, exactly as the study states them."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.config import SelectionSpec, TrackingSpec, ValiditySpec
from hil.tracking.detection import Detection
from hil.tracking.selection import select_tip, selection_key
from hil.tracking.tracker import Tracker
from hil.tracking.validity import ValidityWindow

SPEC = SelectionSpec()


def det(score: float, amplitude: float, label: str = "source", lateral_m: float = 0.0) -> Detection:
    return Detection(label, lateral_m, 0.04, score, amplitude)  # type: ignore[arg-type]


def test_amplitude_outweighs_a_higher_score():
    bright = det(0.75, 0.9, lateral_m=0.001)       # 0.3 + 0.54 = 0.84
    faint_confident = det(0.99, 0.2, lateral_m=0.002)  # 0.396 + 0.12 = 0.516
    assert select_tip([faint_confident, bright], SPEC) is bright


def test_zero_amplitude_is_ranked_by_score_alone():
    outside = det(0.95, 0.0)
    assert selection_key(outside, SPEC) == 0.95
    inside = det(0.9, 0.9)                          # 0.36 + 0.54 = 0.90 < 0.95
    assert select_tip([inside, outside], SPEC) is outside
    assert select_tip([det(0.9, 1.0), outside], SPEC) is not outside  # 0.36 + 0.6 = 0.96


def test_artifacts_are_never_selected():
    assert select_tip([det(0.99, 1.0, label="artifact")], SPEC) is None
    src = det(0.5, 0.1)
    assert select_tip([det(0.99, 1.0, label="artifact"), src], SPEC) is src


def test_weights_come_from_the_protocol():
    score_only = SelectionSpec(score_weight=1.0, amplitude_weight=0.0)
    a, b = det(0.9, 0.1), det(0.8, 1.0)
    assert select_tip([a, b], score_only) is a
    assert select_tip([a, b], SPEC) is b


def test_validity_needs_a_full_window_of_confident_detections():
    window = ValidityWindow(ValiditySpec())
    results = [window.update(True, 0.9, 0.001 * i, 0.04) for i in range(6)]
    assert results == [False, False, False, False, True, True]


def test_one_low_score_invalidates_the_next_five_frames():
    window = ValidityWindow(ValiditySpec())
    for _ in range(5):
        window.update(True, 0.9, 0.0, 0.04)
    assert window.update(True, 0.7, 0.0, 0.04) is False    # score must be > 0.7, not >=
    assert [window.update(True, 0.9, 0.0, 0.04) for _ in range(5)] == [False, False, False, False, True]


def test_a_jump_over_the_motion_limit_is_not_valid():
    window = ValidityWindow(ValiditySpec(max_motion_mm=10.0))
    for _ in range(4):
        window.update(True, 0.9, 0.0, 0.04)
    assert window.update(True, 0.9, 0.0101, 0.04) is False
    window2 = ValidityWindow(ValiditySpec(max_motion_mm=10.0))
    for _ in range(4):
        window2.update(True, 0.9, 0.0, 0.04)
    assert window2.update(True, 0.9, 0.0099, 0.04) is True


def test_a_missed_frame_breaks_the_window():
    window = ValidityWindow(ValiditySpec(window_frames=3))
    assert [window.update(True, 0.9), window.update(True, 0.9), window.update(False)] == [False, False, False]
    assert [window.update(True, 0.9), window.update(True, 0.9), window.update(True, 0.9)] == [False, False, True]


class _FixedDetector:
    name = "fixed"

    def __init__(self, outputs):
        self.outputs = list(outputs)


def test_tracker_reports_chosen_tip_and_validity():
    tracker = Tracker(_FixedDetector([]), TrackingSpec(validity=ValiditySpec(window_frames=2)))
    r1 = tracker.track_detections(1, [det(0.9, 0.5, lateral_m=0.003)])
    r2 = tracker.track_detections(2, [det(0.9, 0.5, lateral_m=0.003), det(0.2, 0.1, "artifact")])
    r3 = tracker.track_detections(3, [])
    assert (r1.tip.detected, r1.tip.valid) == (True, False)
    assert (r2.tip.detected, r2.tip.valid, r2.tip.lateral_m) == (True, True, 0.003)
    assert len(r2.detections) == 2
    assert (r3.tip.detected, r3.tip.valid, r3.tip.detector) == (False, False, "fixed")


def test_the_motion_limit_holds_across_the_whole_window_not_only_between_neighbours():
    window = ValidityWindow(ValiditySpec(window_frames=5, max_motion_mm=10.0))
    # 3 mm a frame: every neighbour within the limit, the first and the last frame 12 mm apart
    assert [window.update(True, 0.9, 0.003 * i, 0.04) for i in range(5)] == [False] * 5
    steady = ValidityWindow(ValiditySpec(window_frames=5, max_motion_mm=10.0))
    assert [steady.update(True, 0.9, 0.002 * i, 0.04) for i in range(5)][-1] is True   # 8 mm across


def test_on_the_learned_path_the_brighter_source_is_the_tip_though_the_fainter_scores_higher():
    """Two sources, the fainter one proximal and scored higher by the learned detector: the
    selection's amplitude term, read from the channel data, must decide for the brighter one."""
    import numpy as np

    from drivers.interfaces import ChannelFrame
    from hil.config import load_protocol
    from hil.tracking.amplitude import signal_amplitude
    from hil.tracking.registry import make_detector
    from sim_backends.acoustics import ProbeGeometry, Sphere, render_frame

    tracking = load_protocol(Path(__file__).resolve().parents[1] / "protocols" / "lateral_sweep.yaml").tracking
    assert tracking.detector == "amplitude_aware"
    detector = make_detector(tracking.detector, precision=tracking.precision)
    g = ProbeGeometry()
    bright = Sphere(-4e-3, 45e-3, 1.5e-3, amplitude=1.0)
    faint = Sphere(6e-3, 35e-3, 2.0e-3, amplitude=0.5)
    samples = render_frame(g, [bright, faint], 1540.0, -2.0, np.random.default_rng(0))
    frame = ChannelFrame(samples, g.fs_hz, 1540.0, g.pitch_m, 0.0, 7, 7, 0)

    def near(d, s):
        return abs(d.lateral_m - s.lateral_m) < 0.5e-3 and abs(d.axial_m - s.axial_m) < 0.5e-3

    found = detector.detect(frame)
    (b,) = [d for d in found if d.label == "source" and near(d, bright)]
    (f,) = [d for d in found if d.label == "source" and near(d, faint)]
    assert f.score > b.score + 0.05                        # the premise: the score alone picks the faint one
    for d in (b, f):              # the amplitude is the channel data's, where the detection lies at its speed
        assert d.amplitude == pytest.approx(signal_amplitude(frame, d.lateral_m, d.axial_m,
                                                             sound_speed_m_s=d.sound_speed_m_s), abs=1e-12)
    assert b.amplitude > f.amplitude + 0.2
    tip = Tracker(detector, tracking).track(frame).tip
    assert tip.detected and near(tip, bright), (tip, found)


def test_every_detection_carries_the_amplitude_where_it_is_reported():
    """The speed fit moves a detection (by millimetres beside the aperture's edge); its amplitude,
    and the 0 that ranks it by score alone beyond the edge, are read where it is reported, at the
    speed it was placed with. Read at the place before the fit, a detection reported inside the
    aperture could compete by score alone: the default sweep's one outlier frame (a 3.8 mm error
    the validity rule let through) was such a detection, chosen over the real tip."""
    import math

    from hil.tracking.amplitude import signal_amplitude
    from hil.tracking.learned.dataset import render_shard
    from hil.tracking.registry import make_detector
    from sim_backends.acoustics import ProbeGeometry

    detector = make_detector("amplitude_aware", precision="float32")
    shard = render_shard(ProbeGeometry(), "amplitude_aware", 7, 0, 40, assumed_sound_speed_m_s=1540.0)
    inside = beyond = 0
    for f in range(shard.n_frames):
        frame = shard.frame(f)
        half_aperture = frame.n_channels * frame.element_pitch_m / 2
        for d in detector.detect(frame):
            speed = d.sound_speed_m_s if math.isfinite(d.sound_speed_m_s) else None
            if abs(d.lateral_m) > half_aperture:
                beyond += 1
                assert d.amplitude == 0.0, d
            else:
                inside += 1
                assert d.amplitude > 0.0, d
                assert d.amplitude == pytest.approx(
                    signal_amplitude(frame, d.lateral_m, d.axial_m, sound_speed_m_s=speed), abs=1e-12), d
    assert inside >= 5 and beyond >= 5, (inside, beyond)
