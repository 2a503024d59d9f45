"""Analytic photoacoustic forward model of a P4-2v phased array: raw channel data from a scene.

Why analytic and not k-Wave: the training set (20,000 frames) and the live simulated scanner
need about a thousand frames per second on one core, and for a homogeneous medium the physics
that matters to a detector has a closed form. Each absorber contributes, on each element, one
short waveform whose shape depends only on its diameter and the sound speed; so the waveform is
computed once on a finely oversampled grid (a template), and a frame is rendered by looking the
template up in a window around each arrival, never by convolving whole traces.

Physics, per absorber and element (probe frame: x lateral, y elevation, z axial; element i at
x_i = (i - (n - 1) / 2) * pitch, y = z = 0; sample n at t0_s + n / fs after the pulse):

- one-way time of flight R / c from the absorber's centre to the element (R in 3-D, so an
  elevation offset also lengthens the path and bends the waveform);
- the N-shaped pressure pulse of a uniformly heated sphere of diameter d, p ∝ (R - c t) for
  |R - c t| < d / 2: its two edges are step discontinuities, so the received waveform is a pulse
  at each edge, ±d / 2 around the centre's arrival (the label is the centre, not an edge);
- convolved with the transducer impulse response, a Gaussian-windowed cosine at the centre
  frequency with the given -6 dB fractional bandwidth;
- element directivity of a 0.25 mm wide element in the lateral plane, sinc(w sin θ / λ) · cos θ
  (cos θ: obliquity of a soft baffle);
- spherical spreading, reference_distance_m / R;
- the elevation beam profile, a Gaussian in the elevation offset whose width follows the
  elevation lens: it converges from the 14 mm elevation aperture to the 60 mm elevation focus
  (geometric term) and never drops below the diffraction width 1.02 λ z / aperture;
- Gaussian noise as k-Wave's addNoise (mode 'rms', its default): per frame, noise std = rms of
  the frame's noiseless signal / 10^(SNR / 20), white, float32; drawn by indexing a table of
  65,536 normal quantiles with 16 random bits (numpy's float32 ziggurat alone would cost more
  than the whole frame budget), so it is Gaussian to 16-bit resolution and ends at 4.33 sigma;
  an optional probe noise floor adds electronic noise that is there even without signal;
- ADC: counts = signal * adc_counts_per_unit, rounded, clipped to the signed 14-bit range,
  stored as int16.

A reflection artifact follows the method the study cites: the waveform a source at the
reflector would send, delayed by the extra path (by default the source-reflector Euclidean
distance); its label is where its apex appears, (reflector lateral, reflector axial + shift).

Amplitude convention: a template's peak is 1, so `amplitude` is the peak of the received
waveform of an on-axis, in-plane absorber at `reference_distance_m`, independent of diameter;
amplitudes of sources, artifacts and clutter compare directly (Table I's scaling factors).
"""

from __future__ import annotations

import functools
import itertools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt
from scipy.special import ndtri

from drivers import probe
from drivers.probe import P4_2V
from sim_backends.electronics import Electronics, add_electronics

__all__ = [
    "Absorber",
    "Electronics",
    "ProbeGeometry",
    "ReflectionArtifact",
    "Scene",
    "Sphere",
    "bench_render",
    "path_sound_speed_m_s",
    "random_reflection",
    "random_scene",
    "render_frame",
    "render_frames",
    "render_signal",
]

FloatArray = npt.NDArray[np.float32]

# Fine-grid oversampling of a template relative to fs: a nearest lookup is then off by at most
# 1/128 sample (a 0.8 degree phase error at 2.7 MHz), far below what interpolation would buy.
_OVERSAMPLE = 64
# Impulse response support, in standard deviations of its Gaussian window (the tail beyond 4
# sigma is below 4e-4 of the peak).
_IR_SUPPORT_SIGMAS = 4.0
# Frames rendered together: large enough to amortise Python overhead, small enough that the
# float32 work buffer (about 270 kB per frame) stays in cache-friendly territory.
_CHUNK_FRAMES = 32
_EPS = float(np.finfo(np.float64).eps)      # np.sinc's stand-in for a zero argument


