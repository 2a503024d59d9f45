"""The UR e-Series safety state as the controller reports it over RTDE, decoded into named causes.

ur_rtde's `isProtectiveStopped`/`isEmergencyStopped` look at two bits of `safety_status_bits`
only; a safeguard stop, a safety fault or violation, or an arm that is simply powered off would
otherwise surface as a vague "control script not running". The controller says exactly which
it is in three values, `robot_mode`, `safety_mode` and `safety_status_bits`; this module turns
them into causes with a code (for `/events`), a text, and what the operator does on the pendant.

The enumerations are UR's (`ur/datatypes.h` of Universal_Robots_Client_Library; the status bits
as ur_rtde's `rtde_control_interface.h` numbers them). Pure functions: tested without a robot,
and shared by the UR5e driver and the simulated arm so both report a stop the same way.
"""

from __future__ import annotations

import enum

from drivers.interfaces import SafetyCause


class RobotMode(enum.IntEnum):
    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(enum.IntEnum):
    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


class SafetyStatusBit(enum.IntEnum):
    """Bit numbers of RTDE's `safety_status_bits`."""

    NORMAL = 0
    REDUCED = 1
    PROTECTIVE_STOPPED = 2
    RECOVERY = 3
    SAFEGUARD_STOPPED = 4
    SYSTEM_EMERGENCY_STOPPED = 5
    ROBOT_EMERGENCY_STOPPED = 6
    EMERGENCY_STOPPED = 7
    VIOLATION = 8
    FAULT = 9
    STOPPED_DUE_TO_SAFETY = 10


def bits(*names: SafetyStatusBit) -> int:
    """The `safety_status_bits` word with these bits set."""
    word = 0
    for name in names:
        word |= 1 << int(name)
    return word


_POWER_ON_AND_RELEASE = ("then power the arm on and release the brakes: on the pendant tap the status button at "
                         "the bottom left, ON, then START (or the dashboard's `power on` and `brake release`)")
_AFTER = "; then run `hil doctor`, which re-uploads hil's control script"

# code -> (what happened, what the operator does). The codes go to /events as `robot_<code>`.
CAUSES: dict[str, tuple[str, str]] = {
    "emergency_stop_robot": (
        "emergency stop (robot): the pendant's emergency-stop button is pressed",
        "release the pendant's emergency-stop button (turn it), acknowledge the pop-up, "
        + _POWER_ON_AND_RELEASE + _AFTER),
    "emergency_stop_system": (
        "emergency stop (system): an external emergency-stop input of the control box is open",
        "release the cell's emergency-stop button wired to the control box and acknowledge the pop-up, "
        + _POWER_ON_AND_RELEASE + _AFTER),
    "emergency_stop": (
        "emergency stop",
        "release the emergency-stop button that was pressed, acknowledge the pop-up, "
        + _POWER_ON_AND_RELEASE + _AFTER),
    "safety_fault": (
        "safety fault: the safety system found a hardware or internal fault",
        "read the pendant's pop-up and the log; after fixing the cause tap 'Restart safety' in the pop-up "
        "(dashboard `restart safety`), " + _POWER_ON_AND_RELEASE + "; if it recurs, call UR service" + _AFTER),
    "safety_violation": (
        "safety violation: a safety limit or the safety configuration was violated",
        "read the pendant's pop-up (which limit, or a changed safety checksum), fix it, tap 'Restart safety' "
        "(dashboard `restart safety`), " + _POWER_ON_AND_RELEASE + _AFTER),
    "protective_stop": (
        "protective stop: the arm met a force, a collision or a limit and stopped",
        "find and remove what stopped the arm (in the water tank: the fibre, the probe holder), wait at least "
        "5 s after the stop, then tap 'Enable robot' in the pendant's Protective Stop pop-up (dashboard "
        "`unlock protective stop`)" + _AFTER),
    "safeguard_stop": (
        "safeguard stop: a safeguard input (door, light curtain, enabling device) is open",
        "close or reset the safeguard (and give the safeguard reset if the cell has one); the pop-up clears "
        "by itself" + _AFTER),
    "recovery": (
        "safety recovery mode: a joint is outside its safety limits",
        "move the arm back inside its limits by hand on the pendant (Move screen) in recovery mode" + _AFTER),
    "powered_off": (
        "the arm is powered off",
        _POWER_ON_AND_RELEASE[len("then "):] + _AFTER),
    "brakes_engaged": (
        "the arm is powered but its brakes are engaged (idle)",
        "release the brakes: on the pendant tap the status button at the bottom left, then START (dashboard "
        "`brake release`)" + _AFTER),
    "controller_not_ready": (
        "the controller is not ready (booting, disconnected from the arm, or updating firmware)",
        "wait for PolyScope to finish starting; if the arm stays 'disconnected' check the arm's cable to the "
        "control box" + _AFTER),
    "backdrive": (
        "the arm is in backdrive mode",
        "leave backdrive on the pendant (Initialize screen), then START" + _AFTER),
}


