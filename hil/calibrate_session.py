"""One `hil calibrate`, from checked inputs to the calibration file and its recording.

`prepare_calibration` does every check that needs no device (detector, preflight of the pattern,
the output paths), so bad input exits 2 before anything connects. `execute_calibration` builds
the rig with no lag applied (the lag is what is measured), runs the procedure, always finishes
the recording, and writes the JSON file that `hil run --calibration` reads.
"""

from __future__ import annotations

import datetime as dt
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console

from calibration.pattern import CalibrationResult, CalibrationSpec
from calibration.spatial import pose_difference
from drivers.geometry import RigidTransform
from hil import __version__
from hil.acquisition import RunContext, RunStats
from hil.calibration_file import nominal_calibration
from hil.calibration_procedure import CalibrationProcedure, preflight_calibration
from hil.config import ConfigError, Protocol, Rig
from hil.plan import PreflightError
from hil.progress import progress_bar
from hil.recording.writer import Recorder
from hil.rig import build_devices
from hil.tracking.detection import Detector
from hil.tracking.registry import make_detector
from hil.tracking.tracker import Tracker


@dataclass(frozen=True)
class CalibrationRequest:
    protocol_path: Path
    protocol: Protocol
    rig_path: Path
    rig: Rig
    out_file: Path
    seed: int | None
    realtime: bool


@dataclass
class PreparedCalibration:
    request: CalibrationRequest
    detector: Detector
    seed: int | None
    spec: CalibrationSpec
    recording_path: Path


@dataclass
class CalibrationOutcome:
    out_file: Path
    recording_path: Path
    cause: str | None
    data: dict[str, Any] | None          # what was written to out_file (None when aborted)
    stats: RunStats
    wall_s: float

    @property
    def passed(self) -> bool:
        return self.cause is None and self.data is not None and bool(self.data.get("within_protocol_limit"))


def recording_path_for(out_file: Path) -> Path:
    return out_file.with_suffix(".mcap")


def prepare_calibration(req: CalibrationRequest, spec: CalibrationSpec | None = None) -> PreparedCalibration:
    protocol, rig = req.protocol, req.rig
    spec = spec or CalibrationSpec()
    detector = make_detector(protocol.tracking.detector, req.protocol_path.parent, protocol.tracking.precision,
                             tip_lit_length_m=1e-3 * rig.tip_lit_length_mm)
    if req.out_file.suffix.lower() != ".json":
        raise ConfigError(f"{req.out_file}: --out: the calibration file must end in .json")
    recording = recording_path_for(req.out_file)
    for path in (req.out_file, recording):
        if path.exists():
            raise ConfigError(f"{path}: already exists; choose another --out (nothing is overwritten)")
    if req.seed is not None and rig.kind != "sim":
        raise ConfigError("--seed: only a simulated rig takes a seed")
    seed = req.seed if req.seed is not None else (rig.sim.seed if rig.sim else None)
    try:
        preflight_calibration(protocol, rig, spec)
    except PreflightError as exc:
        raise ConfigError(f"{req.protocol_path}: preflight refused the calibration on rig {rig.name!r}: {exc}") from exc
    return PreparedCalibration(req, detector, seed, spec, recording)


def execute_calibration(prep: PreparedCalibration, console: Console | None = None) -> CalibrationOutcome:
    req = prep.request
    req.out_file.parent.mkdir(parents=True, exist_ok=True)
    wall0 = time.perf_counter()
    devices = build_devices(req.rig, req.protocol, realtime=req.realtime, seed=prep.seed, scanner_lag_ns=0)
    recorder = Recorder(prep.recording_path)
    context = RunContext(
        name=f"calibration with protocol {req.protocol.name}",
        protocol_text=req.protocol_path.read_text(), rig_text=req.rig_path.read_text(), mode=req.rig.kind,
        seed=prep.seed, software_version=__version__, detector=prep.detector.name,
        model_checksum=getattr(prep.detector, "checksum", ""), calibration=nominal_calibration(req.rig).metadata(),
        detector_precision=getattr(prep.detector, "precision", ""),
    )
    tracker = Tracker(prep.detector, req.protocol.tracking)
    data: dict[str, Any] | None = None
    with progress_bar(console, "calibrating") as bar:
        def progress(stage: str, done: float) -> None:
            if bar is not None:
                bar(done, stage)

        procedure = CalibrationProcedure(req.protocol, req.rig, devices, tracker, recorder, context, prep.spec,
                                         progress=progress)
        try:
            cause = procedure.run()
            if cause is None and procedure.result is not None:
                data = calibration_data(procedure.result, req, prep, procedure.stats)
                recorder.add_metadata("hil.calibration_result", {k: json.dumps(v) for k, v in data.items()})
        finally:
            devices.close()      # already released by the procedure's safe stop; this covers an early raise
            recorder.close()
    from hil.rerun_log import write_rrd_beside  # the calibration's own run, viewable like any other

    rerun = write_rrd_beside(prep.recording_path)
    if data is not None:
        data["rerun_recording"] = rerun.get("rerun_recording")
        req.out_file.write_text(json.dumps(data, indent=2) + "\n")
    return CalibrationOutcome(req.out_file, prep.recording_path, cause, data, procedure.stats,
                              time.perf_counter() - wall0)


