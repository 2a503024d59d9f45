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


def rig_dataset_command(rig_path: Path, out: Path, frames: int, seed: int, shard_frames: int, jitter: bool,
                        console: Console, bad_input: BadInput) -> None:
    """`hil dataset --rig RIG`: labelled frames of a simulated rig's world; every option checked first."""
    from hil.config import ConfigError, load_rig
    from hil.tracking.learned.rig_dataset import RigJitter, write_rig_dataset

    if frames < 1:
        raise bad_input(f"--frames: {frames} is not a positive number of frames")
    if shard_frames < 1:
        raise bad_input(f"--shard-frames: {shard_frames} is not a positive number of frames")
    if seed < 0:
        raise bad_input(f"--seed: {seed} is negative (seeds are 0 or more)")
    if out.exists() and not out.is_dir():
        raise bad_input(f"--out {out}: exists and is not a folder")
    if (out / "manifest.json").exists():
        raise bad_input(f"--out {out}: already holds a dataset (nothing is overwritten)")
    try:
        rig = load_rig(rig_path)
    except ConfigError as exc:
        raise bad_input(f"--rig: {exc}") from None
    if rig.sim is None:
        raise bad_input(f"--rig {rig_path}: not a simulated rig (no sim section): only a simulated world is rendered")
    t = time.perf_counter()
    with _progress(console) as bar:
        task = bar.add_task(f"rendering {rig.name}", total=frames, info="")
        manifest = write_rig_dataset(rig, rig_path.name, out, frames, seed, shard_frames,
                                     RigJitter() if jitter else None,
                                     progress=lambda done: bar.update(task, completed=done))
    wall = time.perf_counter() - t
    console.print(f"{frames} frames of {rig.name}'s world ({'jittered' if jitter else 'as its file says'}, "
                  f"{len(manifest['shards'])} shards) in {out} in {wall:.1f} s")  # type: ignore[arg-type]


def recorded_dataset_command(runs: list[Path], out: Path, shard_frames: int, console: Console,
                             bad_input: BadInput) -> None:
    """`hil dataset --from-recordings RUN ...`: every run checked and labelled before anything is written."""
    from hil.report import resolve_recording
    from hil.tracking.learned.recorded import write_recorded_dataset

    if not runs:
        raise bad_input("--from-recordings: name at least one run folder or recording")
    if shard_frames < 1:
        raise bad_input("--shard-frames must be positive")
    if out.exists() and not out.is_dir():
        raise bad_input(f"--out {out}: exists and is not a folder")
    if (out / "manifest.json").exists():
        raise bad_input(f"--out {out}: already holds a dataset (nothing is overwritten)")
    paths = []
    for run in runs:
        try:
            paths.append(resolve_recording(run))
        except ValueError as exc:
            raise bad_input(str(exc)) from None
    t = time.perf_counter()
    try:
        with console.status("labelling the recordings") as status:
            manifest = write_recorded_dataset(paths, out, shard_frames, progress=lambda text: status.update(text))
    except ValueError as exc:
        raise bad_input(str(exc)) from None
    for entry in manifest["recordings"]:
        console.print(f"{entry['recording']}: {entry['frames']} of {entry['frames_recorded']} frames labelled "
                      f"(excluded {entry['excluded']}), label speed {entry['label_sound_speed_m_s']} m/s, "
                      f"lag {entry['lag_ms']} ms")
    console.print(f"{manifest['frames']} frames ({len(manifest['shards'])} shards) in {out} in "
                  f"{time.perf_counter() - t:.1f} s")


