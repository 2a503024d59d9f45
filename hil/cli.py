"""`hil`: the command line. Each command loads and checks its inputs, then hands over to one module."""

from __future__ import annotations

import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from hil.config import (
    PRECISION_HELP,
    ConfigError,
    Precision,
    Protocol,
    Rig,
    json_schemas,
    load_protocol,
    load_rig,
)

app = typer.Typer(add_completion=False, no_args_is_help=True, help=__doc__)
console = Console()
err_console = Console(stderr=True)

REPO_PROTOCOLS = Path(__file__).resolve().parents[1] / "protocols"
DEFAULT_SIM_RIG = REPO_PROTOCOLS / "sim_rig.yaml"

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2


def _bad_input(message: str) -> typer.Exit:
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    return typer.Exit(EXIT_BAD_INPUT)


def _load_inputs(protocol_path: Path, rig_path: Path | None) -> tuple[Protocol, Rig, Path]:
    rig_file = rig_path or DEFAULT_SIM_RIG
    try:
        return load_protocol(protocol_path), load_rig(rig_file), rig_file
    except ConfigError as exc:
        raise _bad_input(str(exc)) from None


@app.command()
def run(
    protocol_path: Annotated[Path, typer.Argument(metavar="PROTOCOL", help="protocol YAML")],
    rig_path: Annotated[Path | None, typer.Option("--rig", help="rig YAML (default: the shipped sim rig)")] = None,
    calibration: Annotated[Path | None, typer.Option(help="probe calibration file (hil calibrate)")] = None,
    out: Annotated[Path | None, typer.Option(help="output folder (default runs/<protocol>-<time>)")] = None,
    seed: Annotated[int | None, typer.Option(help="simulation seed (overrides the rig's sim.seed)")] = None,
    realtime: Annotated[bool, typer.Option("--realtime", help="pace the simulation to the wall clock")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="no progress bar")] = False,
    viewer: Annotated[bool, typer.Option("--viewer", help="stream live to a Rerun viewer it starts")] = False,
    viewer_url: Annotated[str | None, typer.Option(help="stream live to a running viewer at this gRPC URL")] = None,
) -> None:
    """Run a protocol on a rig; writes OUT/recording.mcap, OUT/recording.rrd and OUT/report.json."""
    from hil.session import RunRequest, execute_run, prepare_run

    protocol, rig, rig_file = _load_inputs(protocol_path, rig_path)
    out_dir = out or Path("runs") / f"{protocol.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    request = RunRequest(protocol_path, protocol, rig_file, rig, calibration, out_dir, seed, realtime,
                         viewer=viewer_url or ("spawn" if viewer else None))
    try:
        prepared = prepare_run(request)
    except ConfigError as exc:
        raise _bad_input(str(exc)) from None
    _abort_on_signals()
    result = execute_run(prepared, console=None if quiet else console)
    if result.refused:  # the rig is not set up as its file says: nothing moved or emitted
        raise _bad_input(f"{rig_file}: {result.cause} (recording of the refusal: {result.out_dir / 'recording.mcap'})")
    _print_summary(result.report, result.out_dir, result.cause, result.wall_s)
    if result.interrupted:
        _exit_now(EXIT_FAILED)
    raise typer.Exit(EXIT_FAILED if result.cause else EXIT_OK)


