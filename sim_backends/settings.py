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


class ScannerBadHeaderFault(_Fault):
    kind: Literal["scanner_bad_header"]
    count: int = Field(1, ge=1, le=100_000, description="frames whose header carries `sound_speed_m_s`")
    sound_speed_m_s: float = Field(float("nan"), description="what those headers say (NaN by default)")


class ScannerSkipCallbackFault(_Fault):
    kind: Literal["scanner_skip_callback"]
    count: int = Field(1, ge=1, le=100_000, description="acquisitions whose callback never runs: no frame, "
                       "and the Vantage's count (so its pulse ids) falls behind the laser's")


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


RobotStopKind = Literal["protective_stop", "safeguard_stop", "emergency_stop_robot", "emergency_stop_system",
                        "safety_violation", "safety_fault", "powered_off"]


class RobotSafetyStopFault(_Fault):
    kind: Literal["robot_safety_stop"]
    stop: RobotStopKind = Field("protective_stop", description="which of a UR's stops the controller reports")


class RobotPoseStallFault(_Fault):
    kind: Literal["robot_pose_stall"]
    duration_s: float = Field(0.2, gt=0, le=600)


SimFault = Annotated[
    ScannerDisconnectFault | ScannerCorruptFrameFault | ScannerBadHeaderFault | ScannerSkipCallbackFault
    | FrameDropFault
    | LaserSerialTimeoutFault | LaserFaultFault | RobotProtectiveStopFault | RobotSafetyStopFault
    | RobotPoseStallFault,
    Field(discriminator="kind"),
]


# ------------------------------------------------------------------------------------------------
# The bench's world effects (every one off by default, so the shipped rigs keep their figures)
# ------------------------------------------------------------------------------------------------


class LayerSpec(StrictModel):
    """A layer parallel to the probe face, between the face and the medium (a lens, a tissue layer)."""

    thickness_mm: float = Field(..., gt=0, le=200)
    sound_speed_m_s: float = Field(..., ge=300, le=7000)


class AberrationSpec(StrictModel):
    """A phase screen at the probe face: an arrival-time error per element, fixed for the run.

    Gaussian, spatially correlated along the array: `correlation_mm` is the full width at half
    maximum of its autocorrelation (the convention of the chest-wall and test-screen literature).
    With `drift_period_s` the screen turns slowly into another independent one and back, its rms
    unchanged (a medium whose temperature moves).
    """

    rms_ns: float = Field(0.0, ge=0, le=1000)
    correlation_mm: float = Field(2.5, gt=0, le=1000)
    drift_period_s: float = Field(0.0, ge=0, description="0: no drift")


class TipSpec(StrictModel):
    """The tool's lit tip, extended along the tool axis from the geometric tip, proximally."""

    length_mm: float = Field(0.0, ge=0, le=30, description="0: one sphere centred on the tip, as before")
    diameter_mm: float | None = Field(None, gt=0, le=10, description="default: sim.tip_diameter_mm")
    spheres: int = Field(3, ge=1, le=16, description="spheres the extended tip is rendered as, evenly along it")


class HolderSpec(StrictModel):
    """The holder around the tool (fibres, 3-D print): a weak absorber proximal along the tool axis."""

    offset_mm: float = Field(5.0, gt=0, le=100, description="from the geometric tip, along the tool axis")
    amplitude: FloatRange = Field((0.1, 0.2), description="peak relative to the tip's (same units as tip_amplitude)")
    diameter_mm: float = Field(2.0, gt=0, le=20)

    @model_validator(mode="after")
    def _check(self) -> HolderSpec:
        check_ordered("amplitude", *self.amplitude)
        if self.amplitude[0] < 0:
            raise ValueError("amplitude must not be negative")
        return self


class ToolSpec(StrictModel):
    """The tool that rides on the robot: its tip's shape and its holder, both along the tool's own axis."""

    tip: TipSpec = TipSpec()
    holder: HolderSpec | None = None


