"""`hil train`: fit the network to a `hil dataset` folder; reproducible from the seed.

One process: CPU (threads from `threads`) or the first CUDA device when there is one. Several:
launch with `torchrun --nproc-per-node N -m hil.tracking.learned.train --data ... --out ...`
(or `torchrun ... $(which hil) train ...`): when WORLD_SIZE > 1 the process group is initialised
from the environment (env://; NCCL on CUDA, Gloo on CPU), the model is wrapped in
DistributedDataParallel, each rank takes its own slice of every epoch's shuffled order, and rank 0
alone writes the weights. Each crop is drawn from the frame's place in the global batch (not from
the rank), so N processes see the frames and crops one process with N times the batch sees.

Fine-tuning (`init_weights`, with recorded datasets among `data` / `extra_data`, `hil dataset
--from-recordings`, or rig-world ones, `hil dataset --rig`): each global batch holds
`recorded_fraction` frames of those and the rest Table I ones (the other simulated datasets
given, or `sim_frames` Table I frames rendered from `sim_seed`), so that what the model knew is
kept; an epoch is one pass over the recorded and rig-world frames. Rig-world frames are labelled
in full, so both their heatmaps take the loss.
On recorded frames only the tip is labelled, so their artifact heatmap takes no loss (nothing is
known of the artifacts there) and their source heatmap is "not the source" outside the tip's target
Gaussian. A fine-tune keeps the parent's batch-norm statistics (`_keep_batch_norm_statistics`)
and normalises its loss by the whole batch's counts across processes (`_fine_tune_loss`), so
N processes of batch B step as one process of batch N x B does, up to the order of float sums.
The weights file's `training` then also holds `parent` (the initial file's name, SHA-256 and its
own training summary), `datasets` (each dataset's manifest) and `settings` (every field of
`TrainConfig`).

The weights file is a `torch.save` dict read with `weights_only=True`:
{"format": "hil-learned-v1", "variant", "config": ModelConfig.to_dict(), "state_dict",
"training": {seed, epochs, steps, batch_size, lr, frames, final losses, wall_s, ...}}, to which
`head_fit.fit_head` (the last step of `hil train`) adds "waveform_head"; beside it
`<file>.sha256` holds "<hex digest>  <file name>" (the `sha256sum` format).
"""

from __future__ import annotations

import argparse
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hil.checksums import sha256_file
from hil.tracking.learned.dataset import Shard, iter_shards, load_manifest
from hil.tracking.learned.detector_config import CONFIG_KEY, rewrite_after_head
from hil.tracking.learned.model import ModelConfig, PANet, encode_targets, first_arrival_s, loss_terms

__all__ = ["TrainConfig", "TrainResult", "sha256_of", "train", "write_weights"]

WEIGHTS_FORMAT = "hil-learned-v1"


@dataclass(frozen=True)
class TrainConfig:
    data: Path
    out: Path
    seed: int = 0
    epochs: float = 4.0               # fractional epochs allowed (a time-boxed run)
    batch_size: int = 32
    lr: float = 3e-3
    weight_decay: float = 1e-4
    max_frames: int | None = None     # use only the first N frames of the dataset
    threads: int = 2
    offset_weight: float = 1.0
    checkpoint_every: int = 0         # also write the weights every N steps (0: only at the end)
    crop_samples: int | None = 512    # train on time crops holding the labels (half the cost); None: whole
    init_weights: Path | None = None  # fine-tune: start from this weights file's network
    # the network's shape: `ModelConfig.head_width` (the temporal part, its cost goes as width^2) and
    # `ModelConfig.widths` (both convolutions across elements); None: ModelConfig's, or a fine-tune's parent's
    width: int | None = None
    lateral_width: int | None = None
    extra_data: tuple[Path, ...] = ()  # more datasets (`hil train --data` repeated): recorded or simulated
    recorded_fraction: float = 0.5    # with recorded and simulated frames: the recorded share of each batch
    sim_frames: int = 0               # also render this many Table I frames as simulated training frames
    sim_seed: int = 2                 # ... from this seed (not a test seed)


@dataclass
class TrainResult:
    out: Path
    sha256: str
    steps: int
    losses: list[float] = field(default_factory=list)     # per step: heatmap + offset
    wall_s: float = 0.0
    device: str = "cpu"


sha256_of = sha256_file  # the weights file's identity, checked against its .sha256 beside it