def _exit_now(code: int) -> None:
    """End the process at once, for an operator who pressed Ctrl-C and wants the prompt back.

    By now the devices are safe and released, the recording and report.json are closed on disk and
    the summary is printed; what is left is the interpreter's own shutdown, which with torch loaded
    takes seconds (tearing down its modules), and does nothing a finished run needs.
    """
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def _abort_on_signals() -> None:
    """SIGTERM and SIGINT (Ctrl-C) get the same clean abort: emission off, robot stopped, recording finished.

    SIGINT too, not left to Python's default: a process started in the background by a
    non-interactive shell inherits SIGINT as ignored, and then `kill -INT` would not stop the run.
    """
    import signal

    from hil.acquisition import OperatorInterrupt

    def handler(signum: int, _frame: object) -> None:
        raise OperatorInterrupt(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _print_summary(report: dict[str, Any], out_dir: Path, cause: str | None, wall_s: float) -> None:
    table = Table(title="hil run", show_header=False, box=None)
    rows = [
        ("recording", str(out_dir / "recording.mcap")),
        ("detector", report.get("detector", "")),
        ("frames", f"{report.get('n_frames', 0)} at {report.get('frame_rate_hz', 0.0):.2f} Hz"),
        ("valid", f"{report.get('n_valid', 0)} (rejection {100 * report.get('rejection_rate', 1.0):.2f} %)"),
    ]
    for axis in ("lateral", "axial"):
        if f"mae_{axis}_mm" in report:
            rows.append((f"MAE {axis}", f"{report[f'mae_{axis}_mm']:.3f} ± {report[f'sd_{axis}_mm']:.3f} mm"))
    for axis in ("lateral", "axial"):
        if f"truth_mae_{axis}_mm" in report:
            rows.append((f"truth MAE {axis}", f"{report[f'truth_mae_{axis}_mm']:.3f} mm"))
    speed = report.get("sound_speed") or {}
    if speed.get("estimated_m_s") is not None:
        spread = f" ± {speed['sd_m_s']:.1f}" if speed.get("sd_m_s") is not None else ""
        rows.append(("sound speed", f"{speed['estimated_m_s']:.1f}{spread} m/s over {speed['frames']} frames "
                     f"(the scanner assumes {speed['assumed_m_s']:.0f})"))
    if report.get("rerun_deferred"):
        rows.append(("rerun", f"not written (interrupted): {report['rerun_deferred']}"))
    rows.append(("wall time", f"{wall_s:.1f} s"))
    rows.append(("outcome", f"[red]aborted: {cause}[/]" if cause else "[green]complete[/]"))
    for k, v in rows:
        table.add_row(k, v)
    console.print(table)


@app.command()
def schema(
    out: Annotated[Path | None, typer.Option(help="write to this file instead of stdout")] = None,
) -> None:
    """Print the JSON Schema of the protocol and rig files."""
    text = json.dumps(json_schemas(), indent=2)
    if out:
        out.write_text(text + "\n")
    else:
        sys.stdout.write(text + "\n")


@app.command()
def bench(
    frames: Annotated[int, typer.Option(help="frames for the forward-model and detector figures")] = 2000,
    protocol_path: Annotated[Path, typer.Option("--protocol", help="protocol for the whole-run figure")] = (
        REPO_PROTOCOLS / "lateral_sweep.yaml"),
    realtime: Annotated[bool, typer.Option("--realtime", help="also run the protocol paced to the wall clock")] = False,
    skip_run: Annotated[bool, typer.Option("--skip-run", help="only the component figures")] = False,
    soak_minutes: Annotated[float, typer.Option(help="also soak: this many minutes of --realtime sweeps")] = 0.0,
    rerun: Annotated[bool, typer.Option("--rerun", help="also time the .rrd writing apart from a run")] = False,
    inference: Annotated[bool, typer.Option("--inference", help="also time the learned detector beside "
                                            "delay-and-sum on Table I frames (batch 1, one torch thread)")] = False,
    detectors: Annotated[str, typer.Option(help="with --inference: comma-separated detectors to time (registered "
                                           "names or torch.export .pt2 programs)")] = "amplitude_aware,das",
    precision: Annotated[Precision, typer.Option(help=f"with --inference: {PRECISION_HELP}")] = "auto",
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures as JSON")] = None,
) -> None:
    """Measure the forward model, the detector and a whole simulated protocol run."""
    from hil.bench import run_benchmarks
    from hil.tracking.registry import make_detector

    names = tuple(n.strip() for n in detectors.split(",") if n.strip())
    if inference:
        if not names:
            raise _bad_input("--detectors: name at least one detector")
        try:
            for name in names:          # before minutes of benchmarks, not after them
                make_detector(name, precision=precision)
        except ConfigError as exc:
            raise _bad_input(f"--detectors: {exc}") from None
    figures = run_benchmarks(frames, protocol_path, realtime=realtime, skip_run=skip_run,
                             soak_minutes=soak_minutes, rerun=rerun, inference=inference, console=console,
                             inference_detectors=names, inference_precision=precision)
    if json_out:
        json_out.write_text(json.dumps(figures, indent=2) + "\n")


@app.command()
def calibrate(
    rig_path: Annotated[Path | None, typer.Option("--rig", help="rig YAML (default: the shipped sim rig)")] = None,
    protocol_path: Annotated[Path, typer.Option("--protocol", help="protocol whose sweep region, laser and tracking "
                                                "settings the calibration uses")] = (
        REPO_PROTOCOLS / "lateral_sweep.yaml"),
    out: Annotated[Path | None, typer.Option(help="calibration file to write, .json; its recording goes beside it "
                                             "(default runs/calibration-<rig>-<time>/calibration.json)")] = None,
    seed: Annotated[int | None, typer.Option(help="simulation seed (overrides the rig's sim.seed)")] = None,
    realtime: Annotated[bool, typer.Option("--realtime", help="pace the simulation to the wall clock")] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help="no progress bar")] = False,
) -> None:
    """Calibrate the probe against the robot (pose and scanner lag); writes the file `hil run --calibration` reads."""
    from hil.calibrate_session import CalibrationRequest, execute_calibration, prepare_calibration

    protocol, rig, rig_file = _load_inputs(protocol_path, rig_path)
    out_file = out or Path("runs") / f"calibration-{rig.name}-{time.strftime('%Y%m%d-%H%M%S')}" / "calibration.json"
    try:
        prepared = prepare_calibration(CalibrationRequest(protocol_path, protocol, rig_file, rig, out_file, seed,
                                                          realtime))
    except ConfigError as exc:
        raise _bad_input(str(exc)) from None
    result = execute_calibration(prepared, console=None if quiet else console)
    table = Table(title="hil calibrate", show_header=False, box=None)
    table.add_row("recording", str(result.recording_path))
    if result.data is not None:
        d = result.data
        pose = d["probe_pose_in_base"]
        m = d["misalignment_vs_nominal"]
        table.add_row("calibration", str(result.out_file))
        table.add_row("probe in base", f"{pose['translation_mm']} mm, {pose['rotation_deg']} deg")
        table.add_row("vs nominal", f"lateral {m['lateral_mm']:+.3f}, elevation {m['elevation_mm']:+.3f}, axial "
                      f"{m['axial_mm']:+.3f} mm; about lateral {m['about_lateral_deg']:+.3f}, elevation "
                      f"{m['about_elevation_deg']:+.3f}, axial {m['about_axial_deg']:+.3f} deg")
        table.add_row("residual", f"rms {d['rms_residual_mm']:.3f} mm, max {d['max_residual_mm']:.3f} mm, "
                      f"{d['n_points']} points ({d['n_rejected']} rejected)")
        table.add_row("lag", f"{d['lag_ms']:+.2f} ms")
        if "sim_error_vs_truth" in d:
            e = d["sim_error_vs_truth"]
            table.add_row("error vs sim truth", f"lateral {e['lateral_mm']:+.3f}, elevation {e['elevation_mm']:+.3f}, "
                          f"axial {e['axial_mm']:+.3f} mm; about lateral {e['about_lateral_deg']:+.3f}, elevation "
                          f"{e['about_elevation_deg']:+.3f}, axial {e['about_axial_deg']:+.3f} deg; lag "
                          f"{e['lag_ms']:+.2f} ms")
        table.add_row("experiment time", f"{d['experiment_s']:.1f} s")
        if not d["within_protocol_limit"]:
            table.add_row("check", f"[red]rms residual over the protocol's max_calibration_residual_mm "
                          f"({protocol.max_calibration_residual_mm} mm): a run will refuse this file[/]")
    table.add_row("wall time", f"{result.wall_s:.1f} s")
    table.add_row("outcome", f"[red]aborted: {result.cause}[/]" if result.cause else "[green]complete[/]")
    console.print(table)
    raise typer.Exit(EXIT_OK if result.passed else EXIT_FAILED)


