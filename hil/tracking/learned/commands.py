"""The work behind `hil dataset`, `hil train`, `hil detect` and `hil evaluate` (the CLI stays thin)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

BadInput = Callable[[str], typer.Exit]


def _progress(console: Console) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn(), console=console,
                    transient=False)


def _check_assumed_speed(speed_m_s: float, bad_input: BadInput) -> None:
    from hil.tracking.sound_speed import SPEED_RANGE_M_S, speed_in_range

    if not speed_in_range(speed_m_s):
        lo, hi = SPEED_RANGE_M_S
        raise bad_input(f"--assumed-sound-speed: {speed_m_s} m/s is not in {lo:.0f}-{hi:.0f}")


def dataset_command(out: Path, frames: int, seed: int, variant: str, shard_frames: int, console: Console,
                    bad_input: BadInput, assumed_sound_speed_m_s: float = 1540.0) -> None:
    from hil.tracking.learned.dataset import VARIANTS, write_dataset

    _check_assumed_speed(assumed_sound_speed_m_s, bad_input)
    if variant not in VARIANTS:
        raise bad_input(f"--variant: {variant!r} is not one of {', '.join(VARIANTS)}")
    if frames < 1 or shard_frames < 1:
        raise bad_input("--frames and --shard-frames must be positive")
    if out.exists() and not out.is_dir():
        raise bad_input(f"--out {out}: exists and is not a folder")
    t = time.perf_counter()
    with _progress(console) as bar:
        task = bar.add_task(f"rendering {variant}", total=frames, info="")
        manifest = write_dataset(out, frames, seed, variant, shard_frames,
                                 progress=lambda done: bar.update(task, completed=done),
                                 assumed_sound_speed_m_s=assumed_sound_speed_m_s)
    wall = time.perf_counter() - t
    console.print(f"{frames} frames ({len(manifest['shards'])} shards) in {out} in {wall:.1f} s "  # type: ignore[arg-type]
                  f"({frames / wall:.0f} frames/s)")


def train_command(data: Path, out: Path, seed: int, epochs: float, batch_size: int, lr: float,
                  max_frames: int | None, threads: int, checkpoint_every: int, console: Console,
                  bad_input: BadInput, head_frames: int = 0, init: Path | None = None, width: int = 128,
                  head_hard_frames: int = 0) -> None:
    from hil.tracking.learned.dataset import load_manifest
    from hil.tracking.learned.head_fit import fit_head
    from hil.tracking.learned.train import TrainConfig, train

    try:
        load_manifest(data)
    except ValueError as exc:
        raise bad_input(f"--data: {exc}") from None
    if epochs <= 0 or batch_size < 1 or lr <= 0 or width < 1:
        raise bad_input("--epochs, --batch-size, --lr and --width must be positive")
    if init is not None and not init.is_file():
        raise bad_input(f"--init: {init}: weights file not found")
    tc = TrainConfig(data, out, seed, epochs, batch_size, lr, max_frames=max_frames, threads=threads,
                     checkpoint_every=checkpoint_every, init_weights=init, width=width)
    with _progress(console) as bar:
        task = bar.add_task("training", total=None, info="")

        plain = not console.is_terminal

        def report(step: int, steps: int, loss: float) -> None:
            bar.update(task, completed=step, total=steps, info=f"loss {loss:.4f}")
            if plain and (step % 50 == 0 or step == steps):
                print(f"step {step}/{steps} loss {loss:.4f}", flush=True)

        try:
            result = train(tc, progress=report)
        except ValueError as exc:
            raise bad_input(str(exc)) from None
    if result is not None:
        first = sum(result.losses[:20]) / max(1, len(result.losses[:20]))
        last = sum(result.losses[-20:]) / max(1, len(result.losses[-20:]))
        console.print(f"{result.steps} steps on {result.device} in {result.wall_s:.1f} s; loss {first:.3f} -> "
                      f"{last:.3f}; wrote {result.out} (sha256 {result.sha256})")
        if head_frames > 0:
            try:
                with console.status(f"fitting the waveform head on {head_frames} held-out frames"):
                    head = fit_head(result.out, head_frames, hard_frames=head_hard_frames)
            except ValueError as exc:
                raise bad_input(f"the network is written, without a waveform head: {exc}") from None
            console.print(f"waveform head on {head_frames} held-out frames (+ {head_hard_frames} of the hard "
                          f"stratum): {head['waveforms']} waveforms "
                          f"(source / artifact / nothing {head['class_counts']}), log loss {head['log_loss']}; "
                          f"sha256 now {head['sha256']}")


def detect_command(frames: Path, out: Path, detector: str, console: Console, bad_input: BadInput,
                   precision: str = "auto") -> None:
    from hil.tracking.learned.frames_io import detect_file

    try:
        n = detect_file(frames, out, detector, precision)
    except ValueError as exc:
        raise bad_input(str(exc)) from None
    console.print(f"{n} frames -> {out}")


def evaluate_command(data: Path | None, frames: int, seed: int, detectors: str, json_out: Path | None,
                     console: Console, bad_input: BadInput, precision: str = "auto",
                     assumed_sound_speed_m_s: float = 1540.0) -> None:
    from hil.tracking.learned.evaluate import evaluate, print_table

    _check_assumed_speed(assumed_sound_speed_m_s, bad_input)
    names = [d.strip() for d in detectors.split(",") if d.strip()]
    try:
        figures = evaluate(names, data=data, n_frames=frames, seed=seed, console=console, precision=precision,
                           assumed_sound_speed_m_s=assumed_sound_speed_m_s)
    except ValueError as exc:
        raise bad_input(str(exc)) from None
    print_table(figures, console)
    if json_out:
        json_out.write_text(json.dumps(figures, indent=2) + "\n")
