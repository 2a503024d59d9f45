"""The protocol file (what the experiment does) and the rig file (what it runs on), as pydantic models.

Every number the runner, the tracker and preflight use comes from one of these two files, so a
protocol file is the whole description of an experiment. Unknown keys are errors: a misspelt
limit must never be silently ignored on a rig with a class 4 laser.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, Field, ValidationError, field_validator, model_validator

# The sim's settings (the rig file's `sim` section) live below hil and sim_backends; re-exported here.
from sim_backends.settings import ArtifactSpec as ArtifactSpec
from sim_backends.settings import ClutterSpec as ClutterSpec
from sim_backends.settings import FloatRange as FloatRange
from sim_backends.settings import FrameDropFault as FrameDropFault
from sim_backends.settings import IntRange as IntRange
from sim_backends.settings import LaserFaultFault as LaserFaultFault
from sim_backends.settings import LaserSerialTimeoutFault as LaserSerialTimeoutFault
from sim_backends.settings import PoseConfig as PoseConfig
from sim_backends.settings import RobotPoseStallFault as RobotPoseStallFault
from sim_backends.settings import RobotProtectiveStopFault as RobotProtectiveStopFault
from sim_backends.settings import RobotSafetyStopFault as RobotSafetyStopFault
from sim_backends.settings import ScannerCorruptFrameFault as ScannerCorruptFrameFault
from sim_backends.settings import ScannerDisconnectFault as ScannerDisconnectFault
from sim_backends.settings import ScannerSkipCallbackFault as ScannerSkipCallbackFault
from sim_backends.settings import SimFault as SimFault
from sim_backends.settings import SimSenderSpec as SimSenderSpec
from sim_backends.settings import SimSettings as SimSettings
from sim_backends.settings import StrictModel as _Model
from sim_backends.settings import Vec3 as Vec3
from sim_backends.settings import check_ordered as _ordered


class ConfigError(Exception):
    """A protocol, rig or calibration file is unusable; the message names the file and the field."""


# ------------------------------------------------------------------------------------------------
# Protocol
# ------------------------------------------------------------------------------------------------


class LaserSettings(_Model):
    prf_hz: float = Field(10.0, gt=0, le=100, description="pulse repetition frequency")
    wavelength_nm: float = Field(750.0, gt=0, description="emission wavelength")


class SweepSpec(_Model):
    """Back-and-forth translations along the probe's lateral axis, planned in the probe frame."""

    centre_mm: Vec3 = Field((0.0, 0.0, 40.0), description="sweep centre in probe (lateral, elevation, axial)")
    axis: Literal["lateral"] = "lateral"
    length_mm: float = Field(38.0, gt=0, le=500)
    speed_mm_s: float = Field(9.0, gt=0)
    accel_mm_s2: float = Field(500.0, gt=0)
    cycles: int = Field(7, ge=1, le=1000, description="back-and-forth translations; each is two legs")
    lead_in_s: float = Field(0.6, ge=0, le=10, description="emission before the first leg, to fill the validity window")

    @property
    def n_legs(self) -> int:
        return 2 * self.cycles


class ApproachSpec(_Model):
    speed_mm_s: float = Field(50.0, gt=0)
    accel_mm_s2: float = Field(500.0, gt=0)


class SelectionSpec(_Model):
    score_weight: float = Field(0.4, ge=0, le=1)
    amplitude_weight: float = Field(0.6, ge=0, le=1)


class ValiditySpec(_Model):
    window_frames: int = Field(5, ge=1, le=100)
    min_score: float = Field(0.7, ge=0, le=1)
    max_motion_mm: float = Field(10.0, gt=0)


# the learned networks' arithmetic: one list for the protocol, the CLI options and the detector
Precision = Literal["auto", "float32", "bfloat16"]
PRECISION_HELP = ("the learned networks' arithmetic: auto is bfloat16 where the CPU multiplies it natively "
                  "(AMX, AVX512-BF16), else float32")


SOUND_SPEED_HELP = ("the speed the tips are placed with: estimate (the run's pooled estimate from the "
                    "detections' own arrival times), assumed (the scanner's header speed), or a number in "
                    "m/s, 1300-1800")
SOUND_SPEED_RANGE_M_S = (1300.0, 1800.0)
SoundSpeedChoice = Literal["estimate", "assumed"] | float


class TrackingSpec(_Model):
    detector: str = Field("amplitude_aware", description="a registered detector name, or a torch.export program "
                          "(.pt2) relative to the protocol file")
    precision: Precision = Field("auto", description=f"{PRECISION_HELP}; the run records which it used")
    sound_speed: SoundSpeedChoice = Field("estimate", description=SOUND_SPEED_HELP)

    @field_validator("sound_speed", mode="before")
    @classmethod
    def _speed_choice(cls, v: object) -> object:
        if v in ("estimate", "assumed"):
            return v
        lo, hi = SOUND_SPEED_RANGE_M_S
        if isinstance(v, int | float) and not isinstance(v, bool) and lo <= float(v) <= hi:
            return float(v)
        raise ValueError(f"must be 'estimate', 'assumed' or a number of m/s in {lo:.0f}-{hi:.0f}, not {v!r}")
    selection: SelectionSpec = SelectionSpec()
    validity: ValiditySpec = ValiditySpec()


