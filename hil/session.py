"""One `hil run`, from checked inputs to a finished recording and its report.

`prepare_run` does every check that needs no device (files, calibration, detector, preflight of
the planned path, the output folder), so bad input exits 2 before anything connects.
`execute_run` builds the rig, runs, always finishes the recording, then scores it from the file.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console

from hil import __version__
from hil.acquisition import FrameListener
from hil.calibration_file import ProbeCalibration, load_calibration, nominal_calibration
from hil.checksums import sha256_file
from hil.config import ConfigError, Protocol, Rig
from hil.plan import PreflightError, plan_sweep, preflight
from hil.progress import progress_bar
from hil.recording.writer import Recorder
from hil.rig import build_devices
from hil.runner import RunContext, Runner, RunStats
from hil.scoring import score_recording, write_report
from hil.tracking.detection import Detector
from hil.tracking.registry import make_detector
from hil.tracking.tracker import Tracker


@dataclass(frozen=True)
class RunRequest:
    protocol_path: Path
    protocol: Protocol
    rig_path: Path
    rig: Rig
    calibration_path: Path | None
    out_dir: Path
    seed: int | None
    realtime: bool
    viewer: str | None = None    # stream live to a Rerun viewer: "spawn", or a viewer's gRPC URL


@dataclass
class PreparedRun:
    request: RunRequest
    calibration: ProbeCalibration
    detector: Detector
    seed: int | None


@dataclass
class RunResult:
    out_dir: Path
    cause: str | None
    report: dict[str, Any]
    stats: RunStats
    wall_s: float
    interrupted: bool = False   # the operator stopped it; work that can wait was left for later
    refused: bool = False   # stopped at connect by a set-up mismatch (the scanner's hello): bad input


def prepare_run(req: RunRequest) -> PreparedRun:
    protocol, rig = req.protocol, req.rig
    cal_path = req.calibration_path
    if cal_path is None and protocol.calibration:
        cal_path = (req.protocol_path.parent / protocol.calibration).resolve()
    calibration = load_calibration(cal_path, rig, protocol) if cal_path else nominal_calibration(rig)
    detector = make_detector(protocol.tracking.detector, req.protocol_path.parent, protocol.tracking.precision,
                             tip_lit_length_m=1e-3 * rig.tip_lit_length_mm)
    try:
        preflight(protocol, rig, plan_sweep(protocol, rig, calibration.probe_in_base))
    except PreflightError as exc:
        raise ConfigError(f"{req.protocol_path}: preflight refused the protocol on rig {rig.name!r}: {exc}") from exc
    if (req.out_dir / "recording.mcap").exists():
        raise ConfigError(f"{req.out_dir / 'recording.mcap'}: already exists; choose another --out (nothing is "
                          "overwritten)")
    if req.seed is not None and rig.kind != "sim":
        raise ConfigError("--seed: only a simulated rig takes a seed")
    seed = req.seed if req.seed is not None else (rig.sim.seed if rig.sim else None)
    return PreparedRun(req, calibration, detector, seed)


def execute_run(prep: PreparedRun, console: Console | None = None,
                listeners: Sequence[FrameListener] = ()) -> RunResult:
    """Run, then score; `listeners` see every frame as it is recorded (live views, benchmarks)."""
    req = prep.request
    req.out_dir.mkdir(parents=True, exist_ok=True)
    mcap_path = req.out_dir / "recording.mcap"
    wall0 = time.perf_counter()
    devices = build_devices(req.rig, req.protocol, realtime=req.realtime, seed=prep.seed,
                            scanner_lag_ns=int(round(prep.calibration.lag_ms * 1e6)))
    recorder = Recorder(mcap_path)
    context = RunContext(
        name=f"protocol {req.protocol.name}",
        protocol_text=req.protocol_path.read_text(), rig_text=req.rig_path.read_text(), mode=req.rig.kind,
        seed=prep.seed, software_version=__version__, detector=prep.detector.name,
        model_checksum=getattr(prep.detector, "checksum", ""), calibration=prep.calibration.metadata(),
        detector_precision=getattr(prep.detector, "precision", ""),
    )
    tracker = Tracker(prep.detector, req.protocol.tracking)
    with progress_bar(console, "sweeping") as bar:
        def progress(stats: RunStats, done: float) -> None:
            if bar is not None:
                bar(done, f"{stats.frames} frames, {stats.valid} valid")

        runner = Runner(req.protocol, req.rig, devices, tracker, recorder, prep.calibration.probe_in_base, context,
                        progress=progress)
        if prep.calibration.source == "nominal":
            runner.event("warning", "no_calibration", "no calibration given: using the rig's nominal probe pose")
        if req.protocol.recording.previews:  # -- Foxglove previews (hil/recording/previews.py) --
            from hil.recording.previews import preview_listener

            runner.acq.listeners.append(preview_listener(recorder, runner.acq.clock.now_ns))
        runner.acq.listeners.extend(listeners)
        live = None
        if req.viewer:  # -- live stream to a Rerun viewer (hil/rerun_log.py) --
            from hil.rerun_log import live_listener

            live = live_listener(prep.calibration.probe_in_base, spawn=req.viewer == "spawn",
                                 url=None if req.viewer == "spawn" else req.viewer)
            runner.acq.listeners.append(live)
        try:
            cause = runner.run()
        finally:
            recorder.close()
            if live is not None:
                live.close()
    report = score_recording(mcap_path)
    report.update({
        "outcome": "aborted" if cause else "complete", "cause": cause, "protocol": req.protocol.name,
        "rig": req.rig.name, "seed": prep.seed, "calibration": prep.calibration.source,
        "recording": str(mcap_path), "recording_sha256": sha256_file(mcap_path),
        "dropped_frames": runner.stats.dropped_frames, "frames_without_pulse": runner.stats.frames_without_pulse,
        "pairing_mismatches": runner.stats.pairing_mismatches,
        "detect_ms_median": _median_ms(runner.stats.detect_s),
    })
    # -- Rerun recording beside the closed MCAP (hil/rerun_log.py); a failure is noted, never fatal --
    interrupted = runner.acq.interrupted
    if interrupted:  # the operator wants the prompt back: `hil view` converts the MCAP when it is opened
        report.update({"rerun_recording": None, "rerun_deferred": f"hil view {req.out_dir} converts the recording"})
    else:
        try:
            from hil.rerun_log import write_rrd_beside
        except ImportError as exc:  # rerun-sdk missing: the MCAP is the recording of record
            report.update({"rerun_recording": None, "rerun_error": f"rerun-sdk not importable: {exc}"})
        else:
            report.update(write_rrd_beside(mcap_path))
    # -- end of the Rerun recording --
    write_report(req.out_dir / "report.json", report)
    return RunResult(req.out_dir, cause, report, runner.stats, time.perf_counter() - wall0,
                     interrupted=interrupted, refused=runner.acq.refused)


def _median_ms(values: list[float]) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return round(1000.0 * s[len(s) // 2], 3)
