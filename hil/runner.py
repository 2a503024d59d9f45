"""The protocol runner: preflight, connect, approach, the sweeps with tracking and recording, safe stop."""

from __future__ import annotations

from collections.abc import Callable

from drivers.geometry import RigidTransform
from hil.acquisition import Acquisition, RunAborted, RunContext, RunStats
from hil.config import Protocol, Rig
from hil.plan import SweepPlan, plan_sweep, preflight
from hil.recording.writer import Recorder
from hil.rig import RigDevices
from hil.tracking.tracker import Tracker

__all__ = ["RunAborted", "RunContext", "RunStats", "Runner"]


class Runner:
    def __init__(
        self,
        protocol: Protocol,
        rig: Rig,
        devices: RigDevices,
        tracker: Tracker,
        recorder: Recorder,
        probe_in_base: RigidTransform,
        context: RunContext,
        progress: Callable[[RunStats, float], None] | None = None,
    ) -> None:
        self.protocol, self.rig = protocol, rig
        self.probe_in_base = probe_in_base
        self.context = context
        self.plan: SweepPlan = plan_sweep(protocol, rig, probe_in_base)
        self.acq = Acquisition(rig, devices, tracker, recorder, protocol.watchdog, protocol.laser.prf_hz)
        self.stats = self.acq.stats
        self.event = self.acq.event
        self._progress = progress

    def run(self) -> str | None:
        """Run the protocol; returns None on success, or the one-line cause of an abort."""
        preflight(self.protocol, self.rig, self.plan)  # refuses before anything connects
        return self.acq.run(self._sweep, self.context, self.probe_in_base, "protocol complete")

    def _sweep(self) -> None:
        acq, p = self.acq, self.protocol
        acq.arm(p.laser.wavelength_nm)
        acq.event("info", "approach", "moving to the sweep start")
        acq.move_and_wait(self.plan.start, p.approach.speed_mm_s / 1000.0, p.approach.accel_mm_s2 / 1000.0)
        acq.start_emission(f"emission on, {p.laser.wavelength_nm} nm at {p.laser.prf_hz} Hz")
        acq.acquire_for(p.sweep.lead_in_s)
        acq.event("info", "sweep_start", f"{p.sweep.n_legs} legs of {p.sweep.length_mm} mm at "
                  f"{p.sweep.speed_mm_s} mm/s")
        robot = acq.devices.robot
        robot.move_path(list(self.plan.waypoints), asynchronous=True)
        t_start = acq.clock.now_ns()
        while not robot.motion_done():
            acq.acquire_one()
            acq.check_robot("sweeping")
            if self._progress is not None:
                done = (acq.clock.now_ns() - t_start) / 1e9 / max(self.plan.sweep_duration_s, 1e-9)
                self._progress(self.stats, min(done, 1.0))
        acq.stop_emission("sweeps done")
        acq.event("info", "sweep_end", "sweeps done, emission off")