def train_command(data: Path, out: Path, seed: int, epochs: float, batch_size: int, lr: float,
                  max_frames: int | None, threads: int, checkpoint_every: int, console: Console,
                  bad_input: BadInput, head_frames: int = 0, init: Path | None = None, width: int | None = None,
                  head_hard_frames: int = 0, extra_data: tuple[Path, ...] = (), sim_frames: int = 0,
                  sim_seed: int = 2, recorded_fraction: float = 0.5, head_recorded_match_mm: float = 3.0,
                  lateral_width: int | None = None) -> None:
    import os

    from hil.tracking.learned.dataset import load_manifest
    from hil.tracking.learned.head_fit import fit_head
    from hil.tracking.learned.recorded import RECORDED_VARIANT
    from hil.tracking.learned.rig_dataset import is_rig_world
    from hil.tracking.learned.train import TrainConfig, train

    recorded: list[Path] = []
    rig_data: list[Path] = []
    for folder in (data, *extra_data):
        try:
            manifest = load_manifest(folder)
        except ValueError as exc:
            raise bad_input(f"--data: {exc}") from None
        if manifest.get("variant") == RECORDED_VARIANT:
            recorded.append(folder)
        elif is_rig_world(manifest):
            rig_data.append(folder)
    if (epochs <= 0 or batch_size < 1 or lr <= 0 or (width is not None and width < 1)
            or (lateral_width is not None and lateral_width < 1) or sim_frames < 0):
        raise bad_input("--epochs, --batch-size, --lr, --width and --lateral-width must be positive, --sim-frames "
                        "not negative")
    if not 0.0 < recorded_fraction <= 1.0:
        raise bad_input(f"--recorded-fraction: {recorded_fraction} is not in (0, 1]")
    if init is not None:
        from hil.checksums import check_sidecar, sha256_file

        if not init.is_file():
            raise bad_input(f"--init: {init}: weights file not found")
        if not init.with_name(init.name + ".sha256").is_file():
            raise bad_input(f"--init: {init}: no {init.name}.sha256 beside it (a weights file is used only with "
                            "its checksum)")
        try:
            check_sidecar(init, sha256_file(init))
        except ValueError as exc:
            raise bad_input(f"--init: {exc}") from None
    if recorded and init is None:
        raise bad_input(f"--data {recorded[0]}: recorded frames fine-tune a model: give --init MODEL (a shipped "
                        "model's file or one hil train wrote)")
    tc = TrainConfig(data, out, seed, epochs, batch_size, lr, max_frames=max_frames, threads=threads,
                     checkpoint_every=checkpoint_every, init_weights=init, width=width, lateral_width=lateral_width,
                     extra_data=extra_data,
                     recorded_fraction=recorded_fraction, sim_frames=sim_frames, sim_seed=sim_seed)
    if os.environ.get("RANK", "0") != "0":        # another torchrun process: rank 0 reports and writes
        try:
            train(tc)
        except ValueError as exc:
            raise bad_input(str(exc)) from None
        return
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
        if head_frames > 0 and (recorded or rig_data):
            from hil.tracking.learned.recorded_head import fit_head_with_recordings

            try:
                with console.status(f"fitting the waveform head on {head_frames} held-out frames and the "
                                    "recorded or rig-world frames"):
                    head = fit_head_with_recordings(result.out, recorded, head_frames, hard_frames=head_hard_frames,
                                                    recorded_match_mm=head_recorded_match_mm,
                                                    rig_data=tuple(rig_data))
            except ValueError as exc:
                raise bad_input(f"the network is written, without a waveform head: {exc}") from None
            console.print(f"waveform head on {head_frames} held-out frames (+ {head_hard_frames} of the hard "
                          f"stratum), {head['recorded_frames']} recorded frames (the tip found in "
                          f"{head['recorded_frames_with_tip_found']}) and {head['rig_frames']} rig-world frames "
                          f"(the tip found in {head['rig_frames_with_tip_found']}): {head['waveforms']} waveforms, "
                          f"log loss {head['log_loss']}; sha256 now {head['sha256']}")
        elif head_frames > 0:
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
                   precision: str = "auto", tip_lit_length_mm: float = 0.0) -> None:
    from hil.tracking.learned.frames_io import detect_file

    if not 0.0 <= tip_lit_length_mm <= 20.0:           # NaN fails too
        raise bad_input(f"--tip-lit-length-mm: {tip_lit_length_mm} is outside 0-20 mm")
    try:
        n = detect_file(frames, out, detector, precision, 1e-3 * tip_lit_length_mm)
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
