"""Delay-and-sum baseline: beamform the channel data, pick the brightest well-separated blobs.

Why two stages: an image fine enough to place a tip to a tenth of a millimetre over the whole
90 x 110 mm field would cost a second per frame. The coarse stage beamforms the whole field on
a 0.5 mm grid through a precomputed sparse delay matrix; the fine stage re-images only a few
millimetres around each candidate, on a 0.2 mm grid with interpolated delays.

Both stages are coherent, on baseband IQ: the band-passed analytic signal is demodulated by a
carrier bin once per frame, a delay picks a baseband sample (nearest in the coarse stage, linear
in the fine one) and the carrier phase of the exact delay is restored per element. Summing
envelopes instead (incoherent) would tolerate a coarser grid, but its image of one source is a
fan of caustics at 10-20 % of the peak that buries any weaker second source.

Where a detection is placed: a uniformly heated sphere of diameter d sends one pulse from each
edge, so its one-way image is a ring of radius d / 2 of which the aperture sees the near and far
arcs: two blobs d / 2 in front of and behind the centre. The detection is the energy centroid
of everything above a fraction of the local maximum in the window, which lands on the centre,
not on whichever edge happens to be brighter.

Score = contrast term x coherence term. Contrast: the candidate's height over the coarse
image's background, z = (peak - median) / (1.4826 MAD), mapped through x^2 / (x^2 + k^2) with
x = max(z - z0, 0); it keeps rising, so a stronger source outranks a weaker one. Coherence: the
coherence factor |sum z_i| / sum |z_i| at the fine image's maximum, near 1 for a waveform that
follows a point's arrival curve, about 0.25-0.4 for the best noise peak of a frame and for
sidelobes and grating lobes; mapped linearly from `score_coherence`. Pure noise scores below
0.05; a tip at the study's lowest SNR (-5 dB) above 0.99. Last, each score is scaled by the
blob's contrast relative to the frame's strongest blob, so a weak artifact never outranks the
tip on confidence alone (which the selection rule relies on where amplitude is 0).
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import scipy.sparse

from drivers import probe
from drivers.interfaces import ChannelFrame
from hil.tracking.amplitude import DEFAULT_CENTRE_FREQUENCY_HZ
from hil.tracking.coherent import (
    MATCHED_FRACTIONAL_BANDWIDTH,
    Band,
    CoherentPatch,
    baseband,
    centroid,
    lateral_half_window_m,
    matched_band,
    patch,
)
from hil.tracking.detection import Detection
from hil.tracking.sound_speed import SPEED_FIT, with_measured_speed

__all__ = ["DasConfig", "DasImage", "DelayAndSumDetector"]



@dataclass(frozen=True)
class DasConfig:
    """Grid, filter and peak-picking settings; the defaults suit the P4-2v at 10-120 mm."""

    lateral_range_m: tuple[float, float] = (-45e-3, 45e-3)
    axial_range_m: tuple[float, float] = (10e-3, 120e-3)
    coarse_step_m: tuple[float, float] = (0.5e-3, 0.5e-3)          # (lateral, axial)
    refine_half_width_m: tuple[float, float] = (2.5e-3, 3.0e-3)    # (lateral, axial), at least
    screen_points: tuple[int, int] = (9, 11)                       # (lateral, axial)
    refine_points: tuple[int, int] = (25, 31)                      # (lateral, axial)
    centre_frequency_hz: float = DEFAULT_CENTRE_FREQUENCY_HZ
    fractional_bandwidth: float = MATCHED_FRACTIONAL_BANDWIDTH
    max_detections: int = 3
    max_candidates: int = 8                   # coarse peaks screened per frame, strongest first
    min_separation_m: float = 5e-3
    min_contrast: float = 5.0                 # robust z a coarse peak needs to be screened at all
    relative_threshold: float = 0.03          # of the strongest peak's height over background
    min_coherence: float = 0.3                # below it a candidate is a lobe or noise: dropped
    centroid_fraction: float = 0.3            # pixels above this fraction of the local max count
    score_z0: float = 3.0
    score_k: float = 5.0
    score_coherence: tuple[float, float] = (0.3, 0.7)   # coherence mapped linearly onto 0..1

    def __post_init__(self) -> None:
        if self.max_detections < 1 or self.max_candidates < self.max_detections:
            raise ValueError("need max_candidates >= max_detections >= 1")
        if min(self.coarse_step_m) <= 0 or min(*self.screen_points, *self.refine_points) < 3:
            raise ValueError("coarse steps must be positive and patches at least 3 x 3")
        (x0, x1), (z0, z1) = self.lateral_range_m, self.axial_range_m
        if not (x0 < x1 and 0 <= z0 < z1):
            raise ValueError("empty image grid")
        if not self.score_coherence[0] < self.score_coherence[1]:
            raise ValueError("score_coherence must be increasing")

    def grid_m(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """The coarse image's lateral and axial axes (m): both ends included, `coarse_step_m` apart."""
        (x0, x1), (z0, z1) = self.lateral_range_m, self.axial_range_m
        dx, dz = self.coarse_step_m
        lateral = x0 + dx * np.arange(math.floor((x1 - x0) / dx + 1e-9) + 1, dtype=np.float64)
        axial = z0 + dz * np.arange(math.floor((z1 - z0) / dz + 1e-9) + 1, dtype=np.float64)
        return lateral, axial


