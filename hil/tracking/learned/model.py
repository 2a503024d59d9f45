"""A small CenterNet-style network on raw channel data, built for a 2-core CPU at 10 Hz.

Why this shape and not the study's Faster R-CNN / ResNet-101 (92 ms per frame on a GPU): one
frame holds at most a handful of waveforms, each a smooth arrival curve whose apex is the
label, so a dense single-stage output (a per-class heatmap plus sub-cell offsets) needs no
proposals, no ROI pooling and no ImageNet backbone.

Input: raw counts, (batch, 1, samples, channels) on the model's canonical time grid (sample n at
n / fs after the pulse; `prepare_frame` resamples any frame onto it). The forward pass divides each
frame by its own largest absolute value, so the relative amplitudes of the waveforms in a frame
(what tells a faint artifact from the tip) are kept and the absolute gain is not.

Layers:
- a learned filter bank along time with stride 4 (16 taps, 8 filters: a band-pass / quadrature
  pair bank that downsamples without losing the carrier phase), BN, ReLU;
- two convolutions across elements, (3 x 4, stride 4) then (3 x 3, stride 2): 64 -> 8 element
  groups (run channels-last: oneDNN is 2-5 times faster on these small convolutions then);
- the lateral dimension folded into the channels, so that every output lateral cell, including
  the cells far beyond the aperture, can draw on every element group: the study pads the channel
  data laterally for the same reason (an apex outside the aperture is extrapolated from the
  visible part of its arrival curve);
- a small temporal pyramid of 1-D convolutions (rows / 2, / 4, / 8, merged back by linear
  upsampling and addition), which gives each output row a view of the curve's tilt over the next
  ~60 rows (large dilations would do the same but are slow in oneDNN's 1-D path);
- a 1 x 1 head: per lateral cell, 2 class logits (source, artifact) and 2 offsets (row, lateral).

Output coordinates: a waveform is anchored at (its first arrival time, its apex lateral): the
time is visible in the data even when the apex is not; given the lateral position and the
sound speed the apex depth follows exactly: z = sqrt((c t)^2 - (x - e)^2), e the element
nearest x (clipped to the array). Rows are `axial_stride` samples; lateral cells
`lateral_cell_m` wide over `lateral_range_m`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import get_args

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import nn

from drivers import probe
from drivers.probe import P4_2V
from hil.config import Precision

__all__ = [
    "PRECISIONS",
    "InferencePlan",
    "ModelConfig",
    "PANet",
    "RawDetection",
    "decode",
    "encode_targets",
    "evidence_at",
    "first_arrival_s",
    "fold_batch_norms",
    "native_bfloat16",
    "prepare_samples",
    "resolve_precision",
    "temporal_as_2d",
]


@dataclass(frozen=True)
class ModelConfig:
    n_channels: int = P4_2V.n_elements
    n_samples: int = 1024
    fs_hz: float = P4_2V.fs_hz
    pitch_m: float = P4_2V.pitch_m
    axial_stride: int = 4
    lateral_range_m: tuple[float, float] = (-78e-3, 78e-3)
    lateral_cell_m: float = 2e-3
    stem_filters: int = 8
    widths: tuple[int, int] = (32, 32)
    head_width: int = 128
    levels: int = 3                   # temporal pyramid: rows / 2, / 4, / 8
    sigma_rows: float = 1.0           # target Gaussians, in rows and lateral cells
    sigma_cells: float = 0.7
    variant: str = "amplitude_aware"
    extra: dict[str, float] = field(default_factory=dict)

    @property
    def n_rows(self) -> int:
        return self.n_samples // self.axial_stride

    @property
    def n_lateral(self) -> int:
        lo, hi = self.lateral_range_m
        return round((hi - lo) / self.lateral_cell_m)

    @property
    def element_lateral_m(self) -> npt.NDArray[np.float64]:
        return probe.element_lateral_m(self.n_channels, self.pitch_m)

    def to_dict(self) -> dict[str, object]:
        d = asdict(self)
        d["lateral_range_m"] = list(self.lateral_range_m)
        d["widths"] = list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, object]) -> ModelConfig:
        kw = dict(d)
        for key in ("lateral_range_m", "widths"):
            if key in kw:
                kw[key] = tuple(kw[key])  # type: ignore[arg-type]
        return cls(**kw)  # type: ignore[arg-type]


class PANet(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.n_channels % 8 or cfg.n_samples % cfg.axial_stride:
            raise ValueError("n_channels must be a multiple of 8 and n_samples of axial_stride")
        self.cfg = cfg
        w1, w2 = cfg.widths
        s = cfg.axial_stride
        taps = 4 * s
        self.stem = nn.Sequential(
            nn.Conv2d(1, cfg.stem_filters, (taps, 1), stride=(s, 1), padding=((taps - s) // 2, 0), bias=False),
            nn.BatchNorm2d(cfg.stem_filters), nn.ReLU(inplace=True),
        )
        self.lateral = nn.Sequential(
            nn.Conv2d(cfg.stem_filters, w1, (3, 4), stride=(1, 4), padding=(1, 0), bias=False), nn.BatchNorm2d(w1),
            nn.ReLU(inplace=True),
            nn.Conv2d(w1, w2, 3, stride=(1, 2), padding=1, bias=False), nn.BatchNorm2d(w2), nn.ReLU(inplace=True),
        )
        folded = w2 * (cfg.n_channels // 8)
        h = cfg.head_width
        self.fold = nn.Sequential(nn.Conv1d(folded, h, 3, padding=1, bias=False), nn.BatchNorm1d(h),
                                  nn.ReLU(inplace=True))
        def conv(stride: int = 1) -> nn.Sequential:
            return nn.Sequential(nn.Conv1d(h, h, 3, stride=stride, padding=1, bias=False), nn.BatchNorm1d(h),
                                 nn.ReLU(inplace=True))

        self.local = conv()
        self.down = nn.ModuleList(conv(2) for _ in range(cfg.levels))
        self.bottom = conv()
        self.merge = conv()
        self.head = nn.Conv1d(h, 4 * cfg.n_lateral, 1)
        self.temporal_2d = False          # `temporal_as_2d` (inference) runs the 1-D layers as 2-D ones
        bias = self.head.bias
        assert bias is not None
        with torch.no_grad():
            bias.zero_()
            bias[: 2 * cfg.n_lateral].fill_(-2.19)     # heat prior 0.1
            bias[2 * cfg.n_lateral :].fill_(0.5)       # offsets start mid-cell

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 1, S, C) counts -> (B, 4, rows, lateral): source logit, artifact logit, row off, lateral off."""
        scale = x.abs().amax(dim=(2, 3), keepdim=True).clamp_min(1e-12)
        y = self.stem(x / scale).contiguous(memory_format=torch.channels_last)
        y = self.lateral(y)                               # (B, w2, rows, 8)
        b, c, r, w = y.shape
        if self.temporal_2d:
            # (B, 8 * w2, 1, rows) channels-last, channels ordered (element group, filter): a view of
            # the channels-last output, no copy; `temporal_as_2d` reordered the fold's inputs to match
            y = y.permute(0, 2, 3, 1).reshape(b, r, w * c).transpose(1, 2)[:, :, None, :]
        else:                                             # (B, w2 * 8, rows), ordered (filter, group)
            y = y.permute(0, 1, 3, 2).reshape(b, c * w, r)
        y = self.fold(y)
        y = self.local(y)
        skips = [y]
        for block in self.down:
            skips.append(block(skips[-1]))
        z = self.bottom(skips[-1])
        for skip in reversed(skips[:-1]):
            z = skip + _upsample(z, skip.shape[-1])
        y = self.merge(z)
        out: torch.Tensor = self.head(y)                  # (B, 4 * L, rows), or (B, 4 * L, 1, rows)
        return out.reshape(b, 4, self.cfg.n_lateral, r).transpose(2, 3)