@dataclass(frozen=True)
class ProbeGeometry:
    """The probe and acquisition that shape every frame; defaults are the Verasonics P4-2v.

    Elevation numbers are P4-2v-like rather than datasheet values (Verasonics does not publish
    the lens): a 14 mm elevation aperture focused at 60 mm gives a slice (FWHM of the one-way
    profile, at 1540 m/s) of 5.6 mm at 20 mm depth, 2.5 mm at the focus and 9.6 mm at 120 mm.
    """

    n_elements: int = P4_2V.n_elements
    pitch_m: float = P4_2V.pitch_m
    element_width_m: float = P4_2V.element_width_m
    fs_hz: float = P4_2V.fs_hz
    n_samples: int = 1024
    centre_frequency_hz: float = P4_2V.centre_frequency_hz
    fractional_bandwidth: float = P4_2V.fractional_bandwidth   # -6 dB, of the centre frequency
    elevation_aperture_m: float = 14e-3
    elevation_focus_m: float = 60e-3
    reference_distance_m: float = 40e-3           # where an amplitude-1 absorber peaks at 1
    adc_counts_per_unit: float = 2000.0           # amplitude 1 at 40 mm -> 2000 counts
    adc_bits: int = 14
    noise_floor_counts: float = 0.0               # electronic noise std added to every frame

    def __post_init__(self) -> None:
        if self.n_elements < 1 or self.n_samples < 1:
            raise ValueError("n_elements and n_samples must be positive")
        if not (self.pitch_m > 0 and self.fs_hz > 0 and self.centre_frequency_hz > 0):
            raise ValueError("pitch_m, fs_hz and centre_frequency_hz must be positive")
        if not 0 < self.fractional_bandwidth < 2:
            raise ValueError("fractional_bandwidth must lie in (0, 2)")
        if not 2 <= self.adc_bits <= 16:
            raise ValueError("adc_bits must lie in 2..16 (the output is int16)")

    @property
    def element_lateral_m(self) -> npt.NDArray[np.float64]:
        return probe.element_lateral_m(self.n_elements, self.pitch_m)

    @property
    def aperture_m(self) -> float:
        """Edge-to-edge width of the array: beyond half of it a waveform's apex is not recorded."""
        return self.n_elements * self.pitch_m

    @property
    def adc_range_counts(self) -> tuple[int, int]:
        half = 1 << (self.adc_bits - 1)
        return -half, half - 1

    @property
    def impulse_sigma_s(self) -> float:
        """Std of the impulse response's Gaussian window, from the -6 dB bandwidth."""
        return math.sqrt(2 * math.log(2)) / (math.pi * self.fractional_bandwidth * self.centre_frequency_hz)

    def elevation_sigma_m(
        self, axial_m: npt.ArrayLike, sound_speed_m_s: npt.ArrayLike
    ) -> npt.NDArray[np.float64]:
        """Std of the Gaussian elevation profile at a depth: lens convergence plus diffraction."""
        z = np.abs(np.asarray(axial_m, dtype=np.float64))
        half_aperture = self.elevation_aperture_m / 2
        geometric = half_aperture * np.abs(1 - z / self.elevation_focus_m) / 2   # edge taken as 2 sigma
        wavelength = np.asarray(sound_speed_m_s, dtype=np.float64) / self.centre_frequency_hz
        diffraction = 1.02 * wavelength * z / self.elevation_aperture_m / (2 * math.sqrt(2 * math.log(2)))
        return np.maximum(np.hypot(geometric, diffraction), 1e-6)


@dataclass(frozen=True)
class Sphere:
    """A uniformly heated sphere: the tool tip (`source`), a weak absorber (`clutter`, `holder`), or an image."""

    lateral_m: float
    axial_m: float
    diameter_m: float = 1.5e-3
    amplitude: float = 1.0
    elevation_m: float = 0.0
    kind: Literal["source", "clutter", "holder", "image"] = "source"   # image: a mirror image across a reflector

    def __post_init__(self) -> None:
        if not self.diameter_m > 0:
            raise ValueError("diameter_m must be positive")

    @property
    def label_m(self) -> tuple[float, float]:
        """(lateral, axial) of the centre, the point a detector must report."""
        return self.lateral_m, self.axial_m