@app.command()
def recover(
    mcap: Annotated[Path, typer.Argument(metavar="RUN.mcap", help="a recording cut short (killed, power loss)")],
    out: Annotated[Path | None, typer.Option(help="the recovered file (default RUN.recovered.mcap)")] = None,
) -> None:
    """Rewrite a torn MCAP into a complete file, keeping every complete chunk."""
    from hil.recording.recover import recover as recover_file

    if not mcap.is_file():
        raise _bad_input(f"{mcap}: file not found")
    try:
        result = recover_file(mcap, out)
    except ValueError as exc:
        raise _bad_input(f"{mcap}: {exc}") from None
    console.print(f"{result.messages} messages written to {result.out_path}"
                  + (f" (the input was torn: {result.error})" if result.torn else " (the input was complete)"))
    if result.messages == 0:
        raise typer.Exit(EXIT_FAILED)


@app.command()
def doctor(
    rig_path: Annotated[Path | None, typer.Option("--rig", help="rig YAML (default: the shipped sim rig)")] = None,
) -> None:
    """Connect to each device of a rig and report what is ready; nothing moves or emits."""
    from hil.doctor import diagnose

    _, rig, rig_file = _load_inputs(REPO_PROTOCOLS / "lateral_sweep.yaml", rig_path)
    protocol = load_protocol(REPO_PROTOCOLS / "lateral_sweep.yaml")
    checks = diagnose(rig, protocol)
    table = Table(title=f"hil doctor: rig {rig.name} ({rig_file})")
    table.add_column("device")
    table.add_column("status")
    table.add_column("detail")
    for c in checks:
        table.add_row(c.device, f"[green]{c.status}[/]" if c.ready else f"[red]{c.status}[/]", c.detail)
    console.print(table)
    raise typer.Exit(EXIT_OK if all(c.ready for c in checks) else EXIT_FAILED)