PRECISIONS: tuple[str, ...] = get_args(Precision)   # what a protocol's `tracking.precision` may say
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def native_bfloat16() -> bool:
    """Whether this CPU multiplies bfloat16 in hardware (AMX tiles or AVX512-BF16).

    Why ask: there oneDNN runs this network in bfloat16 in about 0.6 of its float32 time; on a CPU
    without them bfloat16 is emulated and slower than float32. Asked through torch's CPU-feature
    probes, which are private: where they are missing the answer is no (float32).
    """
    cpu = torch.cpu
    try:
        return bool(torch.backends.mkldnn.is_available()  # type: ignore[no-untyped-call]
                    and (cpu._is_amx_tile_supported() or cpu._is_avx512_bf16_supported()))
    except AttributeError:
        return False


def resolve_precision(precision: str) -> str:
    """`auto` -> `bfloat16` where the CPU multiplies it natively, else `float32`; the others as they are."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r} is not one of {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "bfloat16" if native_bfloat16() else "float32"
    return precision


def _upsample(z: torch.Tensor, n: int) -> torch.Tensor:
    """Linear upsampling along the last axis of (B, C, rows) or (B, C, 1, rows)."""
    if z.dim() == 4:
        return F.interpolate(z, size=(1, n), mode="bilinear", align_corners=False)
    return F.interpolate(z, size=n, mode="linear", align_corners=False)


def temporal_as_2d(model: PANet) -> PANet:
    """Run the temporal part's 1-D convolutions as (1 x k) 2-D ones on channels-last tensors, in place.

    Inference only, after `fold_batch_norms`: oneDNN's 2-D channels-last path took 2-14 % off this
    network in A/B runs here, and the strided 1-D convolutions fall back to a slow path. The fold's
    input channels are reordered to (element group, filter), so that its input is a view of the
    lateral stage's channels-last output: two copies fewer, 7-10 % off the network in same-process
    A/B runs. The same arithmetic; outputs differ from the 1-D path by float rounding (under 1e-5
    in the logits).
    """
    w2, groups = model.cfg.widths[1], model.cfg.n_channels // 8
    # the fold's input channel k in the 2-D layout (group g, filter f: k = g * w2 + f) is channel
    # f * groups + g of the 1-D layout
    fold_order = (torch.arange(w2)[None, :] * groups + torch.arange(groups)[:, None]).reshape(-1)

    def as_2d(conv: nn.Conv1d, input_order: torch.Tensor | None = None) -> nn.Conv2d:
        out = nn.Conv2d(conv.in_channels, conv.out_channels, (1, conv.kernel_size[0]), stride=(1, conv.stride[0]),
                        padding=(0, int(conv.padding[0])), bias=conv.bias is not None)
        weight = conv.weight if input_order is None else conv.weight[:, input_order]
        with torch.no_grad():
            out.weight.copy_(weight[:, :, None, :])
            if conv.bias is not None and out.bias is not None:
                out.bias.copy_(conv.bias)
        converted: nn.Conv2d = out.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        return converted

    if any(isinstance(m, nn.BatchNorm1d) for m in model.modules()):
        raise ValueError("temporal_as_2d needs the batch norms folded first (fold_batch_norms)")
    for seq in [model.fold, model.local, *model.down, model.bottom, model.merge]:
        assert isinstance(seq, nn.Sequential)
        for k, layer in enumerate(seq):
            if isinstance(layer, nn.Conv1d):
                seq[k] = as_2d(layer, fold_order if seq is model.fold else None)
    model.head = as_2d(model.head)  # type: ignore[assignment]
    model.temporal_2d = True
    return model


_ConvStep = tuple[torch.Tensor, torch.Tensor | None, tuple[int, ...], tuple[int, ...], bool]


class InferencePlan:
    """A `PANet` prepared by `fold_batch_norms` and `temporal_as_2d`, run as plain `F.conv2d` calls.

    Why: the same kernels on the same weights, without the modules' dispatch around each of the
    ~40 layers a frame (hooks, `Sequential` iteration, attribute lookups), which is a measurable
    share of a few-millisecond frame; the outputs are bit-identical to the modules'. Inference
    only: the plan knows nothing of training.

    `dtype`: float32 runs on the model's own weights, bit for bit as the modules do; bfloat16
    runs on bfloat16 copies of them (the frame is scaled in float32 first, the output is float32),
    which CPUs with AMX or AVX512-BF16 multiply natively (see `resolve_precision`).
    """

    def __init__(self, model: PANet, dtype: torch.dtype = torch.float32) -> None:
        if not model.temporal_2d:
            raise ValueError("InferencePlan needs the inference graph: fold_batch_norms, then temporal_as_2d")
        if dtype not in (torch.float32, torch.bfloat16):
            raise ValueError(f"InferencePlan runs in float32 or bfloat16, not {dtype}")
        self.cfg = model.cfg
        self.dtype = dtype

        def steps(seq: nn.Module) -> list[_ConvStep]:
            layers = [layer for layer in (seq if isinstance(seq, nn.Sequential) else [seq])
                      if not isinstance(layer, nn.Identity)]
            out: list[_ConvStep] = []
            for k, layer in enumerate(layers):
                if isinstance(layer, nn.Conv2d):
                    relu = k + 1 < len(layers) and isinstance(layers[k + 1], nn.ReLU)
                    bias = layer.bias.detach().to(dtype) if layer.bias is not None else None
                    out.append((layer.weight.detach().to(dtype), bias, tuple(layer.stride), tuple(layer.padding),  # type: ignore[arg-type]
                                relu))
                elif not isinstance(layer, nn.ReLU):
                    raise ValueError(f"InferencePlan cannot run {type(layer).__name__}")
            return out

        self.stem, self.lateral = steps(model.stem), steps(model.lateral)
        self.fold, self.local = steps(model.fold), steps(model.local)
        self.down = [steps(block) for block in model.down]
        self.bottom, self.merge, self.head = steps(model.bottom), steps(model.merge), steps(model.head)

    @staticmethod
    def _run(steps: list[_ConvStep], y: torch.Tensor) -> torch.Tensor:
        for weight, bias, stride, padding, relu in steps:
            y = F.conv2d(y, weight, bias, stride, padding)
            if relu:
                y = torch.relu_(y)
        return y

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 1, S, C) counts -> (B, 4, rows, lateral), as `PANet.forward`."""
        run = self._run
        scale = x.abs().amax(dim=(2, 3), keepdim=True).clamp_min(1e-12)
        y = (x / scale).to(self.dtype)
        y = run(self.stem, y).contiguous(memory_format=torch.channels_last)
        y = run(self.lateral, y)
        b, c, r, w = y.shape
        y = y.permute(0, 2, 3, 1).reshape(b, r, w * c).transpose(1, 2)[:, :, None, :]   # as PANet.forward's 2-D path
        y = run(self.local, run(self.fold, y))
        skips = [y]
        for block in self.down:
            skips.append(run(block, skips[-1]))
        z = run(self.bottom, skips[-1])
        for skip in reversed(skips[:-1]):
            z = skip + _upsample(z, skip.shape[-1])
        out = run(self.head, run(self.merge, z)).to(torch.float32)
        return out.reshape(b, 4, self.cfg.n_lateral, r).transpose(2, 3)


