"""The simulated world: the one place that holds the truth of a simulated run.

Where the probe really sits in `base` (it differs from the rig's nominal pose, as a probe
clamped by hand does), the medium and its layers, the tool (its extended tip and its holder),
the scene's reflectors, the random reflections and clutter, the electronics (noise floor,
pickup, element spread), the laser's pulse energy, the arm's real motion, the scanner's clock
offset. The sim scanner asks it for the frame of each pulse; the frame depends only on the
commanded robot path at the pulse instant and on random streams seeded by (seed, pulse id) and,
for what is fixed for a run (element gains, the aberration screen), by the seed alone; so the
same protocol, rig and seed give the same frames however the threads were scheduled.

None of the world's draws or true values leave it except as rendered frames, the robot's real
motion and `/sim/truth`: the frame header carries the speed the simulated sequence assumes, not
the medium's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from drivers.interfaces import ChannelFrame
from sim_backends.acoustics import (
    Absorber,
    ProbeGeometry,
    Scene,
    Sphere,
    random_reflection,
    render_frames,
)
from sim_backends.electronics import Electronics
from sim_backends.robot import SimRobot
from sim_backends.settings import AberrationSpec, ReflectorSpec, SimSettings

PROXIMAL_IN_TOOL = np.array([0.0, 0.0, -1.0])     # the TCP's z points out of the flange, to the tip


_WORD = 1 << 32


def pulse_stream(seed: int, pulse_id: int, purpose: int) -> np.random.Generator:
    """`np.random.default_rng([seed, pulse_id, purpose])`, the same stream, made in two thirds of the time.

    A seed sequence turns each entry of a list into 32-bit words one at a time; an array of
    uint32 entries, where each fits one word, is those words already. Three streams per pulse.
    """
    if 0 <= seed < _WORD and 0 <= pulse_id < _WORD and 0 <= purpose < _WORD:
        words = np.array((seed, pulse_id, purpose), dtype=np.uint32)
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence(words)))
    return np.random.default_rng([seed, pulse_id, purpose])


def energy_factor(seed: int, pulse_id: int, sd: float) -> float:
    """Pulse `pulse_id`'s energy over the nominal: the world's signal and the laser's reported energy share it."""
    if sd <= 0:
        return 1.0
    draw = float(pulse_stream(seed, pulse_id, 3).standard_normal())
    return max(0.05, 1.0 + sd * draw)


def element_gains(settings: SimSettings, seed: int, n_elements: int) -> npt.NDArray[np.float64] | None:
    """Each element's sensitivity for the run (log-normal spread, 0 for a dead element), or None."""
    spec = settings.elements
    if spec.gain_sd_db == 0 and not spec.dead:
        return None
    rng = np.random.default_rng([seed, 4])
    gains = 10 ** (spec.gain_sd_db * rng.standard_normal(n_elements) / 20)
    gains[[i for i in spec.dead if i < n_elements]] = 0.0
    return np.asarray(gains, dtype=np.float64)


class AberrationScreen:
    """Per-element arrival-time errors: a correlated Gaussian screen, drifting into a second one and back."""

    def __init__(self, spec: AberrationSpec, seed: int, element_lateral_m: npt.NDArray[np.float64]):
        self.spec = spec
        self.active = spec.rms_ns > 0
        rng = np.random.default_rng([seed, 5])
        # white noise on a fine grid along the array, smoothed by a Gaussian kernel: the screen's
        # autocorrelation is then Gaussian with a FWHM of correlation_mm when the kernel's sigma is
        # FWHM / (2 sqrt(2 ln 2) sqrt(2))
        sigma_m = spec.correlation_mm * 1e-3 / (2 * math.sqrt(2 * math.log(2)) * math.sqrt(2))
        step_m = min(sigma_m / 4, 0.05e-3)
        margin_m = 4 * sigma_m
        grid = np.arange(element_lateral_m[0] - margin_m, element_lateral_m[-1] + margin_m + step_m, step_m)
        screens = []
        for _ in range(2):
            white = rng.standard_normal(grid.size)
            k = np.arange(-math.ceil(4 * sigma_m / step_m), math.ceil(4 * sigma_m / step_m) + 1) * step_m
            smooth = np.convolve(white, np.exp(-0.5 * (k / sigma_m) ** 2), mode="same")
            at_elements = np.interp(element_lateral_m, grid, smooth)
            at_elements -= at_elements.mean()          # a mean delay is a t0 offset, not an aberration
            rms = float(np.sqrt(np.mean(at_elements**2)))
            screens.append(at_elements * (spec.rms_ns * 1e-9 / rms) if rms > 0 else at_elements)
        self._a, self._b = screens

    def delays_s(self, t_ns: int) -> npt.NDArray[np.float64] | None:
        if not self.active:
            return None
        if self.spec.drift_period_s <= 0:
            return self._a
        phase = 2 * math.pi * (t_ns / 1e9) / self.spec.drift_period_s
        return np.asarray(math.cos(phase) * self._a + math.sin(phase) * self._b, dtype=np.float64)


