"""`hil report`: the study's table and figures from one or more recordings, and nothing else.

Each run is read back from its MCAP and scored by `hil.scoring` (the same figures as its
report.json); the plots are drawn with Pillow alone (no plotting library): per run, tracked vs
robot displacement per axis over time, the per-frame error over time and its histogram, score,
amplitude and validity over time. Several runs get a side-by-side table in the study's form
(MAE ± SD per axis, rejection rate, frames, frame rate), with and without the validity rule.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw, ImageFont

from hil.scoring import RecordedRun, read_run, robot_tip_in_probe_m, score_run

Float = npt.NDArray[np.float64]
Color = tuple[int, int, int]

TRACKED: Color = (30, 150, 70)
ROBOT: Color = (40, 90, 220)
LATERAL: Color = (220, 100, 40)
AXIAL: Color = (130, 60, 200)
GREY: Color = (150, 150, 150)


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
# A small plotting kit on Pillow
# ---------------------------------------------------------------------------------------------


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        return ImageFont.load_default()


def _nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / n
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def _fmt(v: float) -> str:
    return f"{v:.0f}" if abs(v) >= 100 or v == int(v) else f"{v:.3g}"


@dataclass
class _Series:
    kind: str                     # line, points, step, bars
    x: Float
    y: Float
    color: Color
    label: str
    width: float = 0.0            # bar width


@dataclass
class Panel:
    title: str
    xlabel: str
    ylabel: str
    series: list[_Series] = field(default_factory=list)
    ylim: tuple[float, float] | None = None

    def line(self, x: npt.ArrayLike, y: npt.ArrayLike, color: Color, label: str) -> Panel:
        self.series.append(_Series("line", np.asarray(x, float), np.asarray(y, float), color, label))
        return self

    def points(self, x: npt.ArrayLike, y: npt.ArrayLike, color: Color, label: str) -> Panel:
        self.series.append(_Series("points", np.asarray(x, float), np.asarray(y, float), color, label))
        return self

    def step(self, x: npt.ArrayLike, y: npt.ArrayLike, color: Color, label: str) -> Panel:
        self.series.append(_Series("step", np.asarray(x, float), np.asarray(y, float), color, label))
        return self

    def bars(self, centres: npt.ArrayLike, heights: npt.ArrayLike, width: float, color: Color, label: str) -> Panel:
        self.series.append(_Series("bars", np.asarray(centres, float), np.asarray(heights, float), color, label,
                                   width))
        return self

    def draw(self, img: Image.Image, box: tuple[int, int, int, int]) -> None:
        d = ImageDraw.Draw(img)
        x0, y0, x1, y1 = box
        small, big = _font(13), _font(15)
        left, right, top, bottom = x0 + 70, x1 - 15, y0 + 30, y1 - 45
        d.text((x0 + 70, y0 + 6), self.title, fill=(0, 0, 0), font=big)
        xs = np.concatenate([s.x[np.isfinite(s.x)] for s in self.series] or [np.zeros(1)])
        ys = np.concatenate([s.y[np.isfinite(s.y)] for s in self.series] or [np.zeros(1)])
        if any(s.kind == "bars" for s in self.series):
            ys = np.concatenate([ys, [0.0]])
            xs = np.concatenate([xs] + [s.x - s.width / 2 for s in self.series if s.kind == "bars"]
                                + [s.x + s.width / 2 for s in self.series if s.kind == "bars"])
        xlo, xhi = (float(xs.min()), float(xs.max())) if xs.size else (0.0, 1.0)
        ylo, yhi = self.ylim or ((float(ys.min()), float(ys.max())) if ys.size else (0.0, 1.0))
        if xhi <= xlo:
            xlo, xhi = xlo - 0.5, xhi + 0.5
        if yhi <= ylo:
            ylo, yhi = ylo - 0.5, yhi + 0.5
        if self.ylim is None:
            pad = 0.05 * (yhi - ylo)
            ylo, yhi = ylo - pad, yhi + pad

        def px(v: Any) -> Any:
            return left + (v - xlo) / (xhi - xlo) * (right - left)

        def py(v: Any) -> Any:
            return bottom - (v - ylo) / (yhi - ylo) * (bottom - top)

        for t in _nice_ticks(ylo, yhi):
            y = float(py(np.float64(t)))
            d.line([(left, y), (right, y)], fill=(232, 232, 232))
            d.text((left - 6, y), _fmt(t), fill=(60, 60, 60), font=small, anchor="rm")
        for t in _nice_ticks(xlo, xhi, 8):
            x = float(px(np.float64(t)))
            d.line([(x, top), (x, bottom)], fill=(240, 240, 240))
            d.text((x, bottom + 4), _fmt(t), fill=(60, 60, 60), font=small, anchor="ma")
        d.rectangle([left, top, right, bottom], outline=(90, 90, 90))
        d.text(((left + right) / 2, bottom + 22), self.xlabel, fill=(0, 0, 0), font=small, anchor="ma")
        d.text((left - 6, top - 4), self.ylabel, fill=(0, 0, 0), font=small, anchor="rb")
        for s in self.series:
            X, Y = px(s.x), py(s.y)
            if s.kind == "line":
                ok = np.isfinite(X) & np.isfinite(Y)
                breaks = np.flatnonzero(~ok)
                for seg in np.split(np.arange(len(X)), breaks):
                    seg = seg[ok[seg]]
                    if len(seg) > 1:
                        d.line(list(zip(X[seg].tolist(), Y[seg].tolist(), strict=True)), fill=s.color, width=2)
            elif s.kind == "step":
                pts: list[tuple[float, float]] = []
                for i in range(len(X)):
                    if i:
                        pts.append((float(X[i]), float(Y[i - 1])))
                    pts.append((float(X[i]), float(Y[i])))
                if len(pts) > 1:
                    d.line(pts, fill=s.color, width=1)
            elif s.kind == "points":
                for x, y in zip(X.tolist(), Y.tolist(), strict=True):
                    if math.isfinite(x) and math.isfinite(y):
                        d.ellipse([x - 2, y - 2, x + 2, y + 2], fill=s.color)
            else:
                half = s.width / 2 / (xhi - xlo) * (right - left)
                base = float(py(np.float64(0.0)))
                for x, y in zip(X.tolist(), Y.tolist(), strict=True):
                    d.rectangle([x - half + 1, min(y, base), x + half - 1, max(y, base)], fill=s.color)
        # legend, top right
        widths = [d.textlength(s.label, font=small) + 30 for s in self.series]
        d.rectangle([right - 4 - sum(widths), top + 3, right - 3, top + 23], fill=(255, 255, 255),
                    outline=(200, 200, 200))
        lx = float(right - 10)
        for s in reversed(self.series):
            w = d.textlength(s.label, font=small)
            d.rectangle([lx - w - 16, top + 8, lx - w - 6, top + 18], fill=s.color)
            d.text((lx - w, top + 13), s.label, fill=(0, 0, 0), font=small, anchor="lm")
            lx -= w + 30


def figure(panels: Sequence[Panel], path: Path, width: int = 1100, panel_height: int = 300,
           columns: int = 1) -> Path:
    rows = math.ceil(len(panels) / columns)
    img = Image.new("RGB", (width, rows * panel_height), (255, 255, 255))
    w = width // columns
    for k, p in enumerate(panels):
        r, c = divmod(k, columns)
        p.draw(img, (c * w, r * panel_height, (c + 1) * w, (r + 1) * panel_height))
    img.save(path)
    return path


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


def run_series(run: RecordedRun) -> RunSeries:
    n = len(run.tip_t_ns)
    t_s = (run.tip_t_ns - run.tip_t_ns[0]) / 1e9 if n else np.zeros(0)
    tracked = run.tip_lateral_axial_m * 1e3
    robot = robot_tip_in_probe_m(run, run.tip_t_ns)[:, [0, 2]] * 1e3 if n and len(run.tf_t_ns) > 1 \
        else np.full((n, 2), np.nan)
    err = np.full((n, 2), np.nan)
    v = run.tip_valid
    if v.sum() >= 2:
        err[v] = (tracked[v] - tracked[v].mean(0)) - (robot[v] - robot[v].mean(0))
    return RunSeries(t_s, v, run.tip_detected, tracked, robot, run.tip_score, err)


def run_figures(run: RecordedRun, out_dir: Path, prefix: str = "") -> dict[str, Path]:
    s = run_series(run)
    out_dir.mkdir(parents=True, exist_ok=True)
    v = s.valid
    figs: dict[str, Path] = {}
    disp = []
    for i, axis in enumerate(("lateral", "axial")):
        p = Panel(f"{axis} displacement: tracked (valid frames) vs robot", "time (s)", "mm")
        if v.any():
            p.line(s.t_s, s.robot_mm[:, i] - np.nanmean(s.robot_mm[v, i]), ROBOT, "robot")
            p.points(s.t_s[v], s.tracked_mm[v, i] - s.tracked_mm[v, i].mean(), TRACKED, "tracked")
        disp.append(p)
    figs["displacement"] = figure(disp, out_dir / f"{prefix}displacement.png")
    err_t = Panel("error over time (tracked - robot displacement)", "time (s)", "mm")
    err_t.points(s.t_s, s.error_mm[:, 0], LATERAL, "lateral").points(s.t_s, s.error_mm[:, 1], AXIAL, "axial")
    hist = Panel("error histogram (valid frames)", "error (mm)", "frames")
    finite = s.error_mm[np.isfinite(s.error_mm).all(axis=1)]
    if len(finite):
        lim = float(np.percentile(np.abs(finite), 98)) or 1.0
        edges = np.linspace(-lim, lim, 41)
        width = float(edges[1] - edges[0])
        for i, (axis, color) in enumerate((("lateral", LATERAL), ("axial", AXIAL))):
            counts, _ = np.histogram(np.clip(finite[:, i], -lim, lim), bins=edges)
            centres = (edges[:-1] + edges[1:]) / 2 + (i - 0.5) * width / 2
            hist.bars(centres, counts, width / 2, color, axis)
    figs["error"] = figure([err_t, hist], out_dir / f"{prefix}error.png")
    sc = Panel("score and validity", "time (s)", "0..1", ylim=(-0.05, 1.1))
    sc.step(s.t_s, v.astype(float), GREY, "valid")
    sc.line(s.t_s, np.where(s.detected, s.score, np.nan), TRACKED, "score")
    figs["score_validity"] = figure([sc], out_dir / f"{prefix}score_validity.png")
    return figs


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
