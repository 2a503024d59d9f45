"""`hil`: the command line. Each command loads and checks its inputs, then hands over to one module."""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from hil.config import ConfigError, Protocol, Rig, json_schemas, load_protocol, load_rig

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
) -> None:
    """Run a protocol on a rig; writes OUT/recording.mcap and OUT/report.json."""
    from hil.session import RunRequest, execute_run, prepare_run

    protocol, rig, rig_file = _load_inputs(protocol_path, rig_path)
    out_dir = out or Path("runs") / f"{protocol.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    request = RunRequest(protocol_path, protocol, rig_file, rig, calibration, out_dir, seed, realtime)
    try:
        prepared = prepare_run(request)
    except ConfigError as exc:
        raise _bad_input(str(exc)) from None
    _abort_on_sigterm()
    result = execute_run(prepared, console=None if quiet else console)
    _print_summary(result.report, result.out_dir, result.cause, result.wall_s)
    raise typer.Exit(EXIT_FAILED if result.cause else EXIT_OK)


def _abort_on_sigterm() -> None:
    """SIGTERM gets the same clean abort as Ctrl-C: emission off, robot stopped, recording finished."""
    import signal

    from hil.acquisition import OperatorInterrupt

    def handler(signum: int, _frame: object) -> None:
        raise OperatorInterrupt(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)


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
    json_out: Annotated[Path | None, typer.Option("--json", help="write the figures as JSON")] = None,
) -> None:
    """Measure the forward model, the detector and a whole simulated protocol run."""
    from hil.bench import run_benchmarks

    figures = run_benchmarks(frames, protocol_path, realtime=realtime, skip_run=skip_run, console=console)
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


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