def mirror_images(absorbers: Sequence[Sphere], reflectors: Sequence[ReflectorSpec]) -> list[Sphere]:
    """Each absorber's image across each reflector plane on whose side (the probe's) it lies."""
    out: list[Sphere] = []
    for r in reflectors:
        norm = math.sqrt(sum(v * v for v in r.normal))
        nx, ny, nz = (v / norm for v in r.normal)
        px, py, pz = (v / 1000.0 for v in r.point_mm)
        probe_side = -(px * nx + py * ny + pz * nz)     # the probe face's centre is the probe frame's origin
        for a in absorbers:
            d = (a.lateral_m - px) * nx + (a.elevation_m - py) * ny + (a.axial_m - pz) * nz
            if d * probe_side <= 0:                       # behind the wall, or on it: no image
                continue
            out.append(Sphere(a.lateral_m - 2 * d * nx, a.axial_m - 2 * d * nz, a.diameter_m,
                              a.amplitude * r.coefficient, elevation_m=a.elevation_m - 2 * d * ny, kind="image"))
    return out


def tool_absorbers(settings: SimSettings, tip_in_probe_m: tuple[float, float, float],
                   proximal_in_probe: npt.NDArray[np.float64], rng: np.random.Generator) -> tuple[list[Sphere], Sphere]:
    """The tool's absorbers (tip spheres from the geometric tip proximally, then the holder) and the
    sphere at the tip, which random reflections are made of."""
    s = settings
    amplitude = float(rng.uniform(*s.tip_amplitude))
    tool = s.tool
    x, y, z = tip_in_probe_m
    if tool is None:
        tip = Sphere(x, z, s.tip_diameter_mm / 1000.0, amplitude, elevation_m=y)
        return [tip], tip
    spec = tool.tip
    diameter_m = (spec.diameter_mm if spec.diameter_mm is not None else s.tip_diameter_mm) / 1000.0
    n = spec.spheres if spec.length_mm > 0 else 1
    ux, uy, uz = (float(v) for v in proximal_in_probe)   # floats: a handful of points, every pulse
    spheres = []
    for k in range(n):
        along_m = spec.length_mm / 1000.0 * (k / (n - 1) if n > 1 else 0.0)
        spheres.append(Sphere(x + along_m * ux, z + along_m * uz, diameter_m, amplitude, elevation_m=y + along_m * uy))
    out = list(spheres)
    if tool.holder is not None:
        h = tool.holder
        along_m = h.offset_mm / 1000.0
        out.append(Sphere(x + along_m * ux, z + along_m * uz, h.diameter_mm / 1000.0,
                          amplitude * float(rng.uniform(*h.amplitude)), elevation_m=y + along_m * uy, kind="holder"))
    return out, spheres[0]