@dataclass(frozen=True)
class ReflectionArtifact:
    """A source's waveform re-emitted from a reflector, delayed by the extra path `shift_m`."""

    lateral_m: float          # the reflector
    axial_m: float
    shift_m: float
    diameter_m: float = 1.5e-3
    amplitude: float = 0.2
    elevation_m: float = 0.0

    def __post_init__(self) -> None:
        if not self.diameter_m > 0:
            raise ValueError("diameter_m must be positive")
        if self.shift_m < 0:
            raise ValueError("shift_m must be non-negative (a reflection only adds path)")

    @classmethod
    def from_reflector(
        cls,
        source: Sphere,
        lateral_m: float,
        axial_m: float,
        amplitude: float,
        elevation_m: float = 0.0,
    ) -> ReflectionArtifact:
        """The study's construction: shifted by the Euclidean source-reflector distance."""
        shift = math.dist(
            (source.lateral_m, source.elevation_m, source.axial_m), (lateral_m, elevation_m, axial_m)
        )
        return cls(lateral_m, axial_m, shift, source.diameter_m, amplitude, elevation_m)

    @property
    def label_m(self) -> tuple[float, float]:
        """(lateral, axial) of the apex in the channel data: the reflector, pushed down by the shift."""
        return self.lateral_m, self.axial_m + self.shift_m


REFLECTOR_DISTANCE_M = (1e-3, 15e-3)   # where Table I gives no range: reflectors 1-15 mm from the source


def random_reflection(source: Sphere, amplitude: float, rng: np.random.Generator) -> ReflectionArtifact:
    """A reflection of `source` off a reflector 1-15 mm from it in a random direction (kept 5 mm deep).

    The one draw that the training sets and the simulated rig's world share (distance, then angle).
    """
    distance = float(rng.uniform(*REFLECTOR_DISTANCE_M))
    angle = float(rng.uniform(0.0, 2.0 * math.pi))
    return ReflectionArtifact.from_reflector(
        source, source.lateral_m + distance * math.cos(angle),
        max(source.axial_m + distance * math.sin(angle), 5e-3), amplitude, source.elevation_m)


Absorber = Sphere | ReflectionArtifact


@dataclass(frozen=True)
class Scene:
    """Everything one frame depends on besides the probe and the random stream.

    `layers` lie between the probe face and the medium, each (thickness_m, sound_speed_m_s) from
    the face down; the medium (`sound_speed_m_s`) fills the rest. `element_delay_s` (an aberration
    screen) is added to every arrival on each element; `element_gain` scales each element's
    received signal (sensitivity spread, 0 for a dead element). Both are (n_elements,) or None.
    """

    absorbers: tuple[Absorber, ...]
    sound_speed_m_s: float = 1540.0
    snr_db: float | None = None        # None: noiseless (apart from the probe's noise floor)
    t0_s: float = 0.0
    layers: tuple[tuple[float, float], ...] = ()
    element_delay_s: npt.NDArray[np.float64] | None = field(default=None, compare=False)
    element_gain: npt.NDArray[np.float64] | None = field(default=None, compare=False)
    amplitude_scale: float = 1.0        # every absorber's amplitude times this (a pulse's energy)


def path_sound_speed_m_s(axial_m: float, sound_speed_m_s: float, layers: Sequence[tuple[float, float]]) -> float:
    """The mean speed along a straight ray from the probe face to depth `axial_m` through `layers`.

    With layers parallel to the face, a straight ray from any element to a point at depth z spends
    the same fraction of its length in each layer (the layer's share of 0..z), so its time of
    flight is its length over this one speed, per element: the straight-ray model (no refraction).
    """
    z = abs(axial_m)
    if not layers or z <= 0:
        return sound_speed_m_s
    slowness_s, top = 0.0, 0.0
    for thickness_m, c in layers:
        inside = min(max(z - top, 0.0), thickness_m)
        slowness_s += inside / c
        top += thickness_m
    slowness_s += max(z - top, 0.0) / sound_speed_m_s
    return z / slowness_s


# ---------------------------------------------------------------------------------------------
# Templates
# ---------------------------------------------------------------------------------------------


def _template_half_samples(duration_s: float, geometry: ProbeGeometry) -> int:
    """Half-length of a template's support, in output samples, with one sample to spare."""
    half_s = duration_s / 2 + _IR_SUPPORT_SIGMAS * geometry.impulse_sigma_s
    return math.ceil(half_s * geometry.fs_hz) + 1