class WatchdogSpec(_Model):
    frame_timeout_s: float = Field(2.0, gt=0, le=60, description="longest time without a frame while emitting")
    pulse_timeout_s: float = Field(1.0, gt=0, le=60, description="longest wait for a frame's trigger pulse")
    scanner_grace_s: float = Field(2.0, ge=0, le=60, description="scanner reconnect grace period")
    max_dropped_frames: int = Field(30, ge=0, description="frames lost per run (counter gaps) before aborting")
    pose_stall_ms: float = Field(50.0, gt=0, le=10_000, description="longest gap in the robot's pose stream")
    laser_check_s: float = Field(0.5, gt=0, le=60, description="how often the laser's status is read while emitting")
    pairing_tolerance_ms: float = Field(30.0, gt=0, description="a frame and a trigger-box pulse pair only if the "
                                        "frame's stamp (plus the calibrated lag) is this close to the pulse time; "
                                        "under half the laser period")
    max_pairing_mismatches: int = Field(5, ge=0, description="frames per run whose pulse disagreed in id or that "
                                        "no pulse agreed with in time, before aborting")
    clock_resync_s: float = Field(10.0, gt=0, le=600, description="how often the trigger box's clock is "
                                  "re-synchronised while emitting")


class RecordingSpec(_Model):
    previews: bool = Field(False, description="also record 8-bit previews of the channel data and the "
                           "beamformed image (/scanner/channel_preview, /tracking/beamformed) for Foxglove")


