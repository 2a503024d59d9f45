"""hil: the orchestrator. CLI, config, runner, tracking, recording and report.

`hil` depends on the device interfaces in `drivers.interfaces` only; concrete devices, real or
simulated, come from the rig factory (`hil.rig`).
"""

__version__ = "0.1.0"