@functools.lru_cache(maxsize=4096)
def _template(duration_ns: int, fs_hz: float, f0_hz: float, fractional_bandwidth: float) -> FloatArray:
    """Received waveform of a sphere whose N-pulse lasts `duration_ns` (= d / c), peak 1.

    Keyed by the N-pulse duration rounded to 1 ns (0.0015 mm of diameter at 1540 m/s), so one
    template serves every (d, c) pair with the same d / c. Centred on the centre's arrival; the
    fine grid has `_OVERSAMPLE` points per output sample and spans ±(half + 1) samples so a
    lookup never needs bounds checks.
    """
    geometry = ProbeGeometry(
        fs_hz=fs_hz, centre_frequency_hz=f0_hz, fractional_bandwidth=fractional_bandwidth
    )
    duration_s = duration_ns * 1e-9
    dt = 1.0 / (fs_hz * _OVERSAMPLE)
    sigma = geometry.impulse_sigma_s
    n_ir = math.ceil(_IR_SUPPORT_SIGMAS * sigma / dt)
    t_ir = np.arange(-n_ir, n_ir + 1) * dt
    impulse = np.exp(-0.5 * (t_ir / sigma) ** 2) * np.cos(2 * np.pi * f0_hz * t_ir)
    n_half_pulse = max(round(duration_s / 2 / dt), 1)
    tau = np.arange(-n_half_pulse, n_half_pulse + 1) * dt
    pulse = -tau / (duration_s / 2)              # p ∝ (R - c t): compression first, then rarefaction
    wave = np.convolve(pulse, impulse)           # centred: index n_half_pulse + n_ir is tau = 0
    wave /= np.abs(wave).max()
    half = _template_half_samples(duration_s, geometry) + 1
    out = np.zeros(2 * half * _OVERSAMPLE + 1, dtype=np.float32)
    centre = half * _OVERSAMPLE
    start = centre - (n_half_pulse + n_ir)
    out[start : start + wave.size] = wave
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=256)
def _template_table(
    keys: tuple[int, ...], fs_hz: float, f0_hz: float, fractional_bandwidth: float
) -> tuple[FloatArray, int]:
    """The templates of `keys` (sorted durations, ns) padded to one half-length: (table, half).

    Cached by key set: a live simulation renders the same tip (one diameter, one sound speed)
    frame after frame, so its table is built once.
    """
    geometry = ProbeGeometry(
        fs_hz=fs_hz, centre_frequency_hz=f0_hz, fractional_bandwidth=fractional_bandwidth
    )
    half = _template_half_samples(keys[-1] * 1e-9, geometry)
    width = 2 * (half + 1) * _OVERSAMPLE + 1
    table = np.zeros((len(keys), width), dtype=np.float32)
    for row, key in enumerate(keys):
        tpl = _template(key, fs_hz, f0_hz, fractional_bandwidth)
        pad = (width - tpl.size) // 2
        table[row, pad : pad + tpl.size] = tpl
    table.setflags(write=False)
    return table, half


@functools.lru_cache(maxsize=256)
def _polyphase_table(
    keys: tuple[int, ...], fs_hz: float, f0_hz: float, fractional_bandwidth: float
) -> tuple[FloatArray, int]:
    """`_template_table` split into its phases: (table, half), table (len(keys) * phases, 2 half + 1).

    Row key_row * phases + p holds the fine grid at p, p + _OVERSAMPLE, p + 2 _OVERSAMPLE, ...: the
    window of output samples of an arrival whose fraction of a sample puts the window's first
    sample on fine point p. Within a window the fine offset steps by exactly _OVERSAMPLE per output
    sample, so a window is one row here, looked up once per absorber and element (a row gather)
    rather than once per sample; p runs 0.._OVERSAMPLE (both ends of a rounding).
    """
    table, half = _template_table(keys, fs_hz, f0_hz, fractional_bandwidth)
    phases = _OVERSAMPLE + 1
    fine = np.arange(phases)[:, None] + _OVERSAMPLE * np.arange(2 * half + 1)[None, :]
    poly = np.ascontiguousarray(table[:, fine].reshape(len(keys) * phases, 2 * half + 1))
    poly.setflags(write=False)
    return poly, half


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------


