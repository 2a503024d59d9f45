"""Speed of the forward model and the delay-and-sum baseline on one core (not a test).

    .venv/bin/python tests/bench_acoustics.py

Pins every thread pool to one thread before numpy loads, so the figures are per core.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import time  # noqa: E402

import numpy as np  # noqa: E402

from drivers.interfaces import ChannelFrame  # noqa: E402
from hil.bench import bench_das  # noqa: E402
from hil.tracking.amplitude import signal_amplitude  # noqa: E402
from hil.tracking.das import DelayAndSumDetector  # noqa: E402
from sim_backends.acoustics import ProbeGeometry, Sphere, bench_render, render_frame  # noqa: E402


def main() -> None:
    single = bench_render(3000)
    batch = bench_render(6000, batch=True)
    print(f"render_frame   {single:8.0f} frames/s  {1e3 / single:6.3f} ms/frame  (Table I scenes, 64 x 1024)")
    print(f"render_frames  {batch:8.0f} frames/s  {1e3 / batch:6.3f} ms/frame")

    geometry = ProbeGeometry()
    frame = ChannelFrame(
        render_frame(geometry, [Sphere(2e-3, 40e-3)], 1540.0, -5.0, np.random.default_rng(0)),
        geometry.fs_hz, 1540.0, geometry.pitch_m, 0.0, 0, 0, 0,
    )
    t = time.perf_counter()
    DelayAndSumDetector().detect(frame)
    print(f"das first call {1e3 * (time.perf_counter() - t):8.1f} ms (delay tables built once per acquisition)")
    for key, value in bench_das(300).items():
        print(f"das {key:24s} {value:8.3f}")
    n = 2000
    t = time.perf_counter()
    for _ in range(n):
        signal_amplitude(frame, 2e-3, 40e-3)
    print(f"signal_amplitude {1e3 * (time.perf_counter() - t) / n:6.3f} ms/call (frame peak cached)")
    t = time.perf_counter()
    for k in range(200):
        fresh = ChannelFrame(frame.samples, frame.fs_hz, 1540.0, frame.element_pitch_m, 0.0, k, k, 0)
        signal_amplitude(fresh, 2e-3, 40e-3)
    print(f"signal_amplitude {1e3 * (time.perf_counter() - t) / 200:6.3f} ms/call (new frame)")


if __name__ == "__main__":
    main()
