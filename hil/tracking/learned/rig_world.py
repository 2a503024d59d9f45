"""Frames of a simulated rig's own world at chosen tip positions, without a robot or a run.

Shared by `hil evaluate --rig` (scores on the rig's world) and `hil dataset --rig` (training frames
of it): both place the tool tip at random points of the true probe's image plane that lie inside
the rig's workspace box, and ask the rig's `SimWorld` for the frame the simulated Vantage would
send for a pulse with the tip there.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sim_backends.settings import SimSettings
from sim_backends.world import SimWorld

__all__ = ["TIP_AXIAL_M", "TIP_LATERAL_M", "draw_tip", "make_world"]

TIP_LATERAL_M = (-20e-3, 20e-3)     # the study's sweep spans +-19 mm
TIP_AXIAL_M = (25e-3, 60e-3)        # around its 40 mm depth


def make_world(settings: SimSettings, tool_rotvec: Any, seed: int) -> SimWorld:
    """The rig's world for `seed`, its tool held at `tool_rotvec` (base frame); the robot only orients the tool."""
    from sim_backends.clock import SimClock
    from sim_backends.robot import SimRobot

    return SimWorld(settings, SimRobot(SimClock(), [0.0, 0.0, 0.0], tool_rotvec), seed)


def draw_tip(world: SimWorld, rig: Any, rng: np.random.Generator, elevation_m: float = 0.0,
             min_reflector_distance_m: float = 0.0) -> tuple[float, float, float]:
    """A tip (lateral, elevation, axial) in the true probe frame inside the rig's workspace box.

    Drawn lateral then axial until the point lies in the box (and, with `min_reflector_distance_m`,
    at least that far on the probe's side of every reflector of the world: a tip is never inside a
    beaker wall). `elevation_m` > 0 draws the elevation within +-that, after the in-plane position.
    """
    while True:
        lateral = float(rng.uniform(*TIP_LATERAL_M))
        axial = float(rng.uniform(*TIP_AXIAL_M))
        elevation = float(rng.uniform(-elevation_m, elevation_m)) if elevation_m > 0 else 0.0
        tip = (lateral, elevation, axial)
        base_mm = 1e3 * world.probe_in_base.apply(np.asarray(tip))
        if not rig.workspace_box_mm.contains_mm(tuple(float(v) for v in base_mm)):
            continue
        if min_reflector_distance_m > 0 and not _clear_of_reflectors(world.settings, tip, min_reflector_distance_m):
            continue
        return tip


def _clear_of_reflectors(settings: SimSettings, tip: tuple[float, float, float], margin_m: float) -> bool:
    for r in settings.reflectors:
        n = np.asarray(r.normal, dtype=np.float64)
        n /= np.linalg.norm(n)
        p = np.asarray(r.point_mm, dtype=np.float64) / 1000.0
        probe_side = -float(p @ n)                  # the probe face's centre is the origin
        d = float((np.asarray(tip) - p) @ n)
        if d * np.sign(probe_side) < margin_m:
            return False
    return True
