"""`hil report`: the study's table and figures from one or more recordings, and nothing else.

Each run is read back from its MCAP and scored by `hil.scoring` (the same figures as its
report.json). The figures are drawn by matplotlib on its Agg canvas (files only, no display, no
global pyplot state, so a report can be drawn from any thread): per run, tracked vs robot
displacement per axis over time; the per-frame error over time and its histogram per axis; the
score and validity over time. Several runs get a side-by-side table in the study's form (MAE ± SD
per axis, rejection rate, frames, frame rate), with and without the validity rule.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from hil.recording.reader import Recording
from hil.scoring import read_run, score_run

Float = npt.NDArray[np.float64]

TRACKED = "#1e9646"
ROBOT = "#285adc"
LATERAL = "#dc6428"
AXIAL = "#823cc8"
GREY = "#969696"
WIDTH_IN = 11.0          # 1100 px at DPI
PANEL_HEIGHT_IN = 3.0
DPI = 100
HISTOGRAM_PERCENTILE = 99.0   # the histogram spans this percentile of |error|; the rest is counted, not drawn


def resolve_recording(arg: Path) -> Path:
    """RUN as a run folder or an .mcap file -> the .mcap; ValueError with a message otherwise."""
    p = Path(arg)
    if p.is_dir():
        mcap = p / "recording.mcap"
        if not mcap.is_file():
            raise ValueError(f"{p}: no recording.mcap in this folder")
        return mcap
    if p.suffix == ".mcap" and p.is_file():
        return p
    if not p.exists():
        raise ValueError(f"{p}: no such run folder or file")
    raise ValueError(f"{p}: expected a run folder or an .mcap recording")


# ---------------------------------------------------------------------------------------------
# The figures of one run
# ---------------------------------------------------------------------------------------------


@dataclass
class RunSeries:
    """Per-frame series of one run, in mm and seconds from the first frame."""

    t_s: Float
    valid: npt.NDArray[np.bool_]
    detected: npt.NDArray[np.bool_]
    tracked_mm: Float          # (n, 2) lateral, axial in probe
    robot_mm: Float            # (n, 2) robot tip in probe at each frame
    score: Float
    error_mm: Float            # (n, 2) displacement error on valid frames, NaN elsewhere


def run_series(run: Recording) -> RunSeries:
    tips = run.tips
    n = len(tips)
    t_s = (tips.t_ns - tips.t_ns[0]) / 1e9 if n else np.zeros(0)
    tracked = tips.lateral_axial_m * 1e3
    robot = run.robot_tip_in_probe_m(tips.t_ns)[:, [0, 2]] * 1e3
    err = np.full((n, 2), np.nan)
    v = tips.valid
    if v.sum() >= 2 and np.isfinite(robot[v]).all():
        err[v] = (tracked[v] - tracked[v].mean(0)) - (robot[v] - robot[v].mean(0))
    return RunSeries(t_s, v, tips.detected, tracked, robot, tips.score, err)


def _figure(rows: int) -> Figure:
    fig = Figure(figsize=(WIDTH_IN, PANEL_HEIGHT_IN * rows), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _style(ax: Any, title: str, xlabel: str, ylabel: str, legend_loc: str = "upper right") -> None:
    ax.set_title(title, loc="left", fontsize=11)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, color="#e8e8e8", linewidth=0.8)
    ax.set_axisbelow(True)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc=legend_loc, fontsize=9, framealpha=0.9)


def displacement_figure(s: RunSeries) -> Figure:
    """Tracked (valid frames) and robot displacement, each minus its mean over the valid frames."""
    fig = _figure(2)
    axes = fig.subplots(2, 1, sharex=True)
    v = s.valid
    for i, (ax, axis) in enumerate(zip(axes, ("lateral", "axial"), strict=True)):
        if v.any():
            ax.plot(s.t_s[v], s.tracked_mm[v, i] - s.tracked_mm[v, i].mean(), linestyle="none", marker="o",
                    markersize=3.0, color=TRACKED, alpha=0.8, label="tracked")
            ax.plot(s.t_s, s.robot_mm[:, i] - np.nanmean(s.robot_mm[v, i]), color=ROBOT, linewidth=1.0,
                    label="robot")        # on top: the tracked points would hide it
        _style(ax, f"{axis} displacement: tracked (valid frames) vs robot", "time (s)", f"{axis} (mm)")
    return fig


def error_figure(s: RunSeries) -> Figure:
    """The error over time (both axes), and its histogram per axis with MAE ± SD."""
    fig = _figure(2)
    grid = fig.add_gridspec(2, 2)
    over_time = fig.add_subplot(grid[0, :])
    for i, (axis, color) in enumerate((("lateral", LATERAL), ("axial", AXIAL))):
        over_time.plot(s.t_s, s.error_mm[:, i], linestyle="none", marker="o", markersize=2.0, color=color,
                       label=axis)
    _style(over_time, "error over time (tracked - robot displacement, valid frames)", "time (s)", "error (mm)")
    finite = s.error_mm[np.isfinite(s.error_mm).all(axis=1)]
    for i, (axis, color) in enumerate((("lateral", LATERAL), ("axial", AXIAL))):
        ax = fig.add_subplot(grid[1, i])
        e = finite[:, i]
        if len(e):
            lim = float(np.percentile(np.abs(e), HISTOGRAM_PERCENTILE)) or 1e-3
            inside = np.abs(e) <= lim
            label = f"MAE {np.abs(e).mean():.3f} ± {np.abs(e).std():.3f} mm, {len(e)} frames"
            outside = int((~inside).sum())
            if outside:
                label += f"\n{outside} beyond ±{lim:.3f} mm not drawn"
            ax.hist(e[inside], bins=np.linspace(-lim, lim, 41).tolist(), color=color, label=label)
        _style(ax, f"{axis} error histogram (valid frames)", f"{axis} error (mm)", "frames", legend_loc="best")
    return fig


def score_validity_figure(s: RunSeries) -> Figure:
    """The chosen detection's score (detected frames) and the validity flag, per frame."""
    fig = _figure(1)
    ax = fig.subplots()
    ax.fill_between(s.t_s, 0.0, s.valid.astype(float), step="post", color=GREY, alpha=0.3, linewidth=0,
                    label="valid")
    ax.plot(s.t_s, np.where(s.detected, s.score, np.nan), color=TRACKED, linewidth=1.2, label="score")
    ax.set_ylim(-0.05, 1.1)
    _style(ax, "score and validity", "time (s)", "score, valid (0..1)")
    return fig