@app.command("laser-console")
def laser_console(
    rig_path: Annotated[Path | None, typer.Option("--rig", help="rig YAML whose laser port and dialect to use "
                                                  "(default: the shipped sim rig, a simulated laser)")] = None,
    record: Annotated[Path | None, typer.Option(help="write the session as a transcript (JSON Lines) that replays "
                                                "as a test of the dialect and the driver")] = None,
    allow_emission: Annotated[bool, typer.Option("--allow-emission", help="also send settings, emission commands "
                                                 "and lines the dialect does not know")] = False,
) -> None:
    """A line console to the laser's serial port: queries only unless --allow-emission; Q-switch off at the end."""
    from drivers.laser.dialect import DialectError
    from hil.laser_console import laser_port_for, run_session

    rig_file = rig_path or DEFAULT_SIM_RIG
    try:
        rig = load_rig(rig_file)
    except ConfigError as exc:
        raise _bad_input(str(exc)) from None
    if record is not None and (record.is_dir() or not record.parent.is_dir()):
        raise _bad_input(f"--record {record}: not a file in an existing folder")
    try:
        with laser_port_for(rig) as target:
            code = run_session(target, rig, record, allow_emission, sys.stdin, echo=typer.echo,
                               note=lambda text: err_console.print(text, highlight=False))
    except DialectError as exc:
        raise _bad_input(str(exc)) from None
    raise typer.Exit(code)