class ReflectorSpec(StrictModel):
    """A plane of the scene (a beaker wall), in the true probe frame: each tool absorber gets a mirror
    image across it, scaled by the pressure reflection coefficient; the image's longer distance is
    the reflected path's, so its delay is the extra path."""

    point_mm: Vec3 = Field(..., description="a point on the plane, probe frame (lateral, elevation, axial)")
    normal: Vec3 = Field(..., description="the plane's normal (need not be unit length)")
    coefficient: float = Field(..., ge=-1, le=1, description="pressure reflection coefficient")

    @model_validator(mode="after")
    def _check(self) -> ReflectorSpec:
        if sum(v * v for v in self.normal) < 1e-12:
            raise ValueError("normal must not be zero")
        return self


class ElementSpec(StrictModel):
    """The array's elements: a sensitivity spread fixed for the run, and elements that receive nothing."""

    gain_sd_db: float = Field(0.0, ge=0, le=20)
    dead: list[Annotated[int, Field(ge=0, le=63)]] = Field(default_factory=list,
                                                          description="element indices 0-63 (the P4-2v's 64)")

    @model_validator(mode="after")
    def _check(self) -> ElementSpec:
        if len(set(self.dead)) != len(self.dead):
            raise ValueError("dead: an element is listed twice")
        return self


class PickupSpec(StrictModel):
    """The laser's Q-switch pickup: a common-mode burst on all channels at t = 0."""

    amplitude_counts: float = Field(0.0, ge=0, le=32768, description="peak, ADC counts")
    ring_us: float = Field(1.0, gt=0, le=50, description="1/e decay time of its ringing")
    frequency_mhz: float = Field(2.7, gt=0, le=20)


class RobotErrorSpec(StrictModel):
    """Where the real tool tip is, against what the controller reports."""

    repeatability_mm: float = Field(0.0, ge=0, le=5, description="ISO 9283 repeatability (taken as 3 sigma)")
    path_error_mm: float = Field(0.0, ge=0, le=10,
                                 description="rms path-following error at 10 mm/s (scales with speed)")
    pose_lag_ms: float = Field(0.0, ge=0, le=100, description="reported pose behind the real motion")
    tcp_offset_error_mm: Vec3 = Field((0.0, 0.0, 0.0), description="real tip minus the configured TCP, tool frame")


class SimSenderSpec(StrictModel):
    """What the simulated Vantage's sender says in its hello (the frames themselves follow the world)."""

    sender_version: str = Field("sim-vantage", max_length=32)
    wire_version: int = Field(2, ge=0, le=65535, description="another value simulates a sender of another version")
    pulse_id_offset: int = Field(0, ge=0, description="added to the sender's acquisition count (hilCfg.pulseIdOffset)")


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
    layers: list[LayerSpec] = Field(default_factory=list, description="between the probe face and the medium")
    aberration: AberrationSpec = AberrationSpec()
    tool: ToolSpec | None = Field(None, description="the tip's shape and the holder; none: one sphere at the tip")
    reflectors: list[ReflectorSpec] = Field(default_factory=list, description="planes of the scene, mirror images")
    noise_floor_counts: float = Field(0.0, ge=0, le=8192, description="band-passed electronic noise, rms ADC counts")
    noise_band_mhz: FloatRange = Field((1.7, 3.7), description="the receive band the floor is shaped by")
    pickup: PickupSpec = PickupSpec()
    elements: ElementSpec = ElementSpec()
    laser_energy_sd: float = Field(0.0, ge=0, le=0.5, description="pulse-to-pulse energy spread, fraction rms; "
                                   "the signal scales with each pulse's energy")
    robot_errors: RobotErrorSpec = RobotErrorSpec()
    sender: SimSenderSpec = SimSenderSpec()

    @model_validator(mode="after")
    def _check(self) -> SimSettings:
        if self.channel_snr_db is not None:
            check_ordered("channel_snr_db", *self.channel_snr_db)
        check_ordered("tip_amplitude", *self.tip_amplitude)
        check_ordered("noise_band_mhz", *self.noise_band_mhz)
        if self.noise_band_mhz[0] <= 0:
            raise ValueError("noise_band_mhz must be positive")
        return self
