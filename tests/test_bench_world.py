"""The simulated world's bench effects (the rig file's `sim` keys), each seen in rendered frames or poses.

Every test builds a world from the default rig's `sim` section with one effect changed, puts the
tool tip at a known place in the true probe frame and looks at what the simulated Vantage sends
or what the simulated robot reports.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from drivers.scanner import wire
from sim_backends.clock import SimClock
from sim_backends.robot import SimRobot
from sim_backends.settings import SimSettings
from sim_backends.world import SimWorld

ROOT = Path(__file__).resolve().parents[1]
FS_HZ = 11.88e6


def sim_settings(**changes: Any) -> SimSettings:
    """The default rig's `sim` section with `changes`, noiseless unless a change says otherwise."""
    data = yaml.safe_load((ROOT / "protocols" / "sim_rig.yaml").read_text())["sim"]
    data |= {"channel_snr_db": None, "reflection_artifacts": {"count": [0, 0]}, "tip_amplitude": [1.0, 1.0]}
    data |= changes
    return SimSettings.model_validate(data)


def world_with_tip(settings: SimSettings, tip_in_probe_mm: tuple[float, float, float] = (0.0, 0.0, 40.0),
                   seed: int = 0) -> SimWorld:
    """A world whose robot holds the tool tip still at `tip_in_probe_mm` in the true probe frame."""
    probe_in_base = settings.probe_pose_in_base.transform()
    start = probe_in_base.apply(np.asarray(tip_in_probe_mm) / 1000.0)
    robot = SimRobot(SimClock(), [float(v) for v in start])
    return SimWorld(settings, robot, seed)


def centre_arrival_sample(samples: np.ndarray, channels: slice = slice(31, 33), first: int = 0) -> float:
    """The energy centroid of the centre channels' strongest waveform, in samples: a sphere's two
    edge pulses lie symmetrically about its centre's arrival."""
    energy = np.square(samples[:, channels].astype(np.float64)).sum(axis=1)
    energy[:first] = 0.0
    k = int(np.argmax(energy))
    lo, hi = max(k - 25, 0), k + 25
    window = energy[lo:hi]
    return float(lo + (np.arange(window.size) * window).sum() / window.sum())


def test_the_frame_header_carries_the_assumed_speed_never_the_medium_s():
    settings = sim_settings(sound_speed_m_s=1482.0)          # water at 20 °C; the sequence assumes 1540
    world = world_with_tip(settings)
    frame = world.render_frame(1, 100_000_000)
    decoded = wire.FrameDecoder().feed(wire.encode_frame(frame))
    assert [f.sound_speed_m_s for f in decoded] == [1540.0]
    assert frame.sound_speed_m_s == 1540.0
    # the waveform itself travelled at the medium's speed: 40 mm at 1482 m/s, not at 1540
    peak = centre_arrival_sample(frame.samples)
    assert abs(peak - 0.040 / 1482.0 * FS_HZ) < 1.0
    assert abs(peak - 0.040 / 1540.0 * FS_HZ) > 10
    assumed = world_with_tip(sim_settings(sound_speed_m_s=1482.0, assumed_sound_speed_m_s=1500.0))
    assert assumed.render_frame(1, 100_000_000).sound_speed_m_s == 1500.0