def scene_around_tip(settings: SimSettings, tip_in_probe_m: tuple[float, float, float],
                     rng: np.random.Generator,
                     proximal_in_probe: Sequence[float] | npt.NDArray[np.float64] = (0.0, 0.0, -1.0),
                     ) -> tuple[list[Absorber], float | None]:
    """The tool at a probe-frame tip position, the scene's images of it, the rig's random reflection
    artifacts and clutter around it, and an SNR (None: no signal-scaled noise).

    What `SimWorld.scene` draws for each pulse; apart so that frames of the rig's world can be
    made at any tip position without a robot (`scripts/sweep_frames.py`, `hil evaluate --rig`).
    """
    s = settings
    x, y, z = tip_in_probe_m
    axis = np.asarray(proximal_in_probe, dtype=np.float64)
    tool, tip = tool_absorbers(s, tip_in_probe_m, axis / np.linalg.norm(axis), rng)
    absorbers: list[Absorber] = [*tool, *mirror_images(tool, s.reflectors)]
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
        g = self.geometry
        self.layers = tuple((layer.thickness_mm / 1000.0, layer.sound_speed_m_s) for layer in settings.layers)
        self.element_gain = element_gains(settings, seed, g.n_elements)
        self.aberration = AberrationScreen(settings.aberration, seed, g.element_lateral_m)
        self.electronics = Electronics(
            noise_floor_counts=settings.noise_floor_counts,
            noise_band_hz=(settings.noise_band_mhz[0] * 1e6, settings.noise_band_mhz[1] * 1e6),
            pickup_counts=settings.pickup.amplitude_counts, pickup_ring_s=settings.pickup.ring_us * 1e-6,
            pickup_frequency_hz=settings.pickup.frequency_mhz * 1e6)

    def truth_in_probe(self, t_ns: int) -> tuple[float, float, float]:
        """The real tool tip in the true probe frame at `t_ns` (m)."""
        x, y, z = self._base_to_probe.apply(self.robot.true_position_at(t_ns))
        return (float(x), float(y), float(z))

    def proximal_in_probe(self) -> npt.NDArray[np.float64]:
        """The tool axis from the tip towards the holder, in the true probe frame (the tool's real orientation)."""
        in_base = self.robot.tool_rotation @ PROXIMAL_IN_TOOL
        return np.asarray(self._base_to_probe.rotation @ in_base, dtype=np.float64)

    def energy_factor(self, pulse_id: int) -> float:
        return energy_factor(self.seed, pulse_id, self.settings.laser_energy_sd)

    def scene(self, pulse_id: int, t_ns: int) -> tuple[list[Absorber], float | None]:
        """The absorbers lit by pulse `pulse_id` (before its energy's scaling), and that frame's channel SNR (dB)."""
        return self.scene_at(self.truth_in_probe(t_ns), pulse_id)

    def scene_at(self, tip_in_probe_m: tuple[float, float, float],
                 pulse_id: int) -> tuple[list[Absorber], float | None]:
        rng = pulse_stream(self.seed, pulse_id, 1)
        return scene_around_tip(self.settings, tip_in_probe_m, rng, self.proximal_in_probe())

    def render_frame(self, pulse_id: int, t_ns: int) -> ChannelFrame:
        return self.frame_at(self.truth_in_probe(t_ns), pulse_id, t_ns)

    def frame_at(self, tip_in_probe_m: tuple[float, float, float], pulse_id: int, t_ns: int) -> ChannelFrame:
        """The frame of pulse `pulse_id` at `t_ns` with the tool tip at `tip_in_probe_m` (true probe frame)."""
        absorbers, snr_db = self.scene_at(tip_in_probe_m, pulse_id)
        g = self.geometry
        scene = Scene(tuple(absorbers), self.settings.sound_speed_m_s, snr_db, 0.0, self.layers,
                      self.aberration.delays_s(t_ns), self.element_gain, self.energy_factor(pulse_id))
        samples = render_frames(g, [scene], pulse_stream(self.seed, pulse_id, 2),
                                electronics=self.electronics)[0]
        self.frames_rendered += 1
        return ChannelFrame(
            samples=samples, fs_hz=g.fs_hz, sound_speed_m_s=self.settings.assumed_sound_speed_m_s,
            element_pitch_m=g.pitch_m, t0_s=0.0, frame_counter=0, pulse_id=pulse_id,
            t_ns=t_ns - self.scanner_lag_ns,
        )