def _path_sound_speeds_m_s(
    axial_m: npt.NDArray[np.float64], sound_speed_m_s: float, layers: Sequence[tuple[float, float]]
) -> npt.NDArray[np.float64]:
    """`path_sound_speed_m_s` of many depths at once, to the last bit."""
    z = np.abs(axial_m)
    if not layers:
        return np.full_like(z, sound_speed_m_s)
    layers_m = sum(thickness_m for thickness_m, _ in layers)
    if z.size and float(z.min()) > 1.001 * layers_m:
        # all below the layers, clear of float rounding at their edges: each layer adds its whole
        # thickness's slowness, in order, as the general loop would
        slowness_layers_s, top = 0.0, 0.0
        for thickness_m, c in layers:
            slowness_layers_s += thickness_m / c
            top += thickness_m
        below = z - top
        below /= sound_speed_m_s
        below += slowness_layers_s
        return np.divide(z, below)
    slowness_s, top = np.zeros_like(z), 0.0
    for thickness_m, c in (*layers, (math.inf, sound_speed_m_s)):     # the medium: below every layer
        inside = np.subtract(z, top)
        np.maximum(inside, 0.0, out=inside)
        np.minimum(inside, thickness_m, out=inside)
        inside /= c
        slowness_s += inside
        top += thickness_m
    out = np.full_like(z, sound_speed_m_s)
    np.divide(z, slowness_s, out=out, where=z > 0)
    return out


def _absorber_rows(scenes: Sequence[Scene]) -> npt.NDArray[np.float64]:
    """One row per absorber, ordered by its slot within its scene (all first absorbers, then all
    second ones, ...).

    Columns: frame, lateral, elevation, axial, shift, diameter, amplitude, c, t0, c along the path
    from the probe face (the medium's c without layers). The order is the order in which
    overlapping windows add into a frame, so a frame's sums round alike whatever the batch.
    """
    by_slot: list[list[float]] = []            # each slot's rows, one after the other
    layered: list[int] = []                    # the frames whose absorbers need c_path
    for f, scene in enumerate(scenes):
        c, t0, scale = scene.sound_speed_m_s, scene.t0_s, scene.amplitude_scale
        if scene.layers:
            layered.append(f)
        for slot, a in enumerate(scene.absorbers):
            shift = a.shift_m if isinstance(a, ReflectionArtifact) else 0.0
            if slot == len(by_slot):
                by_slot.append([])
            by_slot[slot].extend(
                (f, a.lateral_m, a.elevation_m, a.axial_m, shift, a.diameter_m, a.amplitude * scale, c, t0, c)
            )
    n_values = sum(len(rows) for rows in by_slot)
    data = np.fromiter(itertools.chain.from_iterable(by_slot), np.float64, n_values).reshape(-1, 10)
    if layered:
        frame_of = data[:, 0].astype(np.int64)
        for f in layered:
            mine = np.flatnonzero(frame_of == f) if len(scenes) > 1 else slice(None)
            scene = scenes[f]
            data[mine, 9] = _path_sound_speeds_m_s(data[mine, 3], scene.sound_speed_m_s, scene.layers)
    return data


@functools.lru_cache(maxsize=16)
def _element_row_m(n_elements: int, pitch_m: float) -> npt.NDArray[np.float64]:
    """(1, n_elements) element positions, made once: every frame asks for them."""
    row = probe.element_lateral_m(n_elements, pitch_m)[None, :].copy()
    row.setflags(write=False)
    return row


def _per_element(
    per_scene: Sequence[npt.NDArray[np.float64] | None], fill: float, frame_of: npt.NDArray[np.int64], n_ch: int
) -> npt.NDArray[np.float64] | None:
    """Each absorber's row of its scene's per-element values (`fill` where a scene has none), None
    where no scene has any; one scene's own (n_ch,) row, which broadcasts alike."""
    if all(v is None for v in per_scene):
        return None
    if len(per_scene) == 1:
        return np.asarray(per_scene[0], dtype=np.float64)
    table = np.array([np.full(n_ch, fill) if v is None else v for v in per_scene], dtype=np.float64)
    return table[frame_of]