ASSUMED_SPEED_HELP = ("the sound speed the frames' headers carry, m/s (what a Vantage sequence assumes); "
                     "the medium's own speed goes into the labels only")


@app.command()
def dataset(
    out: Annotated[Path, typer.Option(help="dataset folder to write (manifest.json + .npz shards)")],
    runs: Annotated[list[Path] | None, typer.Argument(metavar="[RUN]...", help="with --from-recordings: run "
                                                      "folders or .mcap recordings")] = None,
    from_recordings: Annotated[bool, typer.Option("--from-recordings", help="label the frames of calibrated "
                                                  "recordings (the robot's tip at each pulse) instead of "
                                                  "rendering")] = False,
    rig: Annotated[Path | None, typer.Option("--rig", help="render frames of this simulated rig's world (the tip "
                                             "at random places in its workspace), labelled from its truth, "
                                             "instead of Table I frames")] = None,
    jitter: Annotated[bool | None, typer.Option("--jitter/--no-jitter", help="with --rig: vary the bench's "
                                                "uncertain geometry per frame (default on; docs/rig_dataset.md)")
                      ] = None,
    frames: Annotated[int, typer.Option(help="number of frames")] = 20000,
    seed: Annotated[int, typer.Option(help="random seed (shard k uses default_rng([seed, k]))")] = 0,
    variant: Annotated[str | None, typer.Option(help="amplitude_aware (Table I, the default) or point_source "
                                                "(0.1 mm)")] = None,
    shard_frames: Annotated[int, typer.Option(help="frames per shard")] = 2000,
    assumed_sound_speed: Annotated[float | None, typer.Option(help=ASSUMED_SPEED_HELP + " (default 1540)")] = None,
) -> None:
    """Render a simulated training or test set for the learned detector, or label recorded runs."""
    from hil.tracking.learned.commands import dataset_command, recorded_dataset_command, rig_dataset_command

    if from_recordings:
        for given, name in ((rig, "--rig"), (jitter, "--jitter/--no-jitter")):
            if given is not None:
                raise _bad_input(f"{name}: not with --from-recordings (recorded frames are labelled, not rendered)")
        recorded_dataset_command(list(runs or []), out, shard_frames, console, _bad_input)
        return
    if runs:
        raise _bad_input(f"{runs[0]}: recordings are read only with --from-recordings")
    if rig is not None:
        if variant is not None:
            raise _bad_input("--variant: not with --rig (the rig's world makes the scenes)")
        if assumed_sound_speed is not None:
            raise _bad_input("--assumed-sound-speed: not with --rig (the headers carry the rig's "
                             "sim.assumed_sound_speed_m_s)")
        rig_dataset_command(rig, out, frames, seed, shard_frames, True if jitter is None else jitter, console,
                            _bad_input)
        return
    if jitter is not None:
        raise _bad_input("--jitter/--no-jitter: only with --rig (Table I frames draw their own scenes)")
    dataset_command(out, frames, seed, variant or "amplitude_aware", shard_frames, console, _bad_input,
                    1540.0 if assumed_sound_speed is None else assumed_sound_speed)


