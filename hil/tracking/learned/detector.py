"""`LearnedDetector`: the trained network as a `Detector`; and the "most proximal waveform" rule.

With a waveform head in the weights file (`waveforms.py`), the network's peaks are placed by the
beamformer and labelled and scored by the head, and a frame in which the head finds no source gets
a second look at the network's weaker peaks, then one at the speed its strongest waveform measured
(`detector_config.SecondLookSettings` says why); without a head, the peaks are reported as they are.

Weights are checked against the `.sha256` beside them before they are loaded (a mismatch is an
error, not a warning), and loaded with `weights_only=True`. Inference runs under
`torch.inference_mode` on the CPU, on two torch threads where the process may use two cores (one
on a single core; the environment's `HIL_TORCH_THREADS` or the `threads` argument sets another
number). Then the frame's baseband for the placement is computed after the network, once it has
found a peak. On one thread the baseband is computed on a second thread while the network runs.
Why two threads and the baseband after: the network's larger convolutions run in 0.6-0.7 of their
one-thread time on two, which is more than the baseband beside it saves, and a baseband thread
beside two torch threads only contends with them for the cores. The network's outputs are the same
bits on one thread or two.

The network computes in bfloat16 where the CPU multiplies it natively (`precision="auto"`: AMX or
AVX512-BF16), and in float32 elsewhere, where bfloat16 would only be emulated. Why that is
allowed: bfloat16 moves the logits only slightly, the labels are the head's decision on many
features besides them, and the beamformer places every apex in float32 either way, so the
detections hardly change; a recording names the precision it ran with.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from drivers.interfaces import ChannelFrame
from hil.checksums import check_sidecar
from hil.tracking.amplitude import signal_amplitude
from hil.tracking.coherent import Band, baseband
from hil.tracking.detection import Detection, DetectionLabel, Detector
from hil.tracking.learned.detector_config import CONFIG_KEY, DETECTOR_CONFIG, check_saved
from hil.tracking.learned.model import (
    DTYPES,
    InferencePlan,
    ModelConfig,
    PANet,
    RawDetection,
    decode,
    fold_batch_norms,
    prepare_samples,
    resolve_precision,
    temporal_as_2d,
)
from hil.tracking.learned.waveforms import (
    Waveform,
    WaveformHead,
    locate_waveforms,
    placement_band,
    waveform_features,
)
from hil.tracking.sound_speed import fit_speed, with_measured_speed

__all__ = ["MODELS_DIR", "LearnedDetector", "ProximalRule", "default_threads", "default_weights"]

MODELS_DIR = Path(__file__).resolve().parents[1] / "models"
WEIGHTS_FORMAT = "hil-learned-v1"
_LABELS: tuple[DetectionLabel, DetectionLabel] = ("source", "artifact")


def default_weights(variant: str) -> Path:
    return MODELS_DIR / f"{variant}.pt"


class LearnedDetector:
    """The CenterNet-style network (`model.PANet`) behind the `Detector` interface."""

    def __init__(self, weights_path: Path | str, threads: int | None = None, threshold: float = 0.2,
                 max_detections: int = 6, name: str | None = None, use_head: bool = True,
                 min_probability: float = 0.1, max_peaks: int = 10, precision: str = "auto") -> None:
        path = Path(weights_path)
        self.precision = resolve_precision(precision)   # before the file is read: a bad name costs nothing
        if not path.is_file():
            raise ValueError(f"{path}: weights file not found")
        blob = path.read_bytes()
        self.checksum = hashlib.sha256(blob).hexdigest()
        check_sidecar(path, self.checksum)
        try:
            payload = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises several types for a bad file
            raise ValueError(f"{path}: not a weights file ({exc})") from None
        if not isinstance(payload, dict) or payload.get("format") != WEIGHTS_FORMAT:
            raise ValueError(f"{path}: format is not {WEIGHTS_FORMAT!r}")
        self.config = ModelConfig.from_dict(payload["config"])
        head = payload.get("waveform_head") if use_head else None
        if head is not None or (use_head and CONFIG_KEY in payload):
            check_saved(path, payload.get(CONFIG_KEY))    # the head reads features made under these settings
        self.detector_config = DETECTOR_CONFIG
        self.head = WaveformHead(head) if isinstance(head, dict) else None
        self.min_probability = min_probability
        # more network peaks when a second stage merges them (the head's, or the one being fitted)
        self.max_peaks = max_peaks if self.head is not None or not use_head else max_detections
        self.training = payload.get("training", {})
        self.name = name or str(payload.get("variant", self.config.variant))
        self.weights_path = path
        self.threshold = threshold
        self.max_detections = max_detections
        torch.set_num_threads(threads if threads is not None else default_threads())
        model = PANet(self.config)
        model.load_state_dict(payload["state_dict"])
        model.eval()
        fold_batch_norms(model)           # inference only: about 15 % of the network's time
        temporal_as_2d(model)             # inference only: 2-14 % more
        self.model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        # inference only: 9-13 % off the network, the same outputs; in bfloat16 (`precision`) about 20 % off detect
        self.forward = InferencePlan(self.model, DTYPES[self.precision])
        self._lock = threading.Lock()
        # the baseband's thread while the network runs on one (with a head only; the executor starts
        # it on the first submit)
        self._side = (ThreadPoolExecutor(max_workers=1, thread_name_prefix="hil-baseband")
                      if self.head is not None else None)

    def raw(self, frame: ChannelFrame) -> torch.Tensor:
        """The network's output (4, rows, lateral) for one frame."""
        x = prepare_samples(frame.samples, frame.fs_hz, frame.t0_s, self.config)
        with self._lock, torch.inference_mode():
            out: torch.Tensor = self.forward(torch.from_numpy(x)[None, None])[0]
        return out

    def network(self, frame: ChannelFrame) -> tuple[torch.Tensor, list[RawDetection]]:
        """The network's output and its peaks, strongest first (raw scores: the heat evidence)."""
        out = self.raw(frame)
        return out, decode(out, frame.sound_speed_m_s, self.config, self.threshold, self.max_peaks)

    def peaks(self, frame: ChannelFrame) -> list[RawDetection]:
        return self.network(frame)[1]

    def detect(self, frame: ChannelFrame) -> list[Detection]:
        if self._side is not None:
            band = placement_band(frame)
            # on one torch thread the baseband is computed beside the network (FFTs release the GIL);
            # on more, after it, where a peak needs it (the module's docstring says why)
            pending = self._side.submit(baseband, frame, band) if torch.get_num_threads() == 1 else None
            out, found = self.network(frame)
            iq = _Baseband(frame, band, pending)
            detections, waves = self._look(frame, found, out, iq.get() if found else None)
            if _has_source(detections):
                return detections
            # no source: a second look at the network's weaker peaks, then one at the measured speed
            # (`SecondLookSettings` says why), each where it can find something the first did not
            settings = self.detector_config.second_look
            weaker = (decode(out, frame.sound_speed_m_s, self.config, settings.threshold, self.max_peaks)
                      if settings.threshold < self.threshold else [])
            if weaker and weaker != found:
                again, weaker_waves = self._look(frame, weaker, out, iq.get())
                if _has_source(again):
                    return again
                waves = waves or weaker_waves
            measured = self._at_measured_speed(frame, waves, out, iq.get()) if waves else []
            return measured if _has_source(measured) else detections
        out, found = self.network(frame)
        return [
            Detection(_LABELS[d.cls], d.lateral_m, d.axial_m, min(max(d.score, 0.0), 1.0),
                      signal_amplitude(frame, d.lateral_m, d.axial_m))
            for d in found
        ]

    def _look(self, frame: ChannelFrame, peaks: list[RawDetection], out: torch.Tensor,
              iq: npt.NDArray[np.complex64] | None = None) -> tuple[list[Detection], list[Waveform]]:
        """The peaks placed, labelled by the head and fitted: the detections, and the waveforms behind them."""
        assert self.head is not None
        waves = locate_waveforms(frame, peaks, out, self.config, iq)
        probs = self.head.probabilities(waveform_features(frame, waves))
        found = []
        for w, p in zip(waves, probs, strict=True):
            k = int(np.argmax(p[:2]))
            if p[k] < self.min_probability:
                continue
            # the amplitude is read where the speed fit places it (`with_measured_speed`)
            found.append(Detection(_LABELS[k], w.apex.lateral_m, w.apex.axial_m, float(p[k]), 0.0))
        found.sort(key=lambda d: -d.score)
        placed = with_measured_speed(frame, found[: self.max_detections], iq, placement_band(frame),
                                     settings=self.detector_config.speed_fit)
        return placed, waves

    def _at_measured_speed(self, frame: ChannelFrame, waves: list[Waveform], out: torch.Tensor,
                           iq: npt.NDArray[np.complex64]) -> list[Detection]:
        """The network's peaks looked at with the speed the strongest fitted waveform measured as the
        header's (`SecondLookSettings` says why); nothing where that speed is the header's."""
        settings = self.detector_config.second_look
        band = placement_band(frame)
        for w in sorted(waves, key=lambda w: -w.strength):
            fit = fit_speed(iq, frame, band, w.apex.lateral_m, w.apex.axial_m, self.detector_config.speed_fit)
            if fit is None:
                continue
            if abs(fit.speed_m_s - frame.sound_speed_m_s) <= settings.measured_speed_min_difference_m_s:
                return []
            at_speed = dataclasses.replace(frame, sound_speed_m_s=fit.speed_m_s)
            peaks = (decode(out, fit.speed_m_s, self.config, self.threshold, self.max_peaks)
                     or decode(out, fit.speed_m_s, self.config, settings.threshold, self.max_peaks))
            return self._look(at_speed, peaks, out, iq)[0]
        return []