def cause(code: str, detail: str = "") -> SafetyCause:
    text, action = CAUSES[code]
    return SafetyCause(code, text + (f" ({detail})" if detail else ""), action)


def _mode_name(enum_type: type[enum.IntEnum], value: int) -> str:
    try:
        return enum_type(value).name
    except ValueError:
        return f"unknown {value}"


def decode_safety(robot_mode: int, safety_mode: int, safety_status_bits: int) -> tuple[SafetyCause, ...]:
    """Every named cause that keeps the arm from running a program, most severe first; () when none.

    The status bits are read first (the controller sets several at once, an e-stop is also
    "emergency stopped"); the safety mode catches the stops the bits have no bit of their own for
    (the three-position enabling device, the automatic-mode safeguard); the robot mode says
    whether the arm is powered and its brakes released.
    """
    detail = (f"robot mode {_mode_name(RobotMode, robot_mode)}, safety mode {_mode_name(SafetyMode, safety_mode)}, "
              f"safety status bits 0x{safety_status_bits:03x}")

    def has(bit: SafetyStatusBit) -> bool:
        return bool(safety_status_bits >> int(bit) & 1)

    codes: list[str] = []
    if has(SafetyStatusBit.ROBOT_EMERGENCY_STOPPED) or safety_mode == SafetyMode.ROBOT_EMERGENCY_STOP:
        codes.append("emergency_stop_robot")
    if has(SafetyStatusBit.SYSTEM_EMERGENCY_STOPPED) or safety_mode == SafetyMode.SYSTEM_EMERGENCY_STOP:
        codes.append("emergency_stop_system")
    if has(SafetyStatusBit.EMERGENCY_STOPPED) and not codes:
        codes.append("emergency_stop")
    if has(SafetyStatusBit.FAULT) or safety_mode == SafetyMode.FAULT:
        codes.append("safety_fault")
    if has(SafetyStatusBit.VIOLATION) or safety_mode == SafetyMode.VIOLATION:
        codes.append("safety_violation")
    if has(SafetyStatusBit.PROTECTIVE_STOPPED) or safety_mode == SafetyMode.PROTECTIVE_STOP:
        codes.append("protective_stop")
    if has(SafetyStatusBit.SAFEGUARD_STOPPED) or safety_mode in (
        SafetyMode.SAFEGUARD_STOP, SafetyMode.AUTOMATIC_MODE_SAFEGUARD_STOP,
        SafetyMode.SYSTEM_THREE_POSITION_ENABLING_STOP,
    ):
        codes.append("safeguard_stop")
    if has(SafetyStatusBit.RECOVERY) or safety_mode == SafetyMode.RECOVERY:
        codes.append("recovery")
    if robot_mode == RobotMode.POWER_OFF:
        codes.append("powered_off")
    elif robot_mode in (RobotMode.IDLE, RobotMode.POWER_ON):
        codes.append("brakes_engaged")
    elif robot_mode == RobotMode.BACKDRIVE:
        codes.append("backdrive")
    elif robot_mode != RobotMode.RUNNING:
        codes.append("controller_not_ready")
    return tuple(cause(code, detail) for code in codes)