@app.command()
def train(
    data: Annotated[list[Path], typer.Option(help="dataset folder (hil dataset); repeat it for more, recorded "
                                             "ones (hil dataset --from-recordings) included")],
    out: Annotated[Path, typer.Option(help="weights file to write (.pt; a .sha256 is written beside it)")],
    seed: Annotated[int, typer.Option(help="random seed")] = 0,
    epochs: Annotated[float, typer.Option(help="passes over the data (fractions allowed)")] = 4.0,
    batch_size: Annotated[int, typer.Option(help="frames per step and process")] = 32,
    lr: Annotated[float, typer.Option(help="peak learning rate (one-cycle schedule)")] = 3e-3,
    max_frames: Annotated[int | None, typer.Option(help="use only the first N frames")] = None,
    threads: Annotated[int, typer.Option(help="torch CPU threads")] = 2,
    checkpoint_every: Annotated[int, typer.Option(help="also write OUT.partial.pt every N steps")] = 0,
    head_frames: Annotated[int, typer.Option(help="held-out frames the waveform head is fitted on (0: none)")] = 8000,
    head_hard_frames: Annotated[int, typer.Option(help="more head frames with a bright reflection near its source "
                                                  "(weighted to their share)")] = 6000,   # head_fit.HEAD_HARD_FRAMES
    init: Annotated[Path | None, typer.Option(help="fine-tune: start from this weights file's network")] = None,
    width: Annotated[int | None, typer.Option(help="channels of the network's temporal part (cost goes as "
                                              "width^2); default 128, a fine-tune keeps its parent's")] = None,
    lateral_width: Annotated[int | None, typer.Option(help="channels of the two convolutions across elements; "
                                                      "default 32, a fine-tune keeps its parent's")] = None,
    sim_data: Annotated[list[Path] | None, typer.Option(help="simulated dataset(s) mixed with recorded --data "
                                                        "(fine-tuning)")] = None,
    sim_frames: Annotated[int, typer.Option(help="also render this many Table I frames to mix in")] = 0,
    sim_seed: Annotated[int, typer.Option(help="seed of the rendered Table I frames")] = 2,
    recorded_fraction: Annotated[float, typer.Option(help="share of recorded frames in each batch when both kinds "
                                                     "are given")] = 0.5,
    head_recorded_match_mm: Annotated[float, typer.Option(help="a waveform this near a recorded label is the tip "
                                                          "(head fit)")] = 3.0,
) -> None:
    """Train or fine-tune the learned detector (CUDA when available; DDP when launched by torchrun), then its head."""
    from hil.tracking.learned.commands import train_command

    extra = tuple(data[1:]) + tuple(sim_data or ())
    train_command(data[0], out, seed, epochs, batch_size, lr, max_frames, threads, checkpoint_every, console,
                  _bad_input, head_frames, init, width, head_hard_frames, extra_data=extra, sim_frames=sim_frames,
                  sim_seed=sim_seed, recorded_fraction=recorded_fraction,
                  head_recorded_match_mm=head_recorded_match_mm, lateral_width=lateral_width)


@app.command()
def detect(
    frames: Annotated[Path, typer.Argument(metavar="FRAMES.npz", help="channel_data [N, samples, channels], fs_hz, "
                                           "sound_speed_m_s, element_pitch_m, optional t0_s")],
    out: Annotated[Path, typer.Option(help="DETECTIONS.jsonl to write, one line per frame")],
    detector: Annotated[str, typer.Option(help="detector name (registry), or a torch.export .pt2 program")] = (
        "amplitude_aware"),
    precision: Annotated[Precision, typer.Option(help=PRECISION_HELP)] = "auto",
    tip_lit_length_mm: Annotated[float, typer.Option(help="how far up the tool axis its tip is lit, as a rig's "
                                                     "tip_lit_length_mm (0: a point, a fibre's tip)")] = 0.0,
) -> None:
    """Run a detector and the selection rule on recorded frames."""
    from hil.tracking.learned.commands import detect_command

    detect_command(frames, out, detector, console, _bad_input, precision, tip_lit_length_mm)


