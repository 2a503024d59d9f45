"""`ExportedDetector`: a detector network of one's own, saved with `torch.export`, as a `Detector`.

DESIGN.md asks that any TorchScript model with the detectors' output can be plugged in. In torch
2.13 TorchScript is deprecated (`torch.jit.script`, `save` and `load` each warn and point to
`torch.export`), so the plug-in is its successor: a program saved by `torch.export.save`, a `.pt2`
file. A protocol names it as its detector (`tracking.detector: my_model.pt2`, relative to the
protocol file), and so do `hil detect --detector` and `hil evaluate --detectors` (relative to the
working directory).

The program's contract, checked on every frame (a breach is an error naming the file, not a
guess):
- inputs: `channel_data`, float32 (1, 1, samples, channels), the counts as recorded; `meta`,
  float32 (4,): fs_hz, sound_speed_m_s, element_pitch_m, t0_s (element i at lateral
  (i - (channels - 1) / 2) * pitch, depth 0; sample n at t0_s + n / fs_hz after the pulse);
- output: float32 (N, 4), one row per detection: label (0 source, 1 artifact), lateral_m and
  axial_m in the probe frame, score in 0..1. Rows with score 0 are padding, so a program may
  return a fixed number of rows.

Amplitude and selection stay with the tracking layer (`signal_amplitude`, `select_tip`), as for
every detector. A `.sha256` beside the file (the `sha256sum` format) is checked before loading,
as for the shipped weights; the file's checksum goes into each recording's metadata. Load only
programs you trust: torch 2.13's `torch.export.load` unpickles a program's custom objects without
`weights_only`'s restriction, so a `.pt2` can run code; the `.sha256` pins the one you checked.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from drivers.interfaces import ChannelFrame
from drivers.probe import P4_2V
from hil.checksums import check_sidecar, sha256_file
from hil.tracking.detection import Detection, DetectionLabel
from hil.tracking.sound_speed import SPEED_FIT, with_measured_speed

__all__ = ["EXPORTED_SUFFIX", "ExportedDetector", "is_exported"]

EXPORTED_SUFFIX = ".pt2"
_LABELS: tuple[DetectionLabel, DetectionLabel] = ("source", "artifact")


def is_exported(name: str) -> bool:
    """Whether a detector name is a path to an exported program rather than a registered name."""
    return name.lower().endswith(EXPORTED_SUFFIX)


class ExportedDetector:
    """A `torch.export` program behind the `Detector` interface (contract: the module docstring)."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path).resolve()
        self.name = str(self.path)
        self.speed_fit = SPEED_FIT               # `registry.make_detector` sets it for the rig's tip
        if not self.path.is_file():
            raise ValueError(f"{self.path}: exported program not found")
        self.checksum = sha256_file(self.path)
        check_sidecar(self.path, self.checksum)
        try:
            program = torch.export.load(self.path)
        except Exception as exc:  # torch raises several types for a file that is not a program
            raise ValueError(f"{self.path}: not a torch.export program ({type(exc).__name__}: {exc})") from None
        n_inputs = len(program.graph_signature.user_inputs)
        if n_inputs != 2:
            raise ValueError(f"{self.path}: the program takes {n_inputs} inputs; the contract is 2 "
                             "(channel_data (1, 1, samples, channels), meta (4,))")
        self._module = program.module()
        self.frame_shape = _declared_frame_shape(program)
        if self.frame_shape is not None:
            # before anything moves: a program whose output has the wrong form fails here, on a silent
            # frame of the shape it was exported for, not on the first frame of a run
            with torch.inference_mode():
                probe = self._module(torch.zeros(1, 1, *self.frame_shape),
                                     torch.tensor([P4_2V.fs_hz, 1540.0, P4_2V.pitch_m, 0.0]))
            _check_form(self.path, probe)

    def detect(self, frame: ChannelFrame) -> list[Detection]:
        x = torch.from_numpy(np.ascontiguousarray(frame.samples, dtype=np.float32))[None, None]
        meta = torch.tensor([frame.fs_hz, frame.sound_speed_m_s, frame.element_pitch_m, frame.t0_s],
                            dtype=torch.float32)
        try:
            with torch.inference_mode():
                out = self._module(x, meta)
        except Exception as exc:  # a program exported for another frame shape raises here
            raise ValueError(f"{self.path}: the program refused a frame of {frame.n_samples} samples x "
                             f"{frame.n_channels} channels ({type(exc).__name__}: {exc})") from None
        _check_form(self.path, out)
        found = []
        for label, lateral_m, axial_m, score in out.detach().to(torch.float64).tolist():
            if score == 0.0:
                continue                                              # padding
            if not all(math.isfinite(v) for v in (label, lateral_m, axial_m, score)):
                raise ValueError(f"{self.path}: the program returned a non-finite detection "
                                 f"{[label, lateral_m, axial_m, score]}")
            if label not in (0.0, 1.0) or not 0.0 < score <= 1.0 or axial_m < 0.0:
                raise ValueError(f"{self.path}: detection {[label, lateral_m, axial_m, score]}: label must be 0 "
                                 "(source) or 1 (artifact), score in 0..1, axial_m >= 0")
            # the amplitude is read where the speed fit places it (`with_measured_speed`)
            found.append(Detection(_LABELS[int(label)], lateral_m, axial_m, score, 0.0))
        return with_measured_speed(frame, found, focus_first=True, settings=self.speed_fit)


def _check_form(path: Path, out: object) -> None:
    if not isinstance(out, torch.Tensor) or out.dim() != 2 or out.shape[1] != 4:
        shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
        raise ValueError(f"{path}: the program returned {shape}; the contract is a (N, 4) tensor of "
                         "label, lateral_m, axial_m, score")


def _declared_frame_shape(program: torch.export.ExportedProgram) -> tuple[int, int] | None:
    """(samples, channels) of the channel data the program was exported for, when they are fixed."""
    first = program.graph_signature.user_inputs[0]
    for node in program.graph.nodes:
        if node.op == "placeholder" and node.name == first:
            shape = tuple(getattr(node.meta.get("val"), "shape", ()))
            if len(shape) == 4 and all(isinstance(d, int) for d in shape):
                return int(shape[2]), int(shape[3])
    return None