def fold_batch_norms(model: nn.Module) -> nn.Module:
    """Fold every eval-mode batch norm that follows a convolution in a Sequential into it, in place.

    conv(x) * g + b with g = gamma / sqrt(var + eps), b = beta - mean * g: the same outputs (to
    float rounding) with one pass over the activations fewer per layer.
    """
    for seq in [m for m in model.modules() if isinstance(m, nn.Sequential)]:
        layers = list(seq)
        for k in range(len(layers) - 1):
            conv, bn = layers[k], layers[k + 1]
            if not (isinstance(conv, nn.Conv1d | nn.Conv2d) and isinstance(bn, nn.BatchNorm1d | nn.BatchNorm2d)):
                continue
            assert bn.running_var is not None and bn.running_mean is not None
            with torch.no_grad():
                g = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                conv.weight.mul_(g.view(-1, *([1] * (conv.weight.dim() - 1))))
                bias = bn.bias - bn.running_mean * g
                if conv.bias is not None:
                    bias = bias + conv.bias * g
                conv.bias = nn.Parameter(bias)
            seq[k + 1] = nn.Identity()
    return model


def prepare_samples(
    samples: npt.NDArray[np.generic], fs_hz: float, t0_s: float, cfg: ModelConfig
) -> npt.NDArray[np.float32]:
    """A (samples, channels) frame on the model's time grid (n / fs_model, n < n_samples), float32.

    Linear interpolation when the rate or t0 differs; zeros where the frame has no data.
    """
    if samples.ndim != 2:
        raise ValueError(f"a frame must be 2-D (samples, channels), not {samples.shape}")
    n_s, n_ch = samples.shape
    if n_ch != cfg.n_channels:
        raise ValueError(f"the model expects {cfg.n_channels} channels, the frame has {n_ch}")
    x = samples.astype(np.float32, copy=False)
    shift = t0_s * fs_hz
    same_rate = math.isclose(fs_hz, cfg.fs_hz, rel_tol=1e-9)
    if same_rate and n_s == cfg.n_samples and abs(shift) < 1e-6:
        return x if x is not samples else x.copy()    # the model's own grid: nothing to move
    out = np.zeros((cfg.n_samples, n_ch), dtype=np.float32)
    if same_rate and abs(shift - round(shift)) < 1e-6:
        k = round(shift)              # frame sample j is model sample j + k
        lo, hi = max(0, k), min(cfg.n_samples, n_s + k)
        if hi > lo:
            out[lo:hi] = x[lo - k : hi - k]
        return out
    pos = (np.arange(cfg.n_samples) / cfg.fs_hz - t0_s) * fs_hz
    ok = (pos >= 0) & (pos <= n_s - 1)
    p = pos[ok]
    i0 = np.minimum(np.floor(p).astype(np.int64), max(n_s - 2, 0))
    frac = (p - i0).astype(np.float32)[:, None]
    if n_s == 1:
        out[ok] = x[0]
        return out
    out[ok] = x[i0] * (1 - frac) + x[i0 + 1] * frac
    return out