@app.command()
def evaluate(
    data: Annotated[Path | None, typer.Option(help="held-out test set (hil dataset); default: render one")] = None,
    frames: Annotated[int, typer.Option(help="frames to render when no --data is given")] = 1000,
    seed: Annotated[int, typer.Option(help="seed of the rendered test set")] = 12345,
    detectors: Annotated[str, typer.Option(help="comma-separated detector names (or torch.export .pt2 programs)")] = (
        "amplitude_aware,point_source,point_source_proximal,das,proximal"),
    precision: Annotated[Precision, typer.Option(help=PRECISION_HELP)] = "auto",
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures as JSON")] = None,
    assumed_sound_speed: Annotated[float, typer.Option(help=ASSUMED_SPEED_HELP + " (rendered set only)")] = 1540.0,
    rig: Annotated[Path | None, typer.Option(
        "--rig", help="frames of this simulated rig's world instead, the tip at random places in its workspace "
        "(e.g. protocols/sim_rig_bench.yaml)")] = None,
) -> None:
    """Score detectors on a simulated test set: recall, artifact-as-tip rate, errors by aperture and SNR."""
    if rig is not None:
        _evaluate_rig(rig, data, frames, seed, detectors, json_out, precision)
        return
    from hil.tracking.learned.commands import evaluate_command

    evaluate_command(data, frames, seed, detectors, json_out, console, _bad_input, precision, assumed_sound_speed)


def _evaluate_rig(rig_path: Path, data: Path | None, frames: int, seed: int, detectors: str, json_out: Path | None,
                  precision: str) -> None:
    import json

    from hil.tracking.learned.evaluate import evaluate_rig, print_rig_table

    if data is not None:
        raise _bad_input("--rig and --data: give one test set, not both")
    try:
        rig = load_rig(rig_path)
    except ConfigError as exc:
        raise _bad_input(str(exc)) from None
    names = [d.strip() for d in detectors.split(",") if d.strip()]
    if not names:
        raise _bad_input("--detectors: no detector named")
    try:
        figures = evaluate_rig(names, rig, n_frames=frames, seed=seed, precision=precision, console=console)
    except ValueError as exc:
        raise _bad_input(f"{rig_path}: {exc}" if str(exc).startswith("--rig") else str(exc)) from None
    print_rig_table(figures, console)
    if json_out:
        json_out.write_text(json.dumps(figures, indent=2) + "\n")


# -- inspecting runs: hil view / hil report / hil replay (hil/rerun_log.py, hil/report.py, hil/replay.py) --


def _rrd_for(run_path: Path) -> Path:
    """RUN (a run folder, an .rrd or an .mcap) -> an .rrd, converted from the MCAP when there is none."""
    if run_path.is_dir():
        rrd, mcap = run_path / "recording.rrd", run_path / "recording.mcap"
    elif run_path.suffix == ".rrd":
        rrd, mcap = run_path, run_path.with_suffix(".mcap")
    elif run_path.suffix == ".mcap":
        rrd, mcap = run_path.with_suffix(".rrd"), run_path
    else:
        raise _bad_input(f"{run_path}: expected a run folder, an .rrd or an .mcap recording")
    if rrd.is_file() and (not mcap.is_file() or rrd.stat().st_mtime >= mcap.stat().st_mtime):
        return rrd
    if not mcap.is_file():
        raise _bad_input(f"{run_path}: no recording.rrd or recording.mcap there")
    from hil.rerun_log import write_rrd

    with console.status(f"converting {mcap} to {rrd.name}"):
        try:
            return write_rrd(mcap, rrd)
        except Exception as exc:
            raise _bad_input(f"{mcap}: cannot be converted: {type(exc).__name__}: {exc}") from None


