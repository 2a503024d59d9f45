"""The analytic forward model: geometry, timing, noise definition, amplitudes and the ADC."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import find_peaks, hilbert, resample

from sim_backends.acoustics import (
    ProbeGeometry,
    ReflectionArtifact,
    Scene,
    Sphere,
    render_frame,
    render_frames,
    render_signal,
)

GEOMETRY = ProbeGeometry()
C = 1540.0


def envelope(trace: np.ndarray) -> np.ndarray:
    return np.abs(hilbert(np.asarray(trace, dtype=np.float64)))


def edge_pulses(trace: np.ndarray) -> np.ndarray:
    """Sample positions (parabolic sub-sample) of the two strongest envelope peaks, in time order."""
    env = envelope(trace)
    peaks, _ = find_peaks(env, height=0.5 * env.max())
    peaks = np.sort(peaks[np.argsort(env[peaks])[-2:]])
    out = []
    for p in peaks:
        a, b, c = env[p - 1], env[p], env[p + 1]
        out.append(p + 0.5 * (a - c) / (a - 2 * b + c))
    return np.array(out)


def true_peak(trace: np.ndarray) -> float:
    """Peak of the band-limited trace between samples too (16x Fourier interpolation)."""
    return float(np.abs(resample(np.asarray(trace, dtype=np.float64), 16 * len(trace))).max())


def peak_abs(absorbers) -> float:
    return float(np.abs(render_signal(GEOMETRY, absorbers, C)).max())


@pytest.mark.parametrize(
    ("lateral_mm", "axial_mm", "diameter_mm", "t0_us"),
    [(0.0, 40.0, 2.0, 0.0), (12.0, 25.0, 1.5, 2.0), (-30.0, 70.0, 1.0, 0.0)],
)
def test_centre_arrives_midway_between_the_edge_pulses(lateral_mm, axial_mm, diameter_mm, t0_us):
    src = Sphere(lateral_mm * 1e-3, axial_mm * 1e-3, diameter_mm * 1e-3)
    t0 = t0_us * 1e-6
    signal = render_signal(GEOMETRY, [src], C, t0_s=t0)
    for ch in (0, 20, 63):
        r = math.hypot(GEOMETRY.element_lateral_m[ch] - src.lateral_m, src.axial_m)
        centre = (r / C - t0) * GEOMETRY.fs_hz
        lead, trail = edge_pulses(signal[:, ch])
        assert (lead + trail) / 2 == pytest.approx(centre, abs=0.15)
        # the edges sit d / 2 either side (the band-limited pulses pull them slightly apart)
        assert (trail - lead) == pytest.approx(src.diameter_m / C * GEOMETRY.fs_hz, rel=0.12)


def test_elevation_offset_lengthens_the_path_and_weakens_the_signal():
    in_plane = Sphere(0.0, 40e-3)
    out_of_plane = Sphere(0.0, 40e-3, elevation_m=2e-3)
    a, b = render_signal(GEOMETRY, [in_plane], C), render_signal(GEOMETRY, [out_of_plane], C)
    ratio = np.abs(b).max() / np.abs(a).max()
    sigma = float(GEOMETRY.elevation_sigma_m(40e-3, C))
    assert ratio == pytest.approx(math.exp(-0.5 * (2e-3 / sigma) ** 2) * 40 / math.hypot(40, 2), rel=0.02)
    lead_a, trail_a = edge_pulses(a[:, 31])
    lead_b, trail_b = edge_pulses(b[:, 31])
    extra = (math.hypot(math.hypot(GEOMETRY.element_lateral_m[31], 40e-3), 2e-3)
             - math.hypot(GEOMETRY.element_lateral_m[31], 40e-3)) / C * GEOMETRY.fs_hz
    assert (lead_b + trail_b - lead_a - trail_a) / 2 == pytest.approx(extra, abs=0.1)


def test_elevation_profile_is_narrowest_near_the_focus():
    sigma = GEOMETRY.elevation_sigma_m(np.array([10e-3, 30e-3, 60e-3, 120e-3]), C)
    assert sigma[2] < sigma[1] < sigma[0]
    assert sigma[3] > sigma[2]


def test_off_axis_and_far_sources_are_weaker():
    near = peak_abs([Sphere(0.0, 40e-3)])
    far = peak_abs([Sphere(0.0, 80e-3)])
    off_axis = peak_abs([Sphere(40e-3, 40e-3)])
    assert far == pytest.approx(near / 2, rel=0.05)           # 1 / R
    assert off_axis < 0.6 * near                               # longer path, obliquity, directivity
    # on the element nearest an off-axis source the loss is directivity alone, at the source's angle
    signal = render_signal(GEOMETRY, [Sphere(20e-3, 20e-3)], C)
    theta = math.atan2(20e-3 - GEOMETRY.element_lateral_m[63], 20e-3)
    r = math.hypot(20e-3 - GEOMETRY.element_lateral_m[63], 20e-3)
    wavelength = C / GEOMETRY.centre_frequency_hz
    expected = (np.sinc(GEOMETRY.element_width_m * math.sin(theta) / wavelength) * math.cos(theta)
                * GEOMETRY.reference_distance_m / r * GEOMETRY.adc_counts_per_unit)
    assert true_peak(signal[:, 63]) == pytest.approx(expected, rel=0.01)


def test_amplitude_is_the_peak_at_the_reference_distance():
    on_axis = Sphere(GEOMETRY.element_lateral_m[31], GEOMETRY.reference_distance_m, amplitude=0.8)
    peak = true_peak(render_signal(GEOMETRY, [on_axis], C)[:, 31])
    assert peak == pytest.approx(0.8 * GEOMETRY.adc_counts_per_unit, rel=0.01)


def test_noise_matches_the_k_wave_addnoise_definition():
    scene = [Sphere(3e-3, 45e-3, 1.2e-3), Sphere(-10e-3, 70e-3, 2e-3, 0.4, kind="clutter")]
    for snr_db in (-5.0, 0.0, 2.0):
        noisy = render_frame(GEOMETRY, scene, C, snr_db, np.random.default_rng(7)).astype(np.float64)
        clean = render_frame(GEOMETRY, scene, C, None, np.random.default_rng(7)).astype(np.float64)
        rms_signal = math.sqrt(float(np.mean(clean**2)))
        noise_std = float(np.std(noisy - clean))
        assert noise_std == pytest.approx(rms_signal / 10 ** (snr_db / 20), rel=0.02)
    noise = noisy - clean
    assert abs(float(np.mean(noise))) < 0.02 * noise_std
    # white and Gaussian-shaped: no correlation between neighbouring samples, Gaussian kurtosis
    assert abs(float(np.corrcoef(noise[:-1].ravel(), noise[1:].ravel())[0, 1])) < 0.02
    kurtosis = float(np.mean(noise**4) / np.mean(noise**2) ** 2)
    assert kurtosis == pytest.approx(3.0, abs=0.1)


def test_a_seed_fixes_the_frame_and_batching_does_not_change_it():
    scenes = [
        Scene((Sphere(x * 1e-3, 30e-3 + x * 1e-4, 1.5e-3),), 1500.0 + x, snr, 0.0)
        for x, snr in [(0, -5.0), (5, None), (-7, 2.0), (12, 0.0)]
    ]
    batch = render_frames(GEOMETRY, scenes, np.random.default_rng(3))
    rng = np.random.default_rng(3)
    single = [render_frame(GEOMETRY, s.absorbers, s.sound_speed_m_s, s.snr_db, rng, s.t0_s) for s in scenes]
    np.testing.assert_array_equal(batch, np.stack(single))
    again = render_frames(GEOMETRY, scenes, np.random.default_rng(3))
    np.testing.assert_array_equal(batch, again)
    other = render_frames(GEOMETRY, scenes, np.random.default_rng(4))
    assert not np.array_equal(batch[0], other[0])
    np.testing.assert_array_equal(batch[1], other[1])          # the noiseless scene draws nothing


def test_artifact_is_the_reflector_waveform_shifted_by_the_extra_path():
    source = Sphere(-4e-3, 35e-3, 1.5e-3)
    artifact = ReflectionArtifact.from_reflector(source, 6e-3, 40e-3, amplitude=0.5)
    assert artifact.shift_m == pytest.approx(math.hypot(10e-3, 5e-3))
    assert artifact.label_m == pytest.approx((6e-3, 40e-3 + artifact.shift_m))
    assert artifact.diameter_m == source.diameter_m
    shifted = render_signal(GEOMETRY, [artifact], C)
    at_reflector = render_signal(GEOMETRY, [Sphere(6e-3, 40e-3, 1.5e-3, 0.5)], C)
    lag = artifact.shift_m / C * GEOMETRY.fs_hz
    for ch in (5, 50):
        a, b = edge_pulses(shifted[:, ch]), edge_pulses(at_reflector[:, ch])
        assert float(np.mean(a - b)) == pytest.approx(lag, abs=0.1)
    assert np.abs(shifted).max() == pytest.approx(np.abs(at_reflector).max(), rel=0.01)


def test_output_is_int16_clipped_to_the_14_bit_range():
    frame = render_frame(GEOMETRY, [Sphere(0.0, 12e-3, 2e-3, 50.0)], C, 2.0, np.random.default_rng(0))
    assert frame.dtype == np.int16
    assert frame.shape == (GEOMETRY.n_samples, GEOMETRY.n_elements)
    lo, hi = GEOMETRY.adc_range_counts
    assert (lo, hi) == (-8192, 8191)
    assert frame.max() == hi and frame.min() == lo


def test_sources_outside_the_recording_and_empty_scenes_are_harmless():
    beyond = Sphere(0.0, 0.5, 2e-3)                            # arrives after the last sample
    frame = render_frame(GEOMETRY, [beyond], C, 0.0, np.random.default_rng(0))
    assert not frame.any()
    assert not render_frame(GEOMETRY, [], C, 0.0, np.random.default_rng(0)).any()
    floor = ProbeGeometry(noise_floor_counts=20.0)
    noise = render_frame(floor, [], C, None, np.random.default_rng(0)).astype(np.float64)
    assert float(noise.std()) == pytest.approx(20.0, rel=0.02)


def test_invalid_inputs_are_refused():
    with pytest.raises(ValueError):
        Sphere(0.0, 0.04, diameter_m=0.0)
    with pytest.raises(ValueError):
        ReflectionArtifact(0.0, 0.04, shift_m=-1e-3)
    with pytest.raises(ValueError):
        ProbeGeometry(adc_bits=17)
    with pytest.raises(ValueError):
        render_frames(GEOMETRY, [Scene(())], np.random.default_rng(0), out=np.zeros((2, 3), np.int16))