def _nearest_element(lateral_m: npt.ArrayLike, cfg: ModelConfig) -> npt.NDArray[np.float64]:
    xe = cfg.element_lateral_m
    idx = np.clip(np.rint(probe.element_index(np.asarray(lateral_m, dtype=np.float64), cfg.n_channels, cfg.pitch_m)),
                  0, cfg.n_channels - 1)
    near: npt.NDArray[np.float64] = np.asarray(xe[idx.astype(np.int64)], dtype=np.float64)
    return near


def first_arrival_s(lateral_m: npt.ArrayLike, axial_m: npt.ArrayLike, c: npt.ArrayLike,
                    cfg: ModelConfig) -> npt.NDArray[np.float64]:
    """One-way time from (lateral, axial) to the nearest element: the anchor row's time."""
    x = np.asarray(lateral_m, dtype=np.float64)
    dx = x - _nearest_element(x, cfg)
    return np.asarray(np.hypot(dx, np.asarray(axial_m, dtype=np.float64)) / np.asarray(c, dtype=np.float64))


def encode_targets(
    frames: npt.NDArray[np.int64], classes: npt.NDArray[np.int64], lateral_m: npt.NDArray[np.float64],
    axial_m: npt.NDArray[np.float64], c: npt.NDArray[np.float64], n_frames: int, cfg: ModelConfig,
    row_offset: npt.NDArray[np.int64] | None = None, n_rows: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Heatmap targets (B, 2, R, L), offset targets (B, 2, R, L) and the positive mask (B, R, L).

    `row_offset` (per label, rows) and `n_rows`: targets for a crop of the time axis starting at
    that row. Labels whose anchor falls off the grid (apex time past the recording or the crop,
    lateral past the range) are dropped: they cannot be detected there.
    """
    R, L = n_rows or cfg.n_rows, cfg.n_lateral
    heat = torch.zeros(n_frames, 2, R, L)
    offs = torch.zeros(n_frames, 2, R, L)
    mask = torch.zeros(n_frames, R, L, dtype=torch.bool)
    u = first_arrival_s(lateral_m, axial_m, c, cfg) * cfg.fs_hz / cfg.axial_stride
    if row_offset is not None:
        u = u - row_offset
    v = (lateral_m - cfg.lateral_range_m[0]) / cfg.lateral_cell_m
    i, j = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    keep = (i >= 0) & (i < R) & (j >= 0) & (j < L)
    rows = torch.arange(R, dtype=torch.float32)[:, None]
    cols = torch.arange(L, dtype=torch.float32)[None, :]
    for k in np.flatnonzero(keep):
        f, cls = int(frames[k]), int(classes[k])
        g = torch.exp(-0.5 * (((rows - float(i[k])) / cfg.sigma_rows) ** 2
                              + ((cols - float(j[k])) / cfg.sigma_cells) ** 2))
        torch.maximum(heat[f, cls], g, out=heat[f, cls])
        heat[f, cls, i[k], j[k]] = 1.0
        offs[f, 0, i[k], j[k]] = float(u[k] - i[k])
        offs[f, 1, i[k], j[k]] = float(v[k] - j[k])
        mask[f, i[k], j[k]] = True
    return heat, offs, mask


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss, normalised by the number of positives."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1.0).float()
    neg = 1.0 - pos
    pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos).sum()
    neg_loss = -(torch.log(1 - p) * p**2 * (1 - target) ** 4 * neg).sum()
    return (pos_loss + neg_loss) / pos.sum().clamp_min(1.0)


def loss_terms(out: torch.Tensor, heat: torch.Tensor, offs: torch.Tensor, mask: torch.Tensor
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """(heatmap focal loss, offset L1 at the positive cells)."""
    hm = focal_loss(out[:, :2], heat)
    m = mask[:, None].expand(-1, 2, -1, -1)
    n = mask.sum().clamp_min(1)
    off = (out[:, 2:] - offs).abs()[m].sum() / n
    return hm, off


@dataclass(frozen=True)
class RawDetection:
    cls: int                 # 0 source, 1 artifact
    lateral_m: float
    axial_m: float
    score: float
    evidence: tuple[float, float] = (0.0, 0.0)   # (source, artifact) heat mass at the peak, 0..1
    first_arrival_s: float = 0.0                  # the anchor: one-way time to the nearest element


MASS_WINDOW = (3, 3)        # (rows, lateral cells) summed for a detection's score


def target_mass(cfg: ModelConfig, window: tuple[int, int] = MASS_WINDOW) -> float:
    """Sum of a target Gaussian over `window` cells around its centre: a perfect peak's evidence."""
    rows = sum(math.exp(-0.5 * (k / cfg.sigma_rows) ** 2) for k in range(-(window[0] // 2), window[0] // 2 + 1))
    cols = sum(math.exp(-0.5 * (k / cfg.sigma_cells) ** 2) for k in range(-(window[1] // 2), window[1] // 2 + 1))
    return rows * cols


_NEIGHBOURS = np.array([(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1)])    # 3 x 3, centre at 4


def _window_heat(logits: npt.NDArray[np.floating], rows: npt.NDArray[np.int64],
                 cols: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    """Heat of both classes in the 3 x 3 cells around each (row, col) of logits (2, R, L): (2, cells, 9);
    zero beyond the map.

    Indices are clipped and masked rather than the map padded: a padded copy of the map per call
    cost more than the rest of the decode. Both classes in one gather: the local-maximum test needs
    a candidate's own class, its evidence both.
    """
    n_rows, n_cols = logits.shape[1:]
    r = rows[:, None] + _NEIGHBOURS[None, :, 0]
    c = cols[:, None] + _NEIGHBOURS[None, :, 1]
    inside = (r >= 0) & (r < n_rows) & (c >= 0) & (c < n_cols)
    # np.minimum / np.maximum: np.clip's wrapper cost more than the indexing here
    values = logits[:, np.minimum(np.maximum(r, 0), n_rows - 1), np.minimum(np.maximum(c, 0), n_cols - 1)]
    heat: npt.NDArray[np.float64] = np.where(inside, 1.0 / (1.0 + np.exp(-values.astype(np.float64))), 0.0)
    return heat


def _class_mass(window: npt.NDArray[np.float64], perfect: float) -> npt.NDArray[np.float64]:
    """(2, cells): each class's heat in `_window_heat`'s windows over a perfect peak's (`target_mass`), 0..1."""
    clipped: npt.NDArray[np.float64] = np.clip(window.sum(axis=2) / perfect, 0.0, 1.0)
    return clipped


def evidence_at(out: torch.Tensor, lateral_m: float, axial_m: float, sound_speed_m_s: float,
                cfg: ModelConfig) -> tuple[float, float]:
    """(source, artifact) heat mass of the network output (4, R, L) at the anchor cell of an apex.

    What the network says about a place, whether or not it made a peak there. Scalar arithmetic
    and one 3 x 3 slice: asked a few times per frame, the vectorised path's overheads cost 0.2 ms.
    """
    n = cfg.n_channels
    nearest = min(max(round(probe.element_index(lateral_m, n, cfg.pitch_m)), 0), n - 1)
    dx = lateral_m - probe.lateral_of_element_m(nearest, n, cfg.pitch_m)
    u = math.hypot(dx, axial_m) / sound_speed_m_s * cfg.fs_hz / cfg.axial_stride
    v = (lateral_m - cfg.lateral_range_m[0]) / cfg.lateral_cell_m
    i, j = math.floor(u), math.floor(v)
    if not (0 <= i < cfg.n_rows and 0 <= j < cfg.n_lateral):
        return 0.0, 0.0
    window = out.detach().numpy()[:2, max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2].astype(np.float64)
    heat = (1.0 / (1.0 + np.exp(-window))).sum(axis=(1, 2)) / target_mass(cfg)
    return min(float(heat[0]), 1.0), min(float(heat[1]), 1.0)


def decode(out: torch.Tensor, sound_speed_m_s: float, cfg: ModelConfig, threshold: float = 0.3,
           max_detections: int = 6, min_separation_m: float = 3e-3, score_mode: str = "mass",
           ) -> list[RawDetection]:
    """Detections of one frame's output (4, R, L).

    Candidates: 3 x 3 local maxima of each class's heatmap whose peak exceeds `threshold`. Score:
    with `score_mode="mass"`, the heat summed over `MASS_WINDOW` (3 x 3 cells) around the peak
    over what a perfect prediction of the target Gaussian holds there, clipped to 0..1 (a peak
    whose centre falls between two cells splits its probability between them; the sum does not).
    A wider window (3 x 7, the lateral ridge of an apex outside the aperture) was tried: its
    score separated right from wrong detections worse (top-bin precision 0.55 against 0.91).
    With `"peak"`, the peak probability. Strongest first, a candidate within `min_separation_m` of a
    stronger one (of either class: one waveform is one detection) is dropped.
    """
    if not 0.0 < threshold < 1.0:
        raise ValueError(f"threshold must lie in (0, 1), not {threshold}")
    o = out.detach().numpy()
    # numpy, and only at the cells above the threshold: a dozen whole-map torch ops cost 2 ms
    above = np.flatnonzero(o[:2] > math.log(threshold / (1.0 - threshold)))   # 1-D: 5 x faster than argwhere
    if above.size == 0:
        return []
    cls, cell = np.divmod(above, o.shape[1] * o.shape[2])                      # (class, row, col), C order
    row, col = np.divmod(cell, o.shape[2])
    window = _window_heat(o[:2], row, col)                       # (2, candidates, 9)
    own = window[cls, np.arange(cls.size)]
    keep = own[:, 4] >= own.max(axis=1)                          # 3 x 3 local maxima of the candidate's class
    if not keep.any():
        return []
    cells = np.stack([cls[keep], row[keep], col[keep]], axis=1)  # (class, row, col)
    window, own = window[:, keep], own[keep]
    mass = target_mass(cfg)
    scores = np.clip(own.sum(axis=1) / mass, 0.0, 1.0) if score_mode == "mass" else own[:, 4]
    order = np.argsort(-scores, kind="stable")[: 4 * max_detections]
    cells, values = cells[order], scores[order]
    off = o[2:, cells[:, 1], cells[:, 2]]
    evidence = _class_mass(window[:, order], mass)               # (2, candidates): both classes
    t = (cells[:, 1] + off[0]) * cfg.axial_stride / cfg.fs_hz
    x = cfg.lateral_range_m[0] + (cells[:, 2] + off[1]) * cfg.lateral_cell_m
    dx = x - _nearest_element(x, cfg)
    z = np.sqrt(np.maximum(np.square(sound_speed_m_s * t) - np.square(dx), 0.0))
    found: list[RawDetection] = []
    for k in range(len(values)):
        if any(math.hypot(x[k] - d.lateral_m, z[k] - d.axial_m) < min_separation_m for d in found):
            continue
        found.append(RawDetection(int(cells[k, 0]), float(x[k]), float(z[k]), float(values[k]),
                                  (float(evidence[0, k]), float(evidence[1, k])), float(t[k])))
        if len(found) == max_detections:
            break
    return found
