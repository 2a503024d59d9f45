"""The simulated world's settings: the rig file's `sim` section, as pydantic models.

They live here, below both the orchestrator (`hil`) and the simulated devices, so that
`sim_backends` never imports `hil`: the orchestrator parses the rig file with these models
(`hil.config` re-exports them) and hands the simulated rig only what it needs. Unknown keys are
errors, as everywhere in the rig file.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from drivers.geometry import RigidTransform


class StrictModel(BaseModel):
    """A settings model: unknown keys are errors, values frozen once parsed."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def check_ordered(name: str, lo: float, hi: float) -> None:
    if lo > hi:
        raise ValueError(f"{name}: the first value ({lo}) must not exceed the second ({hi})")


Vec3 = tuple[float, float, float]
FloatRange = tuple[float, float]
IntRange = tuple[Annotated[int, Field(ge=0)], Annotated[int, Field(ge=0)]]


class PoseConfig(StrictModel):
    """A pose as the lab writes it: millimetres and extrinsic x-y-z Euler angles in degrees."""

    translation_mm: Vec3
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)

    def transform(self) -> RigidTransform:
        return RigidTransform.from_mm_deg(self.translation_mm, self.rotation_deg)


class ArtifactSpec(StrictModel):
    count: IntRange = (0, 1)
    amplitude: FloatRange = (0.01, 0.5)
    bright_fraction: float = Field(0.05, ge=0, le=1)
    bright_amplitude: FloatRange = (0.77, 1.05)

    @model_validator(mode="after")
    def _check(self) -> ArtifactSpec:
        check_ordered("count", *self.count)
        check_ordered("amplitude", *self.amplitude)
        check_ordered("bright_amplitude", *self.bright_amplitude)
        return self


class ClutterSpec(StrictModel):
    count: IntRange = (0, 0)
    amplitude: FloatRange = (0.05, 0.3)
    depth_above_tip_mm: FloatRange = (2.0, 15.0)

    @model_validator(mode="after")
    def _check(self) -> ClutterSpec:
        check_ordered("count", *self.count)
        check_ordered("amplitude", *self.amplitude)
        check_ordered("depth_above_tip_mm", *self.depth_above_tip_mm)
        return self


class _Fault(StrictModel):
    at_s: float = Field(..., ge=0, description="seconds after the run's first pulse")


class ScannerDisconnectFault(_Fault):
    kind: Literal["scanner_disconnect"]
    duration_s: float = Field(1.0, gt=0, le=600)


class ScannerCorruptFrameFault(_Fault):
    kind: Literal["scanner_corrupt_frame"]
    corruption: Literal["bad_magic", "wrong_length", "truncated"] = "bad_magic"


class FrameDropFault(_Fault):
    kind: Literal["frame_drop"]
    count: int = Field(1, ge=1, le=100_000)


class LaserSerialTimeoutFault(_Fault):
    kind: Literal["laser_serial_timeout"]


class LaserFaultFault(_Fault):
    kind: Literal["laser_fault"]
    interlock: bool = Field(False, description="an open interlock rather than a reported error")
    code: int = 42
    text: str = "simulated laser error"


class RobotProtectiveStopFault(_Fault):
    kind: Literal["robot_protective_stop"]


class RobotPoseStallFault(_Fault):
    kind: Literal["robot_pose_stall"]
    duration_s: float = Field(0.2, gt=0, le=600)


SimFault = Annotated[
    ScannerDisconnectFault | ScannerCorruptFrameFault | FrameDropFault | LaserSerialTimeoutFault
    | LaserFaultFault | RobotProtectiveStopFault | RobotPoseStallFault,
    Field(discriminator="kind"),
]


class SimSettings(StrictModel):
    """The simulated world's truth, which the orchestrator never reads directly."""

    seed: int = Field(0, ge=0)
    sound_speed_m_s: float = Field(1540.0, ge=1300, le=1800, description="the medium's speed of sound: only the "
                                   "world's renderer reads it")
    assumed_sound_speed_m_s: float = Field(1540.0, ge=1300, le=1800, description="the speed the simulated Vantage "
                                           "sequence assumes, stamped in every frame header (a real rig does not "
                                           "know the medium's)")
    channel_snr_db: FloatRange | None = Field((-5.0, 2.0), description="drawn per frame: noise scaled to the "
                                              "frame's signal (k-Wave's addNoise); null: none")
    tip_diameter_mm: float = Field(1.5, gt=0, le=5)
    tip_amplitude: FloatRange = (0.9, 1.1)
    reflection_artifacts: ArtifactSpec = ArtifactSpec()
    clutter: ClutterSpec = ClutterSpec()
    probe_pose_in_base: PoseConfig
    scanner_lag_ms: float = Field(0.0, ge=-1000, le=1000, description="scanner clock behind the robot clock")
    robot_start_mm: Vec3 | None = Field(None, description="tool tip at power-on, in base")
    faults: list[SimFault] = Field(default_factory=list, description="faults to inject, by kind")

    @model_validator(mode="after")
    def _check(self) -> SimSettings:
        if self.channel_snr_db is not None:
            check_ordered("channel_snr_db", *self.channel_snr_db)
        check_ordered("tip_amplitude", *self.tip_amplitude)
        return self
