"""`hil bench`: the speed figures the README reports, measured on this machine.

- the forward model's frames per second (64 x 1024, one thread);
- the detector's milliseconds per frame on rendered frames;
- the whole simulated protocol in fast mode (wall time against experiment time), and optionally
  paced to the wall clock (frame rate held, frames dropped).
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from drivers.interfaces import ChannelFrame
from hil.config import load_protocol, load_rig
from hil.session import RunRequest, execute_run, prepare_run
from hil.tracking.registry import make_detector
from sim_backends.acoustics import ProbeGeometry, bench_render, random_scene, render_frames

DEFAULT_RIG = Path(__file__).resolve().parents[1] / "protocols" / "sim_rig.yaml"


def bench_detector(name: str, n_frames: int, seed: int = 0) -> dict[str, float]:
    geometry = ProbeGeometry()
    rng = np.random.default_rng(seed)
    scenes = [random_scene(rng) for _ in range(n_frames)]
    data = render_frames(geometry, scenes, rng)
    detector = make_detector(name)
    times: list[float] = []
    for i, scene in enumerate(scenes):
        frame = ChannelFrame(data[i], geometry.fs_hz, scene.sound_speed_m_s, geometry.pitch_m, 0.0, i, i, 0)
        t0 = time.perf_counter()
        detector.detect(frame)
        times.append(time.perf_counter() - t0)
    times.sort()
    return {"median_ms": 1e3 * statistics.median(times), "p95_ms": 1e3 * times[int(0.95 * (len(times) - 1))]}


def bench_protocol(protocol_path: Path, realtime: bool) -> dict[str, Any]:
    protocol = load_protocol(protocol_path)
    with tempfile.TemporaryDirectory() as tmp:
        req = RunRequest(protocol_path, protocol, DEFAULT_RIG, load_rig(DEFAULT_RIG), None, Path(tmp) / "run", 0,
                         realtime)
        result = execute_run(prepare_run(req))
    return {
        "outcome": result.cause or "complete",
        "wall_s": round(result.wall_s, 2),
        "experiment_s": round(result.stats.experiment_s, 2),
        "wall_over_experiment": round(result.wall_s / max(result.stats.experiment_s, 1e-9), 3),
        "frames": result.stats.frames,
        "poses": result.stats.poses,
        "frame_rate_hz": result.report.get("frame_rate_hz"),
        "dropped_frames": result.stats.dropped_frames,
        "frames_without_pulse": result.stats.frames_without_pulse,
        "detect_ms_median": result.report.get("detect_ms_median"),
    }


def run_benchmarks(n_frames: int, protocol_path: Path, realtime: bool = False, skip_run: bool = False,
                   console: Console | None = None) -> dict[str, Any]:
    console = console or Console()
    figures: dict[str, Any] = {}
    figures["render_frames_per_s"] = round(bench_render(n_frames), 1)
    figures["render_batch_frames_per_s"] = round(bench_render(n_frames, batch=True), 1)
    figures["das_detect"] = {k: round(v, 3) for k, v in bench_detector("das", min(n_frames, 300)).items()}
    if not skip_run:
        figures["protocol_fast"] = bench_protocol(protocol_path, realtime=False)
        if realtime:
            figures["protocol_realtime"] = bench_protocol(protocol_path, realtime=True)
    table = Table(title="hil bench", show_header=False)
    table.add_row("forward model (64 x 1024, one thread)", f"{figures['render_frames_per_s']:.0f} frames/s")
    table.add_row("forward model, batched", f"{figures['render_batch_frames_per_s']:.0f} frames/s")
    das = figures["das_detect"]
    table.add_row("delay-and-sum detector", f"{das['median_ms']:.2f} ms/frame median, {das['p95_ms']:.2f} p95")
    runs = (("protocol_fast", "whole protocol, fast sim"), ("protocol_realtime", "whole protocol, --realtime"))
    for key, label in runs:
        if key in figures:
            f = figures[key]
            table.add_row(label, f"{f['wall_s']} s wall for {f['experiment_s']} s of experiment "
                          f"({f['wall_over_experiment']}x), {f['frames']} frames at {f['frame_rate_hz']} Hz, "
                          f"{f['dropped_frames']} dropped, {f['outcome']}")
    console.print(table)
    return figures
