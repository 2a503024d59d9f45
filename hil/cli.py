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
    result = execute_run(prepared, console=None if quiet else console)
    _print_summary(result.report, result.out_dir, result.cause, result.wall_s)
    raise typer.Exit(EXIT_FAILED if result.cause else EXIT_OK)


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


def main() -> None:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    app()


if __name__ == "__main__":
    main()