def _pose_dict(t: RigidTransform) -> dict[str, list[float]]:
    return {"translation_mm": [round(v, 6) for v in t.translation_mm()],
            "rotation_deg": [round(v, 6) for v in t.rotation_deg()]}


def calibration_data(result: CalibrationResult, req: CalibrationRequest, prep: PreparedCalibration,
                     stats: RunStats) -> dict[str, Any]:
    """The calibration file's content (hil.calibration_file reads `rig`, `matrix`, `probe_pose_in_base`,
    `rms_residual_mm` and `lag_ms`; the rest is provenance and diagnostics)."""
    fit, rig = result.fit, req.rig
    cal = fit.probe_in_base
    nominal = result.nominal
    lag_ms = result.lag.lag_ms if result.lag is not None else 0.0
    residual_of = dict(zip(map(int, fit.inliers.nonzero()[0]), fit.residuals_m, strict=True))
    points = []
    for i, m in enumerate(result.points):
        r = residual_of.get(i)
        points.append({
            "kind": m.kind, "base_mm": [round(float(v) * 1e3, 4) for v in m.base_m],
            "probe_mm": [round(float(v) * 1e3, 4) for v in m.probe_m], "frames": m.n_frames, "taken": m.n_taken,
            "spread_mm": round(m.spread_mm, 4), "inlier": r is not None,
            "residual_mm": None if r is None else round(float(r) * 1e3, 4),
            **({"elevation_offset_mm": round(m.elevation_offset_mm, 4)} if m.elevation_offset_mm is not None else {}),
        })
    nominal_pose = rig.nominal_probe_pose_in_base
    data: dict[str, Any] = {
        "rig": rig.name,
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "recording": str(prep.recording_path),
        "protocol": req.protocol.name,
        "seed": prep.seed,
        "software_version": __version__,
        "detector": prep.detector.name,
        "probe_pose_in_base": _pose_dict(cal),
        "matrix": [[float(v) for v in row] for row in cal.matrix()],
        "rms_residual_mm": round(fit.rms_residual_mm, 6),
        "max_residual_mm": round(fit.max_residual_mm, 6),
        "within_protocol_limit": fit.rms_residual_mm <= req.protocol.max_calibration_residual_mm,
        "n_points": fit.n_points,
        "n_rejected": int((~fit.inliers).sum()),
        "lag_ms": round(lag_ms, 4),
        "lag": None if result.lag is None else {
            "correlation": round(result.lag.correlation, 6), "frames": result.lag.n_frames,
            "rms_error_mm": round(result.lag.rms_error_m * 1e3, 4),
            "applies_to": "scanner frame stamps (a frame stamped s was taken at s + lag_ms)",
        },
        "nominal_probe_pose_in_base": {"translation_mm": list(nominal_pose.translation_mm),
                                       "rotation_deg": list(nominal_pose.rotation_deg)},
        "misalignment_vs_nominal": {k: round(v, 6) for k, v in pose_difference(cal, nominal).items()},
        "experiment_s": round(stats.experiment_s, 3),
        "frames": stats.frames,
        "elevation_searches_failed": result.searches_failed,
        "points": points,
    }
    if rig.kind == "sim" and rig.sim is not None:   # diagnostics against the simulated truth, never used by a run
        truth = rig.sim.probe_pose_in_base.transform()
        data["sim_error_vs_truth"] = {
            **{k: round(v, 6) for k, v in pose_difference(cal, truth).items()},
            "lag_ms": round(lag_ms - rig.sim.scanner_lag_ms, 4),
        }
    return data