@app.command()
def view(
    run_path: Annotated[Path, typer.Argument(metavar="RUN", help="run folder, .rrd or .mcap")],
    web: Annotated[bool, typer.Option("--web", help="serve the web viewer on localhost (no display needed)")] = False,
    port: Annotated[int, typer.Option(help="web viewer HTTP port (with --web)")] = 9090,
) -> None:
    """Open the Rerun viewer on a run (its .rrd, converted from its MCAP when there is none)."""
    import shutil
    import subprocess

    if not run_path.exists():
        raise _bad_input(f"{run_path}: no such run folder or file")
    rrd = _rrd_for(run_path)
    exe = Path(sys.executable).with_name("rerun")
    rerun_cli = str(exe) if exe.is_file() else shutil.which("rerun")
    if rerun_cli is None:
        raise _bad_input("the `rerun` command (rerun-sdk) is not installed")
    if web:
        grpc_port = port + 1
        cmd = [rerun_cli, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(port), "--port",
               str(grpc_port), str(rrd)]
        url = f"http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy"
        console.print(f"serving {rrd}\nopen [bold]{url}[/] (Ctrl-C to stop)", soft_wrap=True)
    else:
        cmd = [rerun_cli, str(rrd)]
    try:
        rc = subprocess.call(cmd)
    except KeyboardInterrupt:
        rc = 0
    raise typer.Exit(EXIT_OK if rc in (0, -2, 130) else EXIT_FAILED)


@app.command()
def report(
    runs: Annotated[list[Path], typer.Argument(metavar="RUN...", help="run folders or .mcap recordings")],
    out: Annotated[Path | None, typer.Option(help="output folder (default: the run folder, or ./report)")] = None,
) -> None:
    """report.md + PNG figures from the recording(s) alone; several runs side by side."""
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from hil.report import resolve_recording, write_report_md

    try:
        recordings = [resolve_recording(r) for r in runs]
    except ValueError as exc:
        raise _bad_input(str(exc)) from None
    out_dir = out or (recordings[0].parent if len(recordings) == 1 else Path("report"))
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=console,
                  transient=True) as bar:
        task = bar.add_task("report", total=None)
        try:
            path = write_report_md(recordings, out_dir, progress=lambda text: bar.update(task, description=text))
        except (ValueError, KeyError) as exc:
            raise _bad_input(f"cannot score the recording: {exc}") from None
    console.print(f"wrote {path} and its figures")


@app.command()
def replay(
    run_path: Annotated[Path, typer.Argument(metavar="RUN", help="run folder or .mcap recording")],
    detector: Annotated[str | None, typer.Option(help="registered detector or a torch.export .pt2 program "
                                                 "(default: the recorded one)")] = None,
    out: Annotated[Path | None, typer.Option(help="output folder (default RUN-replay-<detector>)")] = None,
    min_score: Annotated[float | None, typer.Option(help="validity: score needed in each window frame")] = None,
    window_frames: Annotated[int | None, typer.Option(help="validity: frames in the window")] = None,
    max_motion_mm: Annotated[float | None, typer.Option(help="validity: motion allowed across the window")] = None,
    precision: Annotated[Precision | None, typer.Option(help=f"{PRECISION_HELP} (default: the one the run "
                                                        "recorded)")] = None,
) -> None:
    """Re-run the tracking on a recording's frames; a new recording and report are written."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from hil.replay import replay_run
    from hil.report import resolve_recording

    try:
        source = resolve_recording(run_path)
    except ValueError as exc:
        raise _bad_input(str(exc)) from None
    validity = {k: v for k, v in (("min_score", min_score), ("window_frames", window_frames),
                                  ("max_motion_mm", max_motion_mm)) if v is not None}
    from hil.tracking.registry import is_detector_file

    tag = Path(detector).stem if detector and is_detector_file(detector) else detector or "same"
    out_dir = out or source.parent.with_name(f"{source.parent.name}-replay-{tag}")
    t0 = time.perf_counter()
    with Progress(TextColumn("[bold]replaying"), BarColumn(), TextColumn("{task.completed}/{task.total} frames"),
                  TimeElapsedColumn(), console=console, transient=True) as bar:
        task = bar.add_task("replay", total=None)
        try:
            result = replay_run(source, out_dir, detector=detector, validity=validity or None, precision=precision,
                                progress=lambda done, total: bar.update(task, completed=done, total=total or None))
        except ConfigError as exc:
            raise _bad_input(str(exc)) from None
    _print_summary(result, out_dir, None, time.perf_counter() - t0)


# -- end of inspecting runs --


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