@dataclass(frozen=True)
class DasImage:
    """The coarse beamformed envelope (axial rows, lateral columns) and its axes, for display."""

    image: npt.NDArray[np.float32]
    lateral_m: npt.NDArray[np.float64]
    axial_m: npt.NDArray[np.float64]


@dataclass(frozen=True)
class _Acquisition:
    """What the delays depend on; frames that share it share delay tables."""

    fs_hz: float
    sound_speed_m_s: float
    element_pitch_m: float
    t0_s: float
    n_samples: int
    n_channels: int

    @classmethod
    def of(cls, frame: ChannelFrame) -> _Acquisition:
        return cls(frame.fs_hz, frame.sound_speed_m_s, frame.element_pitch_m, frame.t0_s,
                   frame.n_samples, frame.n_channels)

    @property
    def element_lateral_m(self) -> npt.NDArray[np.float64]:
        return probe.element_lateral_m(self.n_channels, self.element_pitch_m)


@dataclass(frozen=True)
class _Tables:
    acq: _Acquisition
    lateral_m: npt.NDArray[np.float64]
    axial_m: npt.NDArray[np.float64]
    # (pixels, samples * channels): at each element's nearest sample, the carrier phase of the
    # exact delay
    coarse: scipy.sparse.csr_matrix
    band: Band                                 # matched band-pass and the demodulating carrier bin