class Protocol(_Model):
    name: str
    description: str = ""
    laser: LaserSettings = LaserSettings()
    sweep: SweepSpec = SweepSpec()
    approach: ApproachSpec = ApproachSpec()
    tracking: TrackingSpec = TrackingSpec()
    watchdog: WatchdogSpec = WatchdogSpec()
    recording: RecordingSpec = RecordingSpec()
    calibration: str | None = Field(None, description="calibration file, relative to the protocol file")
    max_calibration_residual_mm: float = Field(1.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> Protocol:
        half_period_ms = 500.0 / self.laser.prf_hz
        if self.watchdog.pairing_tolerance_ms >= half_period_ms:
            raise ValueError(f"watchdog.pairing_tolerance_ms ({self.watchdog.pairing_tolerance_ms:g}) must be under "
                             f"half the laser period ({half_period_ms:g} ms at {self.laser.prf_hz:g} Hz), so that "
                             "only one pulse can agree with a frame")
        return self


# ------------------------------------------------------------------------------------------------
# Rig
# ------------------------------------------------------------------------------------------------


class WorkspaceBox(_Model):
    """Where the tool tip may go, as an axis-aligned box in `base`."""

    min_mm: Vec3
    max_mm: Vec3

    @model_validator(mode="after")
    def _check(self) -> WorkspaceBox:
        for axis, lo, hi in zip("xyz", self.min_mm, self.max_mm, strict=True):
            _ordered(f"{axis} bounds", lo, hi)
        return self

    def contains_mm(self, point_mm: Vec3, margin_mm: float = 0.0) -> bool:
        return all(
            lo + margin_mm <= p <= hi - margin_mm
            for p, lo, hi in zip(point_mm, self.min_mm, self.max_mm, strict=True)
        )


class RobotLimits(_Model):
    """The rig's own limits; the ceilings are the UR5e driver's (1 m/s, 1.5 m/s^2), which refuses more."""

    max_speed_mm_s: float = Field(250.0, gt=0, le=1000, description="tool speed limit")
    max_accel_mm_s2: float = Field(1500.0, gt=0, le=1500, description="tool acceleration limit")


class LaserLimits(_Model):
    wavelength_nm: FloatRange = (690.0, 950.0)
    prf_hz: FloatRange = (1.0, 20.0)

    @model_validator(mode="after")
    def _check(self) -> LaserLimits:
        _ordered("wavelength_nm", *self.wavelength_nm)
        _ordered("prf_hz", *self.prf_hz)
        return self


class RealRobotConfig(_Model):
    host: str
    frequency_hz: float = Field(500.0, gt=0, le=500)
    tcp_offset: PoseConfig = PoseConfig(translation_mm=(0.0, 0.0, 0.0))


class RealLaserConfig(_Model):
    port: str
    baud: int | None = None
    dialect: str | None = Field(None, description="dialect table; the shipped Opotek default when absent")


class TriggerConfig(_Model):
    kind: Literal["serial_box", "scanner"] = Field(
        "serial_box", description="serial_box: a pulse counter on a serial port; scanner: the Vantage's trigger stamps"
    )
    port: str | None = None
    baud: int = 115200


class RealScannerConfig(_Model):
    host: str
    port: int = Field(30100, ge=1, le=65535, description="hilCfg.port of hilSendFrame.m (the default of both is 30100)")
    hello_timeout_s: float = Field(3.0, gt=0, le=60, description="longest wait after connecting for the sender's hello")


class ScannerExpectation(_Model):
    """What the scanner's hello must say for a run to start; absent fields accept anything."""

    n_samples: int | None = Field(None, ge=1)
    n_channels: int | None = Field(None, ge=1)
    fs_hz: float | None = Field(None, gt=0)
    sound_speed_m_s: float | None = Field(None, gt=0)
    element_pitch_m: float | None = Field(None, gt=0)
    t0_s: float | None = None
    sender_version: str | None = None


class DeviceDeadlines(_Model):
    """How long each device may take to accept a connection and give its first answer.

    A device past its deadline is "not answering": `hil doctor` says so and `hil run` ends with
    exit 1 before anything moves or emits. The laser's own replies time out as its dialect file
    says (`reply_timeout_s`); `laser_s` bounds the whole of `hil doctor`'s laser check.
    """

    robot_s: float = Field(3.0, gt=0, le=60, description="UR controller: TCP connect and the RTDE handshake's "
                           "reply, then the first data package")
    laser_s: float = Field(5.0, gt=0, le=120, description="hil doctor's laser check: open, identify, status")
    trigger_s: float = Field(1.0, gt=0, le=60, description="trigger box: the reply to each SYNC? at connect")
    scanner_s: float = Field(2.0, gt=0, le=60, description="Vantage host: TCP connect")


class Rig(_Model):
    name: str
    kind: Literal["sim", "real"]
    nominal_probe_pose_in_base: PoseConfig
    workspace_box_mm: WorkspaceBox
    tool_rotation_deg: Vec3 = Field((180.0, 0.0, 0.0), description="tool orientation in base during sweeps")
    tip_lit_length_mm: float = Field(0.0, ge=0, le=20, description="how far up the tool axis the laser lights "
                                     "its tip: a fibre's or needle's tip is a point (0); beyond 2.1 mm the speed "
                                     "fit reads each waveform's full window only (sound_speed.for_tip)")
    robot_limits: RobotLimits = RobotLimits()
    laser_limits: LaserLimits = LaserLimits()
    sim: SimSettings | None = None
    robot: RealRobotConfig | None = None
    laser: RealLaserConfig | None = None
    trigger: TriggerConfig | None = None
    scanner: RealScannerConfig | None = None
    deadlines: DeviceDeadlines = DeviceDeadlines()
    scanner_expect: ScannerExpectation | None = Field(None, description="what the scanner's hello must say (frame "
                                                     "shape, fs, sound speed, ...): a run refuses another sender, "
                                                     "exit 2, before anything moves")

    @model_validator(mode="after")
    def _check(self) -> Rig:
        if self.kind == "sim" and self.sim is None:
            raise ValueError("a rig of kind 'sim' needs a 'sim' section")
        if self.kind == "real":
            missing = [k for k in ("robot", "laser", "scanner") if getattr(self, k) is None]
            if missing:
                raise ValueError(f"a rig of kind 'real' needs sections: {', '.join(missing)}")
        return self


# ------------------------------------------------------------------------------------------------
# Loading, with messages a person can act on
# ------------------------------------------------------------------------------------------------


def _allowed_fields(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str] | None:
    """The field names allowed where an unknown key `loc[-1]` was found."""
    current: Any = model
    for part in loc[:-1]:
        if isinstance(part, int) or not (isinstance(current, type) and issubclass(current, BaseModel)):
            return None
        field = current.model_fields.get(part)
        if field is None:
            return None
        annotation = field.annotation
        candidates = [annotation, *getattr(annotation, "__args__", ())]
        current = next((c for c in candidates if isinstance(c, type) and issubclass(c, BaseModel)), None)
    if isinstance(current, type) and issubclass(current, BaseModel):
        return list(current.model_fields)
    return None


def format_validation_error(path: Path, model: type[BaseModel], error: ValidationError) -> str:
    lines = []
    for e in error.errors():
        loc = tuple(e["loc"])
        where = ".".join(str(p) for p in loc) or "(top level)"
        if e["type"] == "extra_forbidden":
            allowed = _allowed_fields(model, loc)
            hint = f" (allowed: {', '.join(allowed)})" if allowed else ""
            lines.append(f"{path}: {where}: unknown key{hint}")
        elif e["type"] == "missing":
            lines.append(f"{path}: {where}: required field is missing")
        else:
            got = e.get("input")
            got_text = "" if isinstance(got, dict | list) else f" (got {got!r})"
            lines.append(f"{path}: {where}: {e['msg']}{got_text}")
    return "\n".join(lines)


def load_yaml(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{path}: malformed YAML{where}: {problem}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of keys at the top level, got {type(data).__name__}")
    return data


def _load(path: Path, model: type[_Model]) -> Any:
    data = load_yaml(path)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(Path(path), model, exc)) from exc


def load_protocol(path: Path) -> Protocol:
    result: Protocol = _load(path, Protocol)
    return result


def load_rig(path: Path) -> Rig:
    result: Rig = _load(path, Rig)
    return result


def json_schemas() -> dict[str, Any]:
    return {"protocol": Protocol.model_json_schema(), "rig": Rig.model_json_schema()}