def save_figure(fig: Figure, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, facecolor="white")
    return path


def run_figures(run: Recording, out_dir: Path, prefix: str = "") -> dict[str, Path]:
    s = run_series(run)
    out_dir.mkdir(parents=True, exist_ok=True)
    return {
        "displacement": save_figure(displacement_figure(s), out_dir / f"{prefix}displacement.png"),
        "error": save_figure(error_figure(s), out_dir / f"{prefix}error.png"),
        "score_validity": save_figure(score_validity_figure(s), out_dir / f"{prefix}score_validity.png"),
    }


# ---------------------------------------------------------------------------------------------
# report.md
# ---------------------------------------------------------------------------------------------


def _pm(fig: dict[str, Any], axis: str) -> str:
    if f"mae_{axis}_mm" not in fig:
        return "–"
    return f"{fig[f'mae_{axis}_mm']:.3f} ± {fig[f'sd_{axis}_mm']:.3f}"


def study_table(names: Sequence[str], scores: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown rows: one per run and rule, in the study's form."""
    lines = ["| run | detector | validity rule | frames | frame rate (Hz) | lateral MAE ± SD (mm) | "
             "axial MAE ± SD (mm) | rejection rate (%) |",
             "|---|---|---|---:|---:|---:|---:|---:|"]
    for name, sc in zip(names, scores, strict=True):
        for label, fig in (("with", sc), ("without", sc["without_validity"])):
            lines.append(f"| {name} | {fig['detector']} | {label} | {fig['n_frames']} | {fig['frame_rate_hz']:.2f} | "
                         f"{_pm(fig, 'lateral')} | {_pm(fig, 'axial')} | {100 * fig['rejection_rate']:.2f} |")
    return lines


def _run_names(paths: Sequence[Path]) -> list[str]:
    names = [p.parent.name or p.stem for p in paths]
    if len(set(names)) < len(names):
        names = [f"{n}-{k + 1}" for k, n in enumerate(names)]
    return names


def write_report_md(recordings: Sequence[Path], out_dir: Path,
                    progress: Callable[[str], None] | None = None) -> Path:
    """report.md and PNG figures in `out_dir`, from the recordings alone."""
    out_dir.mkdir(parents=True, exist_ok=True)
    names = _run_names(recordings)
    scores, sections = [], []
    for name, path in zip(names, recordings, strict=True):
        if progress is not None:
            progress(f"reading {path}")
        run = read_run(path)
        sc = score_run(run)
        sc["without_validity"] = score_run(run, use_validity=False)
        scores.append(sc)
        if progress is not None:
            progress(f"plotting {name}")
        prefix = f"{name}_" if len(recordings) > 1 else ""
        figs = run_figures(run, out_dir, prefix)
        sec = [f"## {name}", "", f"Recording: `{path}`", ""]
        if "truth_mae_lateral_mm" in sc:
            sec += [f"Against the simulated truth: lateral MAE {sc['truth_mae_lateral_mm']:.3f} mm, "
                    f"axial MAE {sc['truth_mae_axial_mm']:.3f} mm (no mean removed).", ""]
        sec += [f"![{k}]({p.name})" for k, p in figs.items()]
        sections += [*sec, ""]
    lines = ["# Tracking report", "",
             "Scored from the recordings alone (`hil.scoring`): for each valid frame, the robot's tool tip at "
             "the nearest /tf sample in the probe frame is the reference; displacements are each series minus its "
             "mean over the valid frames. *Without* the validity rule scores every frame with a detection.", "",
             *study_table(names, scores), "", *sections]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