def _render_signal_into(geometry: ProbeGeometry, scenes: Sequence[Scene], buf: FloatArray) -> None:
    """Add the noiseless signal (in ADC counts, float) of `scenes` into `buf` (frames, rows, ch).

    `buf` has `pad` spare rows before and after the recorded samples; windows that fall partly
    or wholly outside the recording land there and are dropped with them.
    """
    data = _absorber_rows(scenes)
    if data.shape[0] == 0:
        return
    lat, elev, axial, shift, diam, amp, c, t0, c_path = (data[:, k : k + 1] for k in range(1, 10))
    n_ch, n_rows = geometry.n_elements, buf.shape[1]
    fs, f0 = geometry.fs_hz, geometry.centre_frequency_hz

    dx = _element_row_m(n_ch, geometry.pitch_m) - lat
    rho = np.sqrt(dx * dx + axial * axial)                           # in the lateral-axial plane
    dist = np.sqrt(rho * rho + elev * elev)
    arrival = (dist / c_path + shift / c - t0) * fs                  # samples, centre of the absorber
    frame_of = data[:, 0].astype(np.int64)
    delay_s = _per_element([s.element_delay_s for s in scenes], 0.0, frame_of, n_ch)
    if delay_s is not None:
        arrival += delay_s * fs
    rho = np.maximum(rho, 1e-9)
    cos_t = np.maximum(axial / rho, 0.0)                             # obliquity; nothing from behind
    sinc_arg = geometry.element_width_m * f0 / c * (dx / rho)
    sinc_arg *= np.pi                                                 # np.sinc's steps, without
    np.copyto(sinc_arg, _EPS, where=sinc_arg == 0)                    # its wrapper's overhead
    directivity = np.sin(sinc_arg)
    directivity /= sinc_arg
    directivity *= cos_t
    sigma_y = geometry.elevation_sigma_m(axial, c)
    elevation = np.exp(-0.5 * np.square(elev / sigma_y))
    spreading = geometry.reference_distance_m / np.maximum(dist, 1e-6)
    gain = ((amp * geometry.adc_counts_per_unit) * elevation) * directivity * spreading
    element_gain = _per_element([s.element_gain for s in scenes], 1.0, frame_of, n_ch)
    if element_gain is not None:
        gain *= element_gain

    durations = np.maximum(np.rint(diam[:, 0] / c[:, 0] * 1e9), 1).astype(np.int64).tolist()
    keys = tuple(sorted(set(durations)))
    table, half = _polyphase_table(keys, fs, f0, geometry.fractional_bandwidth)
    phases = _OVERSAMPLE + 1
    row_of = {key: row * phases for row, key in enumerate(keys)}
    n_k = 2 * half + 1
    pad = (n_rows - geometry.n_samples) // 2
    start = np.floor(arrival).astype(np.int64)
    start -= half
    np.maximum(start, -pad, out=start)
    np.minimum(start, geometry.n_samples + pad - n_k, out=start)
    # the window's first sample on the fine grid: 0.._OVERSAMPLE where the clamp above left it;
    # a window the clamp moved lies wholly in the pad rows (pad >= its length) and is dropped
    first = np.subtract(start, arrival)
    first *= _OVERSAMPLE
    np.rint(first, out=first)
    first += (half + 1) * _OVERSAMPLE
    np.maximum(first, 0, out=first)
    np.minimum(first, _OVERSAMPLE, out=first)
    phase_row = first.astype(np.int64)
    phase_row += np.array([row_of[d] for d in durations], dtype=np.int64)[:, None]
    values = table[phase_row]                                         # (A, ch, K)
    values *= gain.astype(np.float32)[:, :, None]
    window0 = start * n_ch                                            # (A, ch): the window's first
    window0 += (frame_of * (n_rows * n_ch) + pad * n_ch)[:, None] + np.arange(n_ch)   # flat index
    flat_idx = window0[:, :, None] + np.arange(0, n_k * n_ch, n_ch)   # (A, ch, K)

    # unbuffered: where windows overlap, each adds in turn, in the rows' order (slot by slot)
    np.add.at(buf.reshape(-1), flat_idx.reshape(-1), values.reshape(-1))


def _quantise_into(geometry: ProbeGeometry, frames: FloatArray, out: npt.NDArray[np.int16]) -> None:
    lo, hi = geometry.adc_range_counts
    np.clip(frames, lo, hi, out=frames)
    np.rint(frames, out=frames)
    out[...] = frames