def write_weights(path: Path, model: nn.Module, cfg: ModelConfig, training: dict[str, Any]) -> str:
    """Save the weights and the `.sha256` beside them; returns the digest."""
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    torch.save({"format": WEIGHTS_FORMAT, "variant": cfg.variant, "config": cfg.to_dict(), "state_dict": state,
                "training": training}, path)
    digest = sha256_of(path)
    path.with_name(path.name + ".sha256").write_text(f"{digest}  {path.name}\n")
    return digest


def rewrite_after_head_file(path: Path) -> str:
    """`detector_config.rewrite_after_head` on a weights file, checked against its `.sha256` first and after."""
    sidecar = path.with_name(path.name + ".sha256")
    if not sidecar.is_file() or sidecar.read_text().split()[:1] != [sha256_of(path)]:
        raise ValueError(f"{path}: missing or not the file its {sidecar.name} names")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    rewrite_after_head(path, payload)
    torch.save(payload, path)
    digest = sha256_of(path)
    sidecar.write_text(f"{digest}  {path.name}\n")
    return f"wrote {path} sha256 {digest}: detector_config version {payload[CONFIG_KEY]['version']}"


def _load_frames(data: Path, max_frames: int | None) -> tuple[list[Shard], str, int]:
    manifest = load_manifest(data)
    shards: list[Shard] = []
    total = 0
    for shard in iter_shards(data):
        if max_frames is not None and total + shard.n_frames > max_frames:
            keep = max_frames - total
            if keep <= 0:
                break
            sel = shard.label_frame < keep
            shard = Shard(shard.channel_data[:keep], shard.fs_hz, shard.element_pitch_m, shard.sound_speed_m_s[:keep],
                          shard.t0_s[:keep], shard.snr_db[:keep], shard.label_frame[sel], shard.label_class[sel],
                          shard.label_lateral_m[sel], shard.label_axial_m[sel], shard.label_amplitude[sel],
                          shard.label_diameter_m[sel])
        shards.append(shard)
        total += shard.n_frames
    return shards, str(manifest.get("variant", "amplitude_aware")), total


def _parent_summary(path: Path, payload: dict[str, Any]) -> dict[str, Any]:
    """What a fine-tuned file records of the file it started from."""
    parent = payload.get("training", {}) if isinstance(payload.get("training"), dict) else {}
    keep = ("seed", "epochs", "steps", "frames", "data", "final_loss", "torch", "sha256")
    summary = {k: parent[k] for k in keep if k in parent}
    if isinstance(summary.get("data"), str):
        summary["data"] = Path(summary["data"]).name        # a folder's name, never a machine's path
    return {"file": path.name, "sha256": sha256_of(path), "variant": payload.get("variant"), "training": summary}


def _is_recorded(manifest: dict[str, object]) -> bool:
    from hil.tracking.learned.recorded import RECORDED_VARIANT

    return manifest.get("variant") == RECORDED_VARIANT


def _load_pools(tc: TrainConfig) -> tuple[list[Shard], list[Shard], list[Shard], list[dict[str, object]], str]:
    """(recorded shards, rig-world shards, other simulated shards, every dataset's manifest, the simulated variant).

    The recorded and the rig-world datasets (`hil dataset --rig`) are the worlds being tuned for:
    they share the batches' `recorded_fraction`; Table I frames fill the rest."""
    from hil.tracking.learned.rig_dataset import is_rig_world

    recorded: list[Shard] = []
    rig: list[Shard] = []
    simulated: list[Shard] = []
    manifests: list[dict[str, object]] = []
    variant = ""
    for folder in (tc.data, *tc.extra_data):
        manifest = load_manifest(folder)
        manifests.append({"folder": folder.name, **manifest})
        if _is_recorded(manifest):
            recorded.extend(iter_shards(folder))
        elif is_rig_world(manifest):
            shards, _, _ = _load_frames(folder, tc.max_frames)
            rig.extend(shards)
        else:
            shards, variant, _ = _load_frames(folder, tc.max_frames)
            simulated.extend(shards)
    if tc.sim_frames > 0:
        from hil.tracking.learned.dataset import render_shard
        from sim_backends.acoustics import ProbeGeometry

        variant = variant or "amplitude_aware"
        simulated.append(render_shard(ProbeGeometry(), variant, tc.sim_seed, 0, tc.sim_frames))
        manifests.append({"rendered": variant, "seed": tc.sim_seed, "frames": tc.sim_frames,
                          "assumed_sound_speed_m_s": 1540.0})
    return recorded, rig, simulated, manifests, variant


