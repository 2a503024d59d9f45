"""The delay-and-sum baseline and the amplitude term, on frames from the forward model."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.interfaces import ChannelFrame
from hil.tracking.amplitude import signal_amplitude
from hil.tracking.das import DasConfig, DelayAndSumDetector
from hil.tracking.detection import Detection, Detector
from sim_backends.acoustics import ProbeGeometry, ReflectionArtifact, Sphere, render_frame

GEOMETRY = ProbeGeometry()
C = 1540.0


@pytest.fixture(scope="module")
def detector() -> DelayAndSumDetector:
    return DelayAndSumDetector()


def frame_of(absorbers, snr_db: float | None, seed: int, c: float = C, t0_s: float = 0.0) -> ChannelFrame:
    samples = render_frame(GEOMETRY, absorbers, c, snr_db, np.random.default_rng(seed), t0_s)
    return ChannelFrame(samples, GEOMETRY.fs_hz, c, GEOMETRY.pitch_m, t0_s, seed, seed, 0)


def nearest(detections: list[Detection], lateral_m: float, axial_m: float) -> Detection:
    return min(detections, key=lambda d: np.hypot(d.lateral_m - lateral_m, d.axial_m - axial_m))


def test_is_a_detector(detector):
    assert isinstance(detector, Detector)
    assert detector.name == "das"


@pytest.mark.parametrize(
    ("lateral_mm", "axial_mm", "snr_db", "seed"),
    [
        (0.0, 20.0, -5.0, 1),
        (-8.0, 30.0, 2.0, 2),
        (15.0, 40.0, -5.0, 3),       # outside the 19.2 mm aperture
        (-25.0, 20.0, -2.0, 4),
        (25.0, 60.0, -5.0, 5),
        (4.0, 55.0, 0.0, 6),
    ],
)
def test_finds_a_source_centre_within_tolerance(detector, lateral_mm, axial_mm, snr_db, seed):
    x, z = lateral_mm * 1e-3, axial_mm * 1e-3
    detections = detector.detect(frame_of([Sphere(x, z, 1.5e-3, 0.9)], snr_db, seed))
    assert detections
    best = max(detections, key=lambda d: d.score)
    assert best.label == "source"
    assert abs(best.lateral_m - x) <= 0.5e-3
    assert abs(best.axial_m - z) <= 0.3e-3
    assert best.score > 0.9
    assert 0.0 <= best.amplitude <= 1.0
    assert (best.amplitude == 0.0) == (abs(x) > GEOMETRY.aperture_m / 2)


def test_reports_the_centre_not_an_edge_for_every_diameter(detector):
    for k, diameter_mm in enumerate((0.9, 1.5, 2.1)):
        detections = detector.detect(frame_of([Sphere(2e-3, 45e-3, diameter_mm * 1e-3)], -5.0, 10 + k))
        best = max(detections, key=lambda d: d.score)
        assert abs(best.axial_m - 45e-3) <= 0.3e-3      # an edge would be off by 0.45-1.05 mm


def test_uses_the_frame_sound_speed_and_t0(detector):
    frame = frame_of([Sphere(-3e-3, 50e-3, 1.5e-3)], -3.0, 20, c=1470.0, t0_s=4e-6)
    best = max(detector.detect(frame), key=lambda d: d.score)
    assert abs(best.lateral_m + 3e-3) <= 0.5e-3 and abs(best.axial_m - 50e-3) <= 0.3e-3


def test_two_sources_rank_the_stronger_first(detector):
    strong, weak = Sphere(-5e-3, 30e-3, 1.5e-3, 1.0), Sphere(6e-3, 50e-3, 1.5e-3, 0.35)
    detections = detector.detect(frame_of([strong, weak], -5.0, 30))
    a, b = nearest(detections, -5e-3, 30e-3), nearest(detections, 6e-3, 50e-3)
    assert a is not b
    assert abs(b.lateral_m - 6e-3) <= 0.5e-3 and abs(b.axial_m - 50e-3) <= 0.3e-3
    assert a.score > b.score
    assert a.amplitude > b.amplitude > 0


def test_a_faint_artifact_loses_the_selection_rule(detector):
    source = Sphere(0.0, 40e-3, 1.5e-3, 1.0)
    artifact = ReflectionArtifact.from_reflector(source, -2e-3, 28e-3, amplitude=0.3)
    detections = detector.detect(frame_of([source, artifact], -2.0, 31))
    chosen = max(detections, key=lambda d: 0.4 * d.score + 0.6 * d.amplitude)
    assert abs(chosen.lateral_m) <= 0.5e-3 and abs(chosen.axial_m - 40e-3) <= 0.3e-3


def test_noise_only_frame_scores_low(detector):
    rng = np.random.default_rng(40)
    for _ in range(3):
        samples = np.rint(rng.normal(0.0, 60.0, (GEOMETRY.n_samples, GEOMETRY.n_elements))).astype(np.int16)
        frame = ChannelFrame(samples, GEOMETRY.fs_hz, C, GEOMETRY.pitch_m, 0.0, 0, 0, 0)
        assert all(d.score < 0.3 for d in detector.detect(frame))
    zeros = ChannelFrame(np.zeros_like(samples), GEOMETRY.fs_hz, C, GEOMETRY.pitch_m, 0.0, 0, 0, 0)
    assert detector.detect(zeros) == []


def test_returns_at_most_the_configured_number_of_separated_peaks():
    det = DelayAndSumDetector(DasConfig(max_detections=2))
    sources = [Sphere(x * 1e-3, z * 1e-3, 1.5e-3) for x, z in [(-10, 30), (0, 45), (10, 60)]]
    detections = det.detect(frame_of(sources, 0.0, 50))
    assert len(detections) == 2
    (a, b) = detections
    assert np.hypot(a.lateral_m - b.lateral_m, a.axial_m - b.axial_m) >= det.config.min_separation_m


def test_image_covers_the_sector(detector):
    img = detector.image(frame_of([Sphere(0.0, 40e-3)], 0.0, 60))
    assert img.image.shape == (img.axial_m.size, img.lateral_m.size)
    assert img.lateral_m[0] == pytest.approx(-45e-3) and img.lateral_m[-1] == pytest.approx(45e-3)
    assert img.axial_m[0] == pytest.approx(10e-3) and img.axial_m[-1] == pytest.approx(120e-3)
    iz, ix = np.unravel_index(int(np.argmax(img.image)), img.image.shape)
    assert abs(img.lateral_m[ix]) <= 1.5e-3 and abs(img.axial_m[iz] - 40e-3) <= 1.5e-3


def test_signal_amplitude_is_zero_outside_the_aperture_and_grows_with_the_source():
    src = Sphere(0.0, 40e-3, 1.5e-3, 1.0)
    outside = frame_of([Sphere(15e-3, 40e-3, 1.5e-3, 1.0)], -5.0, 70)
    assert signal_amplitude(outside, 15e-3, 40e-3) == 0.0
    assert signal_amplitude(outside, -9.7e-3, 40e-3) == 0.0
    assert signal_amplitude(outside, 9.5e-3, 40e-3) > 0.5    # inside, on the waveform's recorded flank
    assert signal_amplitude(frame_of([src], -5.0, 70), 0.0, 40e-3) > 0.7
    strong = signal_amplitude(frame_of([src, Sphere(5e-3, 60e-3, 1.5e-3, 0.9)], -5.0, 71), 5e-3, 60e-3)
    weak = signal_amplitude(frame_of([src, Sphere(5e-3, 60e-3, 1.5e-3, 0.3)], -5.0, 71), 5e-3, 60e-3)
    assert 1.0 >= strong > weak > 0.0
    # the centre of a large source lies between its edge pulses and still reads bright
    big = frame_of([Sphere(0.0, 40e-3, 2.1e-3)], 2.0, 72)
    assert signal_amplitude(big, 0.0, 40e-3) > 0.7