def _pad_rows(geometry: ProbeGeometry, scenes: Sequence[Scene]) -> int:
    widest = max((a.diameter_m / s.sound_speed_m_s for s in scenes for a in s.absorbers), default=0.0)
    return 2 * _template_half_samples(widest + 1e-9, geometry) + 2


def render_signal(
    geometry: ProbeGeometry,
    absorbers: Sequence[Absorber],
    sound_speed_m_s: float,
    t0_s: float = 0.0,
) -> FloatArray:
    """The noiseless frame in ADC counts before rounding and clipping, float32 (samples, ch)."""
    scene = Scene(tuple(absorbers), sound_speed_m_s, None, t0_s)
    pad = _pad_rows(geometry, [scene])
    buf = np.zeros((1, geometry.n_samples + 2 * pad, geometry.n_elements), dtype=np.float32)
    _render_signal_into(geometry, [scene], buf)
    return buf[0, pad : pad + geometry.n_samples].copy()


def render_frames(
    geometry: ProbeGeometry,
    scenes: Sequence[Scene],
    rng: np.random.Generator,
    out: npt.NDArray[np.int16] | None = None,
    electronics: Electronics | None = None,
) -> npt.NDArray[np.int16]:
    """Channel data of many scenes, int16 (frames, samples, channels), for datasets.

    Draws the noise in scene order, frame by frame, so the result equals rendering each scene
    with `render_frame` from the same generator: a dataset is reproducible whatever the batching.
    `electronics` adds the receive chain's floor and pickup after the signal's noise.
    """
    n_frames = len(scenes)
    shape = (n_frames, geometry.n_samples, geometry.n_elements)
    if out is None:
        out = np.empty(shape, dtype=np.int16)
    elif out.shape != shape or out.dtype != np.int16:
        raise ValueError(f"out must be int16 of shape {shape}")
    for lo in range(0, n_frames, _CHUNK_FRAMES):
        chunk = scenes[lo : lo + _CHUNK_FRAMES]
        pad = _pad_rows(geometry, chunk)
        buf = np.zeros((len(chunk), geometry.n_samples + 2 * pad, geometry.n_elements), dtype=np.float32)
        _render_signal_into(geometry, chunk, buf)
        frames = buf[:, pad : pad + geometry.n_samples]
        _add_noise(geometry, frames, [s.snr_db for s in chunk], rng)
        if electronics is not None and electronics.active:
            add_electronics(frames, geometry.fs_hz, electronics, rng)
        _quantise_into(geometry, frames, out[lo : lo + len(chunk)])
    return out


@functools.lru_cache(maxsize=1)
def _gaussian_quantiles() -> FloatArray:
    """65,536 equiprobable quantiles of N(0, 1), rescaled to unit variance.

    Indexing this table with 16 random bits is a standard normal to 16-bit quantile resolution,
    truncated at 4.33 sigma (a 64 x 1024 frame expects about one sample beyond that). It is four
    to five times faster than numpy's ziggurat on this kind of core, and exact across machines.
    """
    q = np.asarray(ndtri((np.arange(1 << 16, dtype=np.float64) + 0.5) / (1 << 16)), dtype=np.float64)
    q /= np.sqrt(np.mean(q * q))
    table: FloatArray = q.astype(np.float32)
    table.setflags(write=False)
    return table


# Bit generators whose raw output is 64 random bits (MT19937's raw output is only 32).
_RAW_64_BIT = (np.random.PCG64, np.random.PCG64DXSM, np.random.Philox, np.random.SFC64)