def _weighted_focal_loss(logits: torch.Tensor, target: torch.Tensor, weight: torch.Tensor,
                         positives: torch.Tensor | None = None) -> torch.Tensor:
    """`model.focal_loss` with a weight per frame and class (B, 2): 0 where a class is not labelled.

    `positives`: the count to normalise by (default: this batch's weighted positives, at least 1)."""
    w = weight[:, :, None, None]
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1.0).float()
    neg = 1.0 - pos
    pos_loss = -(torch.log(p) * (1 - p) ** 2 * pos * w).sum()
    neg_loss = -(torch.log(1 - p) * p**2 * (1 - target) ** 4 * neg * w).sum()
    if positives is None:
        positives = (pos * w).sum().clamp_min(1.0)
    return (pos_loss + neg_loss) / positives


def _fine_tune_loss(out: torch.Tensor, heat: torch.Tensor, offs: torch.Tensor, mask: torch.Tensor,
                    weight: torch.Tensor, world: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(heatmap, offset) losses normalised by the global batch's counts over the processes.

    Why: DistributedDataParallel averages the processes' gradients, so each must divide by the
    whole batch's positives / world, not its own, for N processes to step as one process does."""
    counts = torch.stack([(heat.eq(1.0).float() * weight[:, :, None, None]).sum(), mask.sum().float()]).detach()
    if world > 1:
        import torch.distributed as dist

        dist.all_reduce(counts)
    positives, cells = counts.clamp_min(1.0) / world
    hm = _weighted_focal_loss(out[:, :2], heat, weight, positives)
    m = mask[:, None].expand(-1, 2, -1, -1)
    off = (out[:, 2:] - offs).abs()[m].sum() / cells
    return hm, off


def _keep_batch_norm_statistics(model: nn.Module) -> None:
    """Batch norm layers in eval mode: the parent's running statistics, affine parameters still trained.

    Why, when fine-tuning: the later layers were fitted to the parent's statistics, and a small
    batch mixing two worlds would shift them; and with each process's own batch statistics N
    processes would train another model than one process with N times the batch."""
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


_CROP_ALIGN = 32            # samples: the stride (4) times the temporal pyramid's 8


def _crop_start(anchors: np.ndarray, crop: int, n_samples: int, rng: np.random.Generator) -> int:
    """A random crop start (multiple of 32) keeping every anchor 64 samples in and 192 before the end.

    The margin after an anchor holds the rest of its arrival curve (up to ~150 samples for an apex
    far outside the aperture); when the labels spread wider than a crop, it centres on the first.
    """
    hi_start = n_samples - crop
    lo = int(np.max(anchors)) + 192 - crop if anchors.size else 0
    hi = int(np.min(anchors)) - 64 if anchors.size else hi_start
    lo, hi = max(0, lo), min(hi_start, hi)
    if lo > hi:
        centre = int(np.min(anchors)) - crop // 3 if anchors.size else 0
        lo = hi = min(max(0, centre), hi_start)
    start = int(rng.integers(lo, hi + 1))
    return min(hi_start, (start // _CROP_ALIGN) * _CROP_ALIGN)


def _batch(shards: list[Shard], index: np.ndarray, offsets: np.ndarray, cfg: ModelConfig,
           crop: int | None = None, rng: np.random.Generator | None = None,
           crop_seeds: list[list[int]] | None = None,
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inputs (B, 1, S, C) and targets for global frame indices `index` (optionally time-cropped).

    `crop_seeds`: one seed per frame for its crop (instead of drawing from `rng`), so that a frame's
    crop does not depend on which process takes it."""
    xs, lf, lc, lx, lz, lv, lo = [], [], [], [], [], [], []
    n_s = cfg.n_samples
    for b, g in enumerate(index):
        if crop_seeds is not None:
            rng = np.random.default_rng(crop_seeds[b])
        s = int(np.searchsorted(offsets, g, side="right") - 1)
        shard, f = shards[s], int(g - offsets[s])
        rows = shard.labels_of(f)
        c = float(shard.sound_speed_m_s[f])
        start = 0
        if crop is not None and rng is not None and crop < n_s:
            anchors = first_arrival_s(shard.label_lateral_m[rows], shard.label_axial_m[rows], c, cfg) * cfg.fs_hz
            start = _crop_start(anchors[anchors < n_s], crop, n_s, rng)
            xs.append(shard.channel_data[f, start : start + crop])
        else:
            xs.append(shard.channel_data[f])
        lf.append(np.full(rows.size, b))
        lc.append(shard.label_class[rows])
        lx.append(shard.label_lateral_m[rows])
        lz.append(shard.label_axial_m[rows])
        lv.append(np.full(rows.size, c))
        lo.append(np.full(rows.size, start // cfg.axial_stride))
    x = torch.from_numpy(np.stack(xs).astype(np.float32))[:, None]
    heat, offs, mask = encode_targets(np.concatenate(lf), np.concatenate(lc), np.concatenate(lx),
                                      np.concatenate(lz), np.concatenate(lv), len(index), cfg,
                                      row_offset=np.concatenate(lo), n_rows=x.shape[2] // cfg.axial_stride)
    return x, heat, offs, mask


def train(tc: TrainConfig, progress: Callable[[int, int, float], None] | None = None) -> TrainResult | None:
    """Train; returns the result on rank 0 (None on the other ranks). `progress(step, steps, loss)`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    distributed = world > 1
    if distributed:
        import torch.distributed as dist

        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo", init_method="env://")
    if torch.cuda.is_available():
        local = int(os.environ.get("LOCAL_RANK", "0"))
        device = torch.device("cuda", local)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
        torch.set_num_threads(max(1, tc.threads))
    random.seed(tc.seed)
    np.random.seed(tc.seed % (1 << 32))
    torch.manual_seed(tc.seed)

    mixed = bool(tc.extra_data) or tc.sim_frames > 0
    if mixed:
        recorded, rig, simulated, manifests, variant = _load_pools(tc)
        shards = recorded + rig + simulated          # the tuned-for pool (recorded, then rig-world) first
        n_partial = sum(s.n_frames for s in recorded)
        n_rig = sum(s.n_frames for s in rig)
        n_recorded = n_partial + n_rig
        n_frames = n_recorded + sum(s.n_frames for s in simulated)
    else:
        shards, variant, n_frames = _load_frames(tc.data, tc.max_frames)
        manifests, n_recorded, n_partial, n_rig = [], 0, 0, 0
        if _is_recorded(load_manifest(tc.data)):
            n_recorded, n_partial, variant = n_frames, n_frames, ""
    if n_frames < tc.batch_size:
        raise ValueError(f"{tc.data}: {n_frames} frames, fewer than one batch of {tc.batch_size}")
    first = shards[0]
    parent: dict[str, Any] | None = None
    if tc.init_weights is not None:
        start = torch.load(tc.init_weights, map_location="cpu", weights_only=True)
        parent = _parent_summary(tc.init_weights, start)
        cfg = ModelConfig.from_dict(start["config"])
        frame = (cfg.n_channels, cfg.n_samples, cfg.fs_hz, cfg.pitch_m)
        for s in shards:
            have = (s.channel_data.shape[2], s.channel_data.shape[1], s.fs_hz, s.element_pitch_m)
            if have != frame:
                raise ValueError(f"{tc.init_weights}: the network takes frames of (channels, samples, fs_hz, "
                                 f"pitch_m) {frame}; the data have {have}")
        if not mixed and variant != cfg.variant and n_recorded == 0:
            raise ValueError(f"{tc.init_weights}: its model config differs from the one {tc.data} needs "
                             f"(variant {cfg.variant!r}, the data's {variant!r})")
        for option, asked, parents in (("--width", tc.width, cfg.head_width),
                                       ("--lateral-width", tc.lateral_width, cfg.widths[0])):
            if asked is not None and asked != parents:
                raise ValueError(f"{option} {asked}: {tc.init_weights.name}'s network is {parents} wide there, and "
                                 f"a fine-tune keeps its parent's shape (leave {option} out)")
    else:
        variant = variant or "amplitude_aware"
        shape: dict[str, Any] = {}                 # what is not asked for keeps ModelConfig's default
        if tc.width is not None:
            shape["head_width"] = tc.width
        if tc.lateral_width is not None:
            shape["widths"] = (tc.lateral_width, tc.lateral_width)
        cfg = ModelConfig(n_channels=first.channel_data.shape[2], n_samples=first.channel_data.shape[1],
                          fs_hz=first.fs_hz, pitch_m=first.element_pitch_m, variant=variant, **shape)
    offsets = np.cumsum([0] + [s.n_frames for s in shards])
    net = PANet(cfg)
    if tc.init_weights is not None:
        net.load_state_dict(start["state_dict"])
    model: nn.Module = net.to(device)
    if device.type == "cpu":
        model = model.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
    core = model
    if distributed:
        model = nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    per_rank = tc.batch_size
    global_batch = per_rank * world
    n_simulated = n_frames - n_recorded
    if n_recorded and n_simulated:
        if not 0.0 < tc.recorded_fraction <= 1.0:
            raise ValueError(f"recorded_fraction: {tc.recorded_fraction} is not in (0, 1]")
        rec_per_batch = min(global_batch, max(1, round(tc.recorded_fraction * global_batch)))
        if tc.recorded_fraction < 1.0 and rec_per_batch == global_batch:
            rec_per_batch = global_batch - 1
    else:
        rec_per_batch = global_batch if n_recorded else 0
    if rec_per_batch and n_recorded < rec_per_batch:
        raise ValueError(f"{n_recorded} recorded frames, fewer than the {rec_per_batch} of one batch")
    if rec_per_batch < global_batch and n_simulated < global_batch - rec_per_batch:
        raise ValueError(f"{n_simulated} simulated frames, fewer than the {global_batch - rec_per_batch} of one batch")
    steps_per_epoch = n_recorded // rec_per_batch if rec_per_batch else n_frames // global_batch
    steps = max(1, math.ceil(tc.epochs * steps_per_epoch))
    opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=tc.lr, total_steps=steps, pct_start=0.1)
    rng = np.random.default_rng(tc.seed)
    result = TrainResult(tc.out, "", steps, device=str(device))
    t_start = time.perf_counter()
    # two pools (recorded frames first in `shards`, then simulated), each cycled in its own shuffled order
    pools = [(0, n_recorded, rec_per_batch), (n_recorded, n_simulated, global_batch - rec_per_batch)]
    orders = [rng.permutation(n) if n else np.zeros(0, dtype=np.int64) for _, n, _ in pools]
    cursors = [0, 0]
    model.train()
    if tc.init_weights is not None:
        _keep_batch_norm_statistics(core)
    for step in range(steps):
        parts = []
        for k, (base, n, take) in enumerate(pools):
            if take == 0:
                continue
            if cursors[k] + take > n:
                orders[k], cursors[k] = rng.permutation(n), 0
            parts.append(base + orders[k][cursors[k] : cursors[k] + take])
            cursors[k] += take
        chunk = np.concatenate(parts)
        if len(parts) > 1:
            chunk = chunk[rng.permutation(chunk.size)]       # each rank's slice holds both kinds
        mine = np.arange(chunk.size)[rank::world]
        seeds = [[tc.seed, step, int(p), 7] for p in mine]
        x, heat, offs, mask = _batch(shards, chunk[mine], offsets, cfg, tc.crop_samples, crop_seeds=seeds)
        x, heat, offs, mask = x.to(device), heat.to(device), offs.to(device), mask.to(device)
        out = model(x)
        if n_recorded or tc.init_weights is not None:
            # recorded frames label only the tip: their artifact heatmap takes no loss
            is_rec = torch.from_numpy(chunk[mine] < n_partial).to(device)
            weight = torch.stack([torch.ones_like(is_rec, dtype=torch.float32), (~is_rec).float()], dim=1)
            hm, off = _fine_tune_loss(out, heat, offs, mask, weight, world)
        else:
            hm, off = loss_terms(out, heat, offs, mask)
        loss = hm + tc.offset_weight * off
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        sched.step()
        value = float(loss.detach())
        result.losses.append(value)
        if progress is not None and rank == 0:
            progress(step + 1, steps, value)
        if rank == 0 and tc.checkpoint_every and (step + 1) % tc.checkpoint_every == 0 and step + 1 < steps:
            core.eval()
            write_weights(tc.out.with_name(tc.out.stem + ".partial.pt"), core, cfg,
                          {"seed": tc.seed, "steps_done": step + 1, "steps": steps})
            core.train()
            if tc.init_weights is not None:
                _keep_batch_norm_statistics(core)
    result.wall_s = time.perf_counter() - t_start
    if rank == 0:
        tail = result.losses[-max(1, steps // 20):]
        training: dict[str, Any] = {"seed": tc.seed, "epochs": tc.epochs, "steps": steps, "batch_size": tc.batch_size,
                    "world_size": world, "lr": tc.lr, "crop_samples": tc.crop_samples, "frames": n_frames,
                    "data": tc.data.name,
                    "final_loss": float(np.mean(tail)), "wall_s": round(result.wall_s, 1), "device": str(device),
                    "torch": str(torch.__version__)}
        if parent is not None or mixed or n_recorded:
            # file names only: a weights file travels, the machine it was trained on does not
            settings = {k: (v.name if isinstance(v, Path) else [p.name for p in v] if isinstance(v, tuple) else v)
                        for k, v in vars(tc).items()}
            training.update(parent=parent, datasets=manifests or [{"folder": tc.data.name,
                                                                   **load_manifest(tc.data)}],
                            settings=settings, recorded_frames=n_partial, rig_frames=n_rig,
                            simulated_frames=n_simulated, recorded_per_batch=rec_per_batch)
        core.eval()
        result.sha256 = write_weights(tc.out, core, cfg, training)
    if distributed:
        import torch.distributed as dist

        dist.barrier()
        dist.destroy_process_group()
    return result if rank == 0 else None


def main(argv: list[str] | None = None) -> None:
    """Entry point for torchrun (`python -m hil.tracking.learned.train`)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--epochs", type=float, default=4.0)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=3e-3)
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--init", type=Path, default=None, help="fine-tune from this weights file")
    p.add_argument("--width", type=int, default=None, help="channels of the network's temporal part (128; "
                   "a fine-tune: its parent's)")
    p.add_argument("--lateral-width", type=int, default=None, help="channels of the convolutions across elements "
                   "(32; a fine-tune: its parent's)")
    from hil.tracking.learned.head_fit import HEAD_HARD_FRAMES, fit_head

    p.add_argument("--head-frames", type=int, default=8000, help="held-out frames for the waveform head (0: none)")
    p.add_argument("--head-hard-frames", type=int, default=HEAD_HARD_FRAMES,
                   help="more head frames from the hard stratum: a bright reflection near its source")
    p.add_argument("--head-only", action="store_true", help="only (re)fit the waveform head of --out")
    p.add_argument("--after-head-only", action="store_true",
                   help="only write this code's speed-fit and second-look settings into --out's config (the "
                        "head's fit does not read them; every other setting must be this code's)")
    p.add_argument("--head-data", type=Path, action="append", default=[],
                   help="with --head-only: a rig-world dataset (hil dataset --rig) whose frames join the head's "
                        "data; repeat it for more")
    p.add_argument("--head-match-mm", type=float, default=3.0,
                   help="a waveform this near the tip's label of a --head-data frame is the source")
    a = p.parse_args(argv)
    if a.head_data and not a.head_only:
        p.error("--head-data: only with --head-only (hil train fits the head on its --data's rig-world frames)")
    if a.after_head_only:
        try:
            print(rewrite_after_head_file(a.out))
        except (OSError, ValueError) as exc:
            p.error(f"--after-head-only: {exc}")
        return
    if a.head_only:
        torch.set_num_threads(max(1, a.threads))
        if a.head_data:
            from hil.tracking.learned.recorded_head import fit_head_with_recordings

            try:
                print(fit_head_with_recordings(a.out, [], a.head_frames, hard_frames=a.head_hard_frames,
                                               recorded_match_mm=a.head_match_mm, rig_data=tuple(a.head_data)))
            except ValueError as exc:
                p.error(f"--head-data: {exc}")
        else:
            print(fit_head(a.out, a.head_frames, hard_frames=a.head_hard_frames))
        return
    if a.data is None:
        p.error("--data is required (unless --head-only)")
    res = train(TrainConfig(a.data, a.out, a.seed, a.epochs, a.batch_size, a.lr, max_frames=a.max_frames,
                            threads=a.threads, init_weights=a.init, width=a.width,
                            lateral_width=a.lateral_width),
                progress=lambda s, n, v: print(f"step {s}/{n} loss {v:.4f}") if s % 50 == 0 or s == n else None)
    if res is not None:
        print(f"wrote {res.out} sha256 {res.sha256} in {res.wall_s:.1f} s")
        if a.head_frames > 0:
            print(fit_head(res.out, a.head_frames, hard_frames=a.head_hard_frames))


if __name__ == "__main__":
    main()