def _has_source(detections: list[Detection]) -> bool:
    return any(d.label == "source" for d in detections)


def default_threads() -> int:
    """The network's torch threads unless told: `HIL_TORCH_THREADS`, else two where the process may
    use two cores or more, else one. Why no more than two: the network's layers are small, and a
    third thread finds little left to share."""
    if "HIL_TORCH_THREADS" in os.environ:
        return int(os.environ["HIL_TORCH_THREADS"])
    # the cores this process may run on (Linux); elsewhere (macOS, Windows) the machine's
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 2 if cores >= 2 else 1


class _Baseband:
    """A frame's placement baseband: from the thread computing it beside the network, or computed
    here when first asked for; once per frame either way."""

    def __init__(self, frame: ChannelFrame, band: Band, pending: Future[npt.NDArray[np.complex64]] | None) -> None:
        self.frame, self.band, self.pending = frame, band, pending
        self.iq: npt.NDArray[np.complex64] | None = None

    def get(self) -> npt.NDArray[np.complex64]:
        if self.iq is None:
            self.iq = self.pending.result() if self.pending is not None else baseband(self.frame, self.band)
        return self.iq


class ProximalRule:
    """The earlier rule: the most proximal (shallowest) waveform above a score is the source.

    Wraps any detector: every detection of the inner detector scoring at least `min_score` is a
    candidate waveform, whatever its class; the shallowest becomes the only `source`, the others
    are reported as `artifact`s (the rule's assumption: reflections appear distal to the source).
    """

    def __init__(self, inner: Detector, name: str, min_score: float = 0.3) -> None:
        self.inner = inner
        self.name = name
        self.min_score = min_score
        # what a recording says of the detector: the inner one's weights and arithmetic
        self.checksum: str = getattr(inner, "checksum", "")
        self.precision: str = getattr(inner, "precision", "")

    def detect(self, frame: ChannelFrame) -> list[Detection]:
        found = [d for d in self.inner.detect(frame) if d.score >= self.min_score]
        if not found:
            return []
        first = min(range(len(found)), key=lambda k: found[k].axial_m)
        return [Detection("source" if k == first else "artifact", d.lateral_m, d.axial_m, d.score, d.amplitude)
                for k, d in enumerate(found)]