class DelayAndSumDetector:
    """One-way delay-and-sum beamformer with blob peak picking (`Detector`, name "das")."""

    name = "das"

    def __init__(self, config: DasConfig | None = None, cache_size: int = 2) -> None:
        self.config = config or DasConfig()
        self.speed_fit = SPEED_FIT               # `registry.make_detector` sets it for the rig's tip
        self._cache_size = cache_size            # a coarse table is about 30 MB
        self._tables: OrderedDict[_Acquisition, _Tables] = OrderedDict()
        self._lock = threading.Lock()

    # -- tables ------------------------------------------------------------------------------

    def _tables_for(self, acq: _Acquisition) -> _Tables:
        with self._lock:
            hit = self._tables.get(acq)
            if hit is not None:
                self._tables.move_to_end(acq)
                return hit
        tables = self._build_tables(acq)
        with self._lock:
            self._tables[acq] = tables
            while len(self._tables) > self._cache_size:
                self._tables.popitem(last=False)
        return tables

    def _build_tables(self, acq: _Acquisition) -> _Tables:
        cfg = self.config
        lateral, axial = cfg.grid_m()
        band = matched_band(acq.n_samples, acq.fs_hz, cfg.centre_frequency_hz, cfg.fractional_bandwidth)
        carrier_bin = band.carrier_bin
        xe = acq.element_lateral_m
        cols, vals = [], []
        counts = np.zeros(axial.size * lateral.size, dtype=np.int64)
        for iz, z in enumerate(axial):                 # row by row: bounded memory while building
            s = (np.hypot(lateral[:, None] - xe[None, :], z) / acq.sound_speed_m_s - acq.t0_s) * acq.fs_hz
            near = np.rint(s).astype(np.int64)
            valid = (near >= 0) & (near < acq.n_samples)
            counts[iz * lateral.size : (iz + 1) * lateral.size] = valid.sum(axis=1)
            cols.append((near * acq.n_channels + np.arange(acq.n_channels))[valid].astype(np.int32))
            turns = (s[valid] * (carrier_bin / acq.n_samples)) % 1.0
            vals.append(np.exp(2j * np.pi * turns).astype(np.complex64))
        indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        coarse = scipy.sparse.csr_matrix(
            (np.concatenate(vals), np.concatenate(cols), indptr),
            shape=(counts.size, acq.n_samples * acq.n_channels),
        )
        coarse.sort_indices()                 # memory order within a row: about 10 % faster
        return _Tables(acq, lateral, axial, coarse, band)

    # -- stages ------------------------------------------------------------------------------

    def image(self, frame: ChannelFrame) -> DasImage:
        """The coarse beamformed envelope the candidates are picked from."""
        t = self._tables_for(_Acquisition.of(frame))
        return DasImage(self._coarse(baseband(frame, t.band), t), t.lateral_m, t.axial_m)

    def _coarse(self, iq: npt.NDArray[np.complex64], t: _Tables) -> npt.NDArray[np.float32]:
        summed = np.asarray(t.coarse @ iq[: t.acq.n_samples].reshape(-1))
        img: npt.NDArray[np.float32] = np.abs(summed).astype(np.float32)
        return img.reshape(t.axial_m.size, t.lateral_m.size)

    def _candidates(self, img: npt.NDArray[np.float32], t: _Tables) -> list[tuple[float, float, float]]:
        """(lateral, axial, z) of well-separated local maxima, strongest first."""
        cfg = self.config
        sample = img[::2, ::2]                 # the background statistics need no more
        med = float(np.median(sample))
        spread = 1.4826 * float(np.median(np.abs(sample - med)))
        height = img - med
        top = float(height.max())
        if top <= 0:
            return []
        spread = max(spread, 1e-9 * top)
        floor = max(cfg.min_contrast * spread, cfg.relative_threshold * top)
        rows, cols = height.shape
        padded = np.pad(height, 1, constant_values=-np.inf)
        is_peak = height > floor
        for di in (0, 1, 2):                   # 3 x 3 local maxima; separation is enforced below
            for dj in (0, 1, 2):
                if (di, dj) != (1, 1):
                    is_peak &= height >= padded[di : di + rows, dj : dj + cols]
        iz, ix = np.nonzero(is_peak)
        order = np.argsort(-height[iz, ix], kind="stable")
        picked: list[tuple[float, float, float]] = []
        for j in order:
            x, z = float(t.lateral_m[ix[j]]), float(t.axial_m[iz[j]])
            if all(math.hypot(x - px, z - pz) >= cfg.min_separation_m for px, pz, _ in picked):
                picked.append((x, z, float(height[iz[j], ix[j]]) / spread))
                if len(picked) == cfg.max_candidates:
                    break
        return picked

    def _screen(
        self, iq: npt.NDArray[np.complex64], frame: ChannelFrame, t: _Tables, lateral_m: float, axial_m: float
    ) -> tuple[float, float] | None:
        """A cheap coherent patch around a coarse peak: its centroid, or None for a lobe or noise.

        The coarse peak may sit on a sidelobe, a grating lobe or a noise speckle; what tells
        them from a source is the coherence at the patch's brightest pixel.
        """
        p = self._patch(iq, frame, t, lateral_m, axial_m, self.config.screen_points)
        if p.coherence < self.config.min_coherence:
            return None
        return centroid(p, self.config.centroid_fraction)

    def _refine(
        self, iq: npt.NDArray[np.complex64], frame: ChannelFrame, t: _Tables, lateral_m: float, axial_m: float
    ) -> tuple[float, float, float]:
        """(lateral, axial, coherence): the fine patch's energy centroid around a screened point."""
        p = self._patch(iq, frame, t, lateral_m, axial_m, self.config.refine_points)
        x, z = centroid(p, self.config.centroid_fraction)
        return x, z, p.coherence

    def _patch(
        self, iq: npt.NDArray[np.complex64], frame: ChannelFrame, t: _Tables, lateral_m: float, axial_m: float,
        points: tuple[int, int],
    ) -> CoherentPatch:
        """Coherent image of a window around a point; the lateral window follows the resolution."""
        cfg = self.config
        n_x, n_z = points
        half_x = lateral_half_window_m(frame, lateral_m, axial_m, cfg.refine_half_width_m[0], cfg.centre_frequency_hz)
        half_z = cfg.refine_half_width_m[1]
        lat = lateral_m + np.linspace(-half_x, half_x, n_x)
        ax = axial_m + np.linspace(-half_z, half_z, n_z)
        return patch(iq, frame, t.band, lat, ax)

    def _score(self, contrast: float, coherence: float) -> float:
        """Contrast says a blob stands out of the background; coherence says it is a focused point."""
        cfg = self.config
        excess = max(contrast - cfg.score_z0, 0.0)
        from_contrast = excess * excess / (excess * excess + cfg.score_k * cfg.score_k)
        lo, hi = cfg.score_coherence
        from_coherence = min(max((coherence - lo) / (hi - lo), 0.0), 1.0)
        return from_contrast * from_coherence

    # -- Detector ----------------------------------------------------------------------------

    def detect(self, frame: ChannelFrame) -> list[Detection]:
        cfg = self.config
        t = self._tables_for(_Acquisition.of(frame))
        iq = baseband(frame, t.band)
        detections: list[Detection] = []
        contrasts: list[float] = []
        near = cfg.min_separation_m / 2

        def taken(x: float, z: float) -> bool:
            return any(math.hypot(x - d.lateral_m, z - d.axial_m) < near for d in detections)

        for x, z, contrast in self._candidates(self._coarse(iq, t), t):
            screened = self._screen(iq, frame, t, x, z)
            if screened is None or taken(*screened):
                continue           # a lobe, noise, or a stronger blob's flank leading back to it
            fx, fz, coherence = self._refine(iq, frame, t, *screened)
            if taken(fx, fz):
                continue
            # the amplitude is read where the speed fit places it (`with_measured_speed`)
            detections.append(Detection("source", fx, fz, self._score(contrast, coherence), 0.0))
            contrasts.append(contrast)
            if len(detections) == cfg.max_detections:
                break
        # A score is a confidence that this is *the* tip: a blob a third as bright as the frame's
        # brightest is a third as likely to be it, however far it stands out of the noise.
        strongest = max(contrasts, default=0.0)
        scored = [dataclasses.replace(d, score=d.score * min(1.0, c / strongest)) if strongest > 0 else d
                  for d, c in zip(detections, contrasts, strict=True)]
        return with_measured_speed(frame, scored, iq, t.band, settings=self.speed_fit,
                                   centre_frequency_hz=cfg.centre_frequency_hz)
