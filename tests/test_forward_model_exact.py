"""The forward model's shortcuts give exactly what the plain computation gives.

The bench world renders about a thousand frames a second because a window is one row of a phase
table, overlapping windows add in one unbuffered pass, depths below the layers take the layers'
slowness at once and a pulse's streams are seeded from 32-bit words. Each is checked here against
the computation it stands for, bit for bit, so the world's frames are the same as before.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.interfaces import PathWaypoint, TcpPose
from sim_backends.acoustics import (
    _OVERSAMPLE,
    ProbeGeometry,
    ReflectionArtifact,
    Scene,
    Sphere,
    _path_sound_speeds_m_s,
    _polyphase_table,
    _template_table,
    path_sound_speed_m_s,
    render_frames,
    render_signal,
)
from sim_backends.clock import SimClock
from sim_backends.robot import SimRobot
from sim_backends.world import pulse_stream

GEOMETRY = ProbeGeometry()


@pytest.mark.parametrize("keys", [(675,), (675, 1350), (640, 974, 2100)])
def test_a_phase_row_is_the_window_a_lookup_per_sample_reads(keys):
    """Per sample: fine index rint((n - arrival) * oversample) + centre of the padded template."""
    fs, f0, bw = GEOMETRY.fs_hz, GEOMETRY.centre_frequency_hz, GEOMETRY.fractional_bandwidth
    table, half = _template_table(keys, fs, f0, bw)
    poly, poly_half = _polyphase_table(keys, fs, f0, bw)
    assert poly_half == half and poly.shape == (len(keys) * (_OVERSAMPLE + 1), 2 * half + 1)
    centre = (table.shape[1] - 1) // 2
    rng = np.random.default_rng(0)
    # arrivals anywhere in a sample, whole samples and the two ends of a rounding among them
    arrivals = np.concatenate([rng.uniform(0, 1200, 3000), np.arange(300, 310, dtype=np.float64),
                               300 + (np.arange(_OVERSAMPLE + 1) + 0.5) / _OVERSAMPLE])
    k = np.arange(2 * half + 1)
    for arrival in arrivals:
        row = int(rng.integers(0, len(keys)))
        start = int(np.floor(arrival)) - half
        fine = np.rint((start + k - arrival) * _OVERSAMPLE).astype(np.int64) + centre
        phase = int(np.rint((start - arrival) * _OVERSAMPLE)) + (half + 1) * _OVERSAMPLE
        assert 0 <= phase <= _OVERSAMPLE
        np.testing.assert_array_equal(poly[row * (_OVERSAMPLE + 1) + phase], table[row, fine])


def test_overlapping_windows_all_add():
    """Windows of one frame that share samples (the tip's spheres do) add; none is lost to another."""
    tip = Sphere(2e-3, 40e-3, 1.0e-3, 0.9)
    once = render_signal(GEOMETRY, [tip], 1482.0)
    np.testing.assert_array_equal(render_signal(GEOMETRY, [tip, tip], 1482.0), 2 * once)
    near = Sphere(2e-3, 40.5e-3, 2.0e-3, 0.4)                  # 0.3 samples deeper, the other template
    echo = ReflectionArtifact.from_reflector(tip, 3e-3, 41e-3, 0.3)
    near_alone, echo_alone = render_signal(GEOMETRY, [near], 1482.0), render_signal(GEOMETRY, [echo], 1482.0)
    assert np.count_nonzero((once != 0) & (near_alone != 0) & (echo_alone != 0)) > 300
    both = render_signal(GEOMETRY, [tip, near, echo], 1482.0)
    np.testing.assert_allclose(both, once + near_alone + echo_alone, rtol=0, atol=1e-3)


def test_a_batch_of_world_like_scenes_renders_as_each_scene_alone():
    """Layers, element delays and gains per scene, absorbers in and beyond the record, in one chunk."""
    rng = np.random.default_rng(1)
    scenes = []
    for j in range(6):
        absorbers = tuple(Sphere(float(rng.uniform(-30e-3, 30e-3)), float(rng.uniform(-5e-3, 150e-3)),
                                 float(rng.uniform(0.5e-3, 3e-3)), float(rng.uniform(0.1, 1.0)))
                          for _ in range(int(rng.integers(0, 6))))
        scenes.append(Scene(absorbers, 1482.0 + 10 * j, None, float(rng.uniform(-3e-6, 3e-6)),
                            ((1e-3, 1000.0),) if j % 2 else (),
                            rng.normal(0.0, 10e-9, 64) if j % 3 else None,
                            rng.uniform(0.5, 1.5, 64) if j != 4 else None))
    batch = render_frames(GEOMETRY, scenes, np.random.default_rng(2))
    for j, scene in enumerate(scenes):
        np.testing.assert_array_equal(batch[j], render_frames(GEOMETRY, [scene], np.random.default_rng(2))[0])
    assert batch.any()


@pytest.mark.parametrize("layers", [(), ((1e-3, 1000.0),), ((1e-3, 1000.0), (2e-3, 1600.0)),
                                    ((0.7e-3, 1100.0), (0.3e-3, 900.0), (5e-3, 1450.0))])
def test_path_speeds_of_many_depths_are_those_of_one_at_a_time(layers):
    rng = np.random.default_rng(2)
    total_m = sum(t for t, _ in layers)
    edges = np.cumsum([t for t, _ in layers])
    depths = [rng.uniform(-0.15, 0.15, 500),                      # some within the layers
              rng.uniform(1.0011 * total_m, 0.2, 500),             # all below them: the shortcut
              np.concatenate([[0.0, -total_m, total_m, 1.001 * total_m, 1e-9], edges,
                              np.nextafter(edges, 0), np.nextafter(edges, 1)])]
    for z in depths:
        want = np.array([path_sound_speed_m_s(float(v), 1482.0, layers) for v in z])
        np.testing.assert_array_equal(_path_sound_speeds_m_s(z, 1482.0, layers), want)


@pytest.mark.parametrize("seed, pulse_id, purpose", [(0, 0, 1), (0, 12345, 2), (7, 2**31 + 5, 3),
                                                     (2**32 - 1, 2**32 - 1, 1), (2**40, 3, 1), (5, 2**33, 2)])
def test_a_pulse_stream_is_default_rng_of_the_list(seed, pulse_id, purpose):
    a, b = pulse_stream(seed, pulse_id, purpose), np.random.default_rng([seed, pulse_id, purpose])
    np.testing.assert_array_equal(a.random(8), b.random(8))
    assert int(a.integers(0, 1 << 16)) == int(b.integers(0, 1 << 16))


def test_the_tool_rotation_follows_the_commanded_orientation():
    clock = SimClock()
    robot = SimRobot(clock, [0.4, 0.0, 0.06], (np.pi, 0.0, 0.0))
    robot.connect()
    down = robot.tool_rotation
    np.testing.assert_allclose(down @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    down[:] = 0.0                                             # a caller's copy, not the robot's
    np.testing.assert_allclose(robot.tool_rotation @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    robot.move_path([PathWaypoint(TcpPose(0.41, 0.0, 0.06, 0.0, np.pi / 2, 0.0), 0.01, 0.5)])
    np.testing.assert_allclose(robot.tool_rotation @ [0, 0, 1], [1, 0, 0], atol=1e-12)