def _standard_normal(rng: np.random.Generator, n_frames: int, frame_size: int) -> FloatArray:
    """(n_frames, frame_size) standard normals; each frame consumes whole words of the stream.

    The raw 64-bit words are read directly when the generator has them (2.5 times faster than
    `integers`), so the stream is consumed frame after frame and batching cannot change it.
    """
    words = -(-frame_size // 4)
    if isinstance(rng.bit_generator, _RAW_64_BIT):
        raw = np.asarray(rng.bit_generator.random_raw(n_frames * words), dtype=np.uint64)
    else:
        raw = rng.integers(0, 1 << 64, n_frames * words, dtype=np.uint64, endpoint=False)
    bits = raw.view(np.uint16).reshape(n_frames, 4 * words)[:, :frame_size]
    return np.take(_gaussian_quantiles(), bits)


def _add_noise(
    geometry: ProbeGeometry, frames: FloatArray, snr_db: Sequence[float | None], rng: np.random.Generator
) -> None:
    """k-Wave addNoise ('rms'): per frame std = rms(noiseless frame) / 10^(snr/20), plus the floor.

    Frames without noise draw nothing, so batching never shifts the random stream.
    """
    if geometry.noise_floor_counts == 0 and all(snr is None for snr in snr_db):
        return
    var = np.full(len(snr_db), geometry.noise_floor_counts**2)
    for j, snr in enumerate(snr_db):
        if snr is not None and math.isfinite(snr):
            sig = frames[j].reshape(-1)                # one frame's rows are contiguous in the buffer
            rms2 = float(np.einsum("i,i->", sig, sig)) / sig.size      # not BLAS: stays on this thread
            var[j] += rms2 / 10 ** (snr / 10)
    noisy = np.flatnonzero(var > 0)
    if noisy.size == 0:
        return
    frame_size = frames.shape[1] * frames.shape[2]
    noise = _standard_normal(rng, noisy.size, frame_size).reshape(noisy.size, *frames.shape[1:])
    noise *= np.sqrt(var[noisy]).astype(np.float32)[:, None, None]
    if noisy.size == frames.shape[0]:
        frames += noise
    else:
        frames[noisy] += noise


def render_frame(
    geometry: ProbeGeometry,
    absorbers: Sequence[Absorber],
    sound_speed_m_s: float,
    snr_db: float | None,
    rng: np.random.Generator,
    t0_s: float = 0.0,
) -> npt.NDArray[np.int16]:
    """One frame of raw channel data, int16 (samples, channels), as the scanner records it.

    `snr_db` is the channel SNR of k-Wave's addNoise; None renders the noiseless frame. The
    generator is only used for the noise, so a seed fixes the frame.
    """
    scene = Scene(tuple(absorbers), sound_speed_m_s, snr_db, t0_s)
    frame: npt.NDArray[np.int16] = render_frames(geometry, [scene], rng)[0]
    return frame


# ---------------------------------------------------------------------------------------------
# Scenes for datasets and benchmarks
# ---------------------------------------------------------------------------------------------


def random_scene(rng: np.random.Generator) -> Scene:
    """A scene drawn from the study's Table I ranges: one source, at most one reflection artifact.

    The artifact's reflector is placed at 1-15 mm from the source (where Table I gives no range)
    and 5 % of artifacts are brighter than usual (0.77-1.05), as in the study.
    """
    c = 1440.0 + 6.0 * float(rng.integers(0, 34))
    lateral = (-743 + float(rng.integers(0, 1487))) * 0.1e-3
    axial = (100 + float(rng.integers(0, 401))) * 0.2e-3
    source = Sphere(lateral, axial, float(rng.uniform(0.9, 2.1)) * 1e-3, float(rng.uniform(0.7, 1.1)))
    absorbers: list[Absorber] = [source]
    if rng.integers(0, 2):
        bright = rng.random() < 0.05
        amp = float(rng.uniform(0.77, 1.05) if bright else rng.uniform(0.01, 0.5))
        absorbers.append(random_reflection(source, amp, rng))
    return Scene(tuple(absorbers), c, float(rng.uniform(-5.0, 2.0)))


def bench_render(n_frames: int = 2000, batch: bool = False, seed: int = 0) -> float:
    """Frames per second of Table I scenes on this thread (numpy runs these kernels single-threaded)."""
    geometry = ProbeGeometry()
    rng = np.random.default_rng(seed)
    scenes = [random_scene(rng) for _ in range(n_frames)]
    render_frames(geometry, scenes[:_CHUNK_FRAMES], rng)           # warm the template cache
    t = time.perf_counter()
    if batch:
        render_frames(geometry, scenes, rng)
    else:
        for s in scenes:
            render_frame(geometry, s.absorbers, s.sound_speed_m_s, s.snr_db, rng, s.t0_s)
    return n_frames / (time.perf_counter() - t)


if __name__ == "__main__":
    print(f"render_frame : {bench_render(2000):8.0f} frames/s")
    print(f"render_frames: {bench_render(4000, batch=True):8.0f} frames/s")
