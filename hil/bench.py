"""`hil bench`: the speed figures the README reports, measured on this machine.

- the forward model's frames per second (64 x 1024, one thread), on Table I scenes and as the
  bench rig's world renders them with every effect on;
- the detector's milliseconds per frame on rendered frames;
- the whole simulated protocol in fast mode (wall time against experiment time), and optionally
  paced to the wall clock (frame rate held, frames dropped).
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from drivers.interfaces import ChannelFrame
from hil.acquisition import FrameRecord
from hil.config import load_protocol, load_rig
from hil.session import RunRequest, execute_run, prepare_run
from hil.tracking.das import DelayAndSumDetector
from hil.tracking.learned.dataset import DEFAULT_ASSUMED_SOUND_SPEED_M_S
from hil.tracking.registry import make_detector
from sim_backends.acoustics import ProbeGeometry, Sphere, bench_render, random_scene, render_frame, render_frames

DEFAULT_RIG = Path(__file__).resolve().parents[1] / "protocols" / "sim_rig.yaml"
BENCH_RIG = Path(__file__).resolve().parents[1] / "protocols" / "sim_rig_bench.yaml"


def bench_world_render(rig_path: Path = BENCH_RIG, n_frames: int = 2000, seed: int = 0) -> float:
    """Frames per second of a rig's whole world on this thread (the bench's: every effect on).

    What the simulated Vantage does per pulse: the scene at the tip (tool, images, random
    reflections), the screen, the elements, the pulse's energy, the floor and the pickup; the tip at
    random places along the sweep, 40 mm deep.
    """
    from drivers.geometry import rotation_from_euler_xyz_deg, rotation_vector_from_rotation
    from sim_backends.clock import SimClock
    from sim_backends.robot import SimRobot
    from sim_backends.world import SimWorld

    rig = load_rig(rig_path)
    assert rig.sim is not None, f"{rig_path}: not a simulated rig"
    rotvec = rotation_vector_from_rotation(rotation_from_euler_xyz_deg(rig.tool_rotation_deg))
    world = SimWorld(rig.sim, SimRobot(SimClock(), [0.0, 0.0, 0.0], rotvec), seed)
    rng = np.random.default_rng(seed)
    tips = [(float(rng.uniform(-19e-3, 19e-3)), 0.0, 40e-3) for _ in range(n_frames)]
    for k in range(32):                                  # warm the template and noise tables
        world.frame_at(tips[k % n_frames], k, k * 100_000_000)
    t = time.perf_counter()
    for k, tip in enumerate(tips):
        world.frame_at(tip, k, k * 100_000_000)
    return n_frames / (time.perf_counter() - t)


def bench_detector(name: str, n_frames: int, seed: int = 0) -> dict[str, float]:
    geometry = ProbeGeometry()
    rng = np.random.default_rng(seed)
    # one sound speed, as in an acquisition (the detector caches its delay tables per acquisition)
    scenes = [dataclasses.replace(random_scene(rng), sound_speed_m_s=1540.0) for _ in range(n_frames)]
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


def _rss_mb() -> float:
    """Resident memory of this process (Linux /proc), without a dependency for it."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def bench_protocol(protocol_path: Path, realtime: bool, cycles: int | None = None,
                   sample_memory_frames: int = 0) -> dict[str, Any]:
    protocol = load_protocol(protocol_path)
    if cycles is not None:
        protocol = protocol.model_copy(update={"sweep": protocol.sweep.model_copy(update={"cycles": cycles})})
    memory: list[float] = []       # resident MB, every `sample_memory_frames` frames while acquiring

    def sample(record: FrameRecord) -> None:
        if sample_memory_frames and record.frame.frame_counter % sample_memory_frames == 0:
            memory.append(_rss_mb())

    with tempfile.TemporaryDirectory() as tmp:
        req = RunRequest(protocol_path, protocol, DEFAULT_RIG, load_rig(DEFAULT_RIG), None, Path(tmp) / "run", 0,
                         realtime)
        result = execute_run(prepare_run(req), listeners=[sample])
    latency = sorted(result.stats.latency_ms)
    figures: dict[str, Any] = {}
    if latency:
        figures["latency_ms_median"] = round(statistics.median(latency), 2)
        figures["latency_ms_p99"] = round(latency[int(0.99 * (len(latency) - 1))], 2)
    if len(memory) >= 4:
        # from the second tenth on: the first frames build the detector's tables and fill buffers
        first, last = memory[len(memory) // 10: len(memory) // 5 + 1], memory[-max(1, len(memory) // 10):]
        figures["rss_mb_early"] = round(statistics.mean(first), 1)
        figures["rss_mb_last_tenth"] = round(statistics.mean(last), 1)
        figures["rss_mb_max"] = round(max(memory), 1)
        growth = figures["rss_mb_last_tenth"] / figures["rss_mb_early"] - 1
        figures["rss_growth_percent"] = round(100 * growth, 1)
        figures["rss_samples"] = len(memory)
    return figures | {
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
        "rerun_write_s": result.report.get("rerun_write_s"),
    }


def bench_das(n_frames: int = 200, seed: int = 0) -> dict[str, float]:
    """ms per frame and median absolute errors on 1.5 mm sources, 20-60 mm deep, ±25 mm, SNR -5..2."""
    geometry = ProbeGeometry()
    rng = np.random.default_rng(seed)
    det = DelayAndSumDetector()
    frames, truth = [], []
    for k in range(n_frames):
        x, z = float(rng.uniform(-25e-3, 25e-3)), float(rng.uniform(20e-3, 60e-3))
        c = 1540.0
        samples = render_frame(geometry, [Sphere(x, z, 1.5e-3, float(rng.uniform(0.7, 1.1)))], c,
                               float(rng.uniform(-5, 2)), rng)
        frames.append(ChannelFrame(samples, geometry.fs_hz, c, geometry.pitch_m, 0.0, k, k, 0))
        truth.append((x, z))
    det.detect(frames[0])
    elapsed, err_x, err_z, found = [], [], [], 0
    for frame, (x, z) in zip(frames, truth, strict=True):
        t0 = time.perf_counter()
        dets = det.detect(frame)
        elapsed.append(time.perf_counter() - t0)
        if dets:
            best = max(dets, key=lambda d: d.score)
            found += 1
            err_x.append(abs(best.lateral_m - x))
            err_z.append(abs(best.axial_m - z))
    return {
        "ms_per_frame_median": 1e3 * float(np.median(elapsed)),
        "ms_per_frame_p95": 1e3 * float(np.percentile(elapsed, 95)),
        "found_fraction": found / n_frames,
        "lateral_mae_median_mm": 1e3 * float(np.median(err_x)) if err_x else math.nan,
        "axial_mae_median_mm": 1e3 * float(np.median(err_z)) if err_z else math.nan,
        "lateral_err_p95_mm": 1e3 * float(np.percentile(err_x, 95)) if err_x else math.nan,
        "axial_err_p95_mm": 1e3 * float(np.percentile(err_z, 95)) if err_z else math.nan,
    }


def bench_inference(detector_names: tuple[str, ...] = ("amplitude_aware", "das"), n_frames: int = 200,
                    seed: int = 0, threads: int | None = None, rounds: int = 5,
                    budget_s: float = 10.0, precision: str = "auto") -> dict[str, dict[str, Any]]:
    """ms per frame (median, p95) of each detector's `detect` on Table I frames (64 x 1024), same run.

    Each detector passes over the frames up to `rounds` times, and stops early once it has used
    `budget_s` (delay-and-sum, far slower, takes one pass). Why passes: a shared machine can slow
    down by a third or more for seconds at a time, and a pass of 200 frames takes about a second,
    so one pass may fall wholly in such a spell; the median over the passes' frames is the typical
    frame, and the passes' own medians, reported too, show the spells.

    The learned detectors run on their own number of torch threads (`detector.default_threads`)
    unless `threads` says another; for them also the network alone (batch 1, `inference_mode`) on
    those threads, which each row names.
    """
    import torch

    from hil.tracking.learned.detector import LearnedDetector

    geometry = ProbeGeometry()
    rng = np.random.default_rng(seed)
    scenes = [random_scene(rng) for _ in range(n_frames)]
    data = render_frames(geometry, scenes, rng)
    # the header says what a Vantage sequence assumes; the medium (Table I's 1440-1640 m/s) is the scene's
    frames = [ChannelFrame(data[i], geometry.fs_hz, DEFAULT_ASSUMED_SOUND_SPEED_M_S, geometry.pitch_m, 0.0, i, i, 0)
              for i in range(len(scenes))]
    figures: dict[str, dict[str, Any]] = {}
    for name in detector_names:
        det = make_detector(name, precision=precision)
        if threads is not None:
            torch.set_num_threads(threads)      # after the detector's own default
        for f in frames[:10]:
            det.detect(f)
        times: list[float] = []
        passes: list[float] = []
        start = time.perf_counter()
        while len(passes) < max(rounds, 1) and not (passes and time.perf_counter() - start > budget_s):
            this_pass = []
            for f in frames:
                t = time.perf_counter()
                det.detect(f)
                this_pass.append(time.perf_counter() - t)
            passes.append(1e3 * statistics.median(this_pass))
            times.extend(this_pass)
        times.sort()
        row: dict[str, Any] = {"median_ms": round(1e3 * statistics.median(times), 3),
                               "p95_ms": round(1e3 * times[int(0.95 * (len(times) - 1))], 3),
                               "frames": len(times), "pass_median_ms": [round(v, 3) for v in passes],
                               "precision": getattr(det, "precision", "")}
        if isinstance(det, LearnedDetector):
            net = []
            x = torch.from_numpy(data[0].astype(np.float32))[None, None]
            with torch.inference_mode():
                for _ in range(n_frames):
                    t = time.perf_counter()
                    det.forward(x)
                    net.append(time.perf_counter() - t)
            row["network_median_ms"] = round(1e3 * statistics.median(net), 3)
            row["torch_threads"] = torch.get_num_threads()
        figures[name] = row
    return figures


def run_benchmarks(n_frames: int, protocol_path: Path, realtime: bool = False, skip_run: bool = False,
                   soak_minutes: float = 0.0, rerun: bool = False, inference: bool = False,
                   console: Console | None = None,
                   inference_detectors: tuple[str, ...] = ("amplitude_aware", "das"),
                   inference_precision: str = "auto") -> dict[str, Any]:
    console = console or Console()
    figures: dict[str, Any] = {}
    figures["render_frames_per_s"] = round(bench_render(n_frames), 1)
    figures["render_batch_frames_per_s"] = round(bench_render(n_frames, batch=True), 1)
    figures["render_bench_world_frames_per_s"] = round(bench_world_render(BENCH_RIG, n_frames), 1)
    figures["das_detect"] = {k: round(v, 3) for k, v in bench_detector("das", min(n_frames, 300)).items()}
    if inference:
        figures["inference"] = bench_inference(inference_detectors, n_frames=min(n_frames, 200),
                                               precision=inference_precision)
    if not skip_run:
        figures["protocol_fast"] = bench_protocol(protocol_path, realtime=False)
        if realtime:
            figures["protocol_realtime"] = bench_protocol(protocol_path, realtime=True, sample_memory_frames=10)
    if rerun:
        figures["rerun"] = bench_rerun(protocol_path)
    if soak_minutes > 0:
        protocol = load_protocol(protocol_path)
        cycle_s = 2 * (protocol.sweep.length_mm / protocol.sweep.speed_mm_s + protocol.sweep.speed_mm_s
                       / protocol.sweep.accel_mm_s2)
        cycles = max(1, round(soak_minutes * 60 / cycle_s))
        figures["soak_realtime"] = bench_protocol(protocol_path, realtime=True, cycles=cycles, sample_memory_frames=50)
    table = Table(title="hil bench", show_header=False)
    table.add_row("forward model (64 x 1024, one thread)", f"{figures['render_frames_per_s']:.0f} frames/s")
    table.add_row("forward model, batched", f"{figures['render_batch_frames_per_s']:.0f} frames/s")
    table.add_row("the bench's world, every effect on (sim_rig_bench.yaml, one thread)",
                  f"{figures['render_bench_world_frames_per_s']:.0f} frames/s")
    das = figures["das_detect"]
    table.add_row("delay-and-sum detector", f"{das['median_ms']:.2f} ms/frame median, {das['p95_ms']:.2f} p95")
    for name, row in figures.get("inference", {}).items():
        extra = ""
        if "network_median_ms" in row:
            n = row["torch_threads"]
            extra = f"; the network alone {row['network_median_ms']:.2f} ms on {n} torch thread{'s' * (n != 1)}"
        spread = ""
        if len(row["pass_median_ms"]) > 1:
            spread = f" (passes {min(row['pass_median_ms']):.2f}-{max(row['pass_median_ms']):.2f})"
        table.add_row(f"{name}, Table I frames (media 1440-1640 m/s, header 1540)",
                      f"{row['median_ms']:.2f} ms/frame median over {row['frames']} frames{spread}, "
                      f"{row['p95_ms']:.2f} p95{extra}")
    fast = figures.get("protocol_fast")
    if fast and fast.get("rerun_write_s") is not None:
        table.add_row("writing the .rrd after the fast run",
                      f"{fast['rerun_write_s']:.2f} s, {100 * fast['rerun_write_s'] / fast['wall_s']:.1f} % of the run")
    if "rerun" in figures:
        r = figures["rerun"]
        table.add_row("the .rrd, timed apart", f"{r['rrd_write_s']} s + {r['rerun_import_s']} s import for a "
                      f"{r['run_wall_s_without_rrd']} s run: {100 * r['fraction_of_run']:.1f} %")
    runs = (("protocol_fast", "whole protocol, fast sim"), ("protocol_realtime", "whole protocol, --realtime"),
            ("soak_realtime", "soak, --realtime"))
    for key, label in runs:
        if key in figures:
            f = figures[key]
            table.add_row(label, f"{f['wall_s']} s wall for {f['experiment_s']} s of experiment "
                          f"({f['wall_over_experiment']}x), {f['frames']} frames at {f['frame_rate_hz']} Hz, "
                          f"{f['dropped_frames']} dropped, {f['outcome']}"
                          + (f"; latency median {f['latency_ms_median']} ms, p99 {f['latency_ms_p99']} ms"
                             if "latency_ms_p99" in f else "")
                          + (f"; memory {f['rss_mb_early']} -> {f['rss_mb_last_tenth']} MB "
                             f"({f['rss_growth_percent']:+.1f} %)" if "rss_growth_percent" in f else ""))
    console.print(table)
    return figures


def bench_rerun(protocol_path: Path, repeats: int = 2) -> dict[str, Any]:
    """What writing OUT/recording.rrd costs against the fast-mode run that precedes it.

    One fast simulated run (which writes its .rrd after the MCAP is closed, as every run does),
    then the conversion timed again `repeats` times on the same recording; the fraction is the
    median conversion time plus the import of rerun over the run's wall time without either
    (the target: under 0.2).
    """
    from hil.rerun_log import RUN_MAX_BEAMFORMED, write_rrd

    protocol = load_protocol(protocol_path)
    with tempfile.TemporaryDirectory() as tmp:
        req = RunRequest(protocol_path, protocol, DEFAULT_RIG, load_rig(DEFAULT_RIG), None, Path(tmp) / "run", 0,
                         False)
        result = execute_run(prepare_run(req))
        mcap = result.out_dir / "recording.mcap"
        in_run = float(result.report.get("rerun_write_s") or 0.0)
        times = [in_run]
        for k in range(repeats):
            t0 = time.perf_counter()
            write_rrd(mcap, Path(tmp) / f"again{k}.rrd", max_beamformed=RUN_MAX_BEAMFORMED)
            times.append(time.perf_counter() - t0)
        rrd_mb = (result.out_dir / "recording.rrd").stat().st_size / 1e6 if in_run else 0.0
        mcap_mb = mcap.stat().st_size / 1e6
    import subprocess
    import sys

    # importing rerun happens once per run, in the run's process: timed in a fresh one
    probe = ("import time; import hil.session; t = time.perf_counter(); import hil.rerun_log; "
             "print(time.perf_counter() - t)")
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=False)
    import_s = float(done.stdout.strip() or 0.0) if done.returncode == 0 else 0.0
    run_s = result.wall_s - in_run
    write_s = statistics.median(times)
    return {
        "frames": result.stats.frames, "run_wall_s_without_rrd": round(run_s, 2),
        "rrd_write_s": round(write_s, 3), "rrd_write_s_all": [round(t, 3) for t in times],
        "rerun_import_s": round(import_s, 3),
        "fraction_of_run": round((write_s + import_s) / max(run_s - import_s, 1e-9), 3),
        "rrd_mb": round(rrd_mb, 1), "mcap_mb": round(mcap_mb, 1),
    }
