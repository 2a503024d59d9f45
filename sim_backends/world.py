"""The simulated world: the one place that holds the truth of a simulated run.

Where the probe really sits in `base` (it differs from the rig's nominal pose, as a probe
clamped by hand does), the medium, the tip, the reflectors and clutter, the noise, the scanner's
clock offset. The sim scanner asks it for the frame of each pulse; the frame depends only on the
commanded robot path at the pulse instant and on a random stream seeded by (seed, pulse id), so
the same protocol, rig and seed give the same frames however the threads were scheduled.
"""

from __future__ import annotations

import numpy as np

from drivers.interfaces import ChannelFrame
from sim_backends.acoustics import Absorber, ProbeGeometry, Sphere, random_reflection, render_frame
from sim_backends.robot import SimRobot
from sim_backends.settings import SimSettings


class SimWorld:
    def __init__(self, settings: SimSettings, robot: SimRobot, seed: int, geometry: ProbeGeometry | None = None):
        self.settings = settings
        self.robot = robot
        self.seed = seed
        self.geometry = geometry or ProbeGeometry()
        self.probe_in_base = settings.probe_pose_in_base.transform()
        self._base_to_probe = self.probe_in_base.inverse()
        self.scanner_lag_ns = int(round(settings.scanner_lag_ms * 1e6))
        self.frames_rendered = 0

    def truth_in_probe(self, t_ns: int) -> tuple[float, float, float]:
        """The true tool tip in the true probe frame at `t_ns` (m)."""
        x, y, z = self._base_to_probe.apply(self.robot.position_at(t_ns))
        return (float(x), float(y), float(z))

    def scene(self, pulse_id: int, t_ns: int) -> tuple[list[Absorber], float | None]:
        """The absorbers lit by pulse `pulse_id`, and that frame's channel SNR (dB)."""
        rng = np.random.default_rng([self.seed, pulse_id, 1])
        return scene_around_tip(self.settings, self.truth_in_probe(t_ns), rng)

    def render_frame(self, pulse_id: int, t_ns: int) -> ChannelFrame:
        absorbers, snr_db = self.scene(pulse_id, t_ns)
        g = self.geometry
        samples = render_frame(g, absorbers, self.settings.sound_speed_m_s, snr_db,
                               np.random.default_rng([self.seed, pulse_id, 2]))
        self.frames_rendered += 1
        return ChannelFrame(
            samples=samples, fs_hz=g.fs_hz, sound_speed_m_s=self.settings.assumed_sound_speed_m_s,
            element_pitch_m=g.pitch_m, t0_s=0.0, frame_counter=0, pulse_id=pulse_id,
            t_ns=t_ns - self.scanner_lag_ns,
        )


def scene_around_tip(settings: SimSettings, tip_in_probe_m: tuple[float, float, float],
                     rng: np.random.Generator) -> tuple[list[Absorber], float | None]:
    """The tip at a probe-frame position, the rig's reflection artifacts and clutter around it, an SNR.

    What `SimWorld.scene` draws for each pulse; apart so that frames of the rig's world can be
    made at any tip position without a robot (`scripts/sweep_frames.py`).
    """
    s = settings
    x, y, z = tip_in_probe_m
    tip = Sphere(x, z, s.tip_diameter_mm / 1000.0, float(rng.uniform(*s.tip_amplitude)), elevation_m=y)
    absorbers: list[Absorber] = [tip]
    art = s.reflection_artifacts
    for _ in range(int(rng.integers(art.count[0], art.count[1] + 1))):
        bright = rng.random() < art.bright_fraction
        amplitude = float(rng.uniform(*(art.bright_amplitude if bright else art.amplitude)))
        absorbers.append(random_reflection(tip, amplitude, rng))
    clutter = s.clutter
    for _ in range(int(rng.integers(clutter.count[0], clutter.count[1] + 1))):
        above_m = float(rng.uniform(*clutter.depth_above_tip_mm)) / 1000.0
        absorbers.append(Sphere(
            x + float(rng.uniform(-5e-3, 5e-3)), max(z - above_m, 3e-3), s.tip_diameter_mm / 1000.0,
            float(rng.uniform(*clutter.amplitude)), elevation_m=y, kind="clutter",
        ))
    snr_db = float(rng.uniform(*s.channel_snr_db)) if s.channel_snr_db is not None else None
    return absorbers, snr_db
