"""`hil evaluate`: detectors scored on a held-out simulated test set (Table I ranges by default).

Per detector:
- source recall: a source is found when a `source` detection lies within `match_mm` (2 mm) of it;
- artifact chosen as tip: frames whose selected tip lies within `match_mm` of an artifact's label
  and not within `match_mm` of the source, over the frames that hold an artifact (and over all);
- localisation error of the nearest `source` detection within `error_mm` (5 mm) of the source,
  per axis (signed error's mean, |error|'s median and p95), split by where the apex lies (inside
  the aperture, |lateral| <= n * pitch / 2, or outside it) and by channel SNR (below / above
  -1.5 dB, the middle of Table I's -5..2 dB);
- the same for the selected tip, and the detector's ms per frame (median);
- source recall by the frame's reflection artifact: none, or the brightest one's amplitude over the
  source's (`REFLECTION_BINS`). Why: a reflection whose arrival curve runs close behind its
  source's blends into it, and that, not the source alone, is where a detector misses; the split
  says how much of a recall figure is owed to how often a test set draws such reflections.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.table import Table

from hil.config import ConfigError, SelectionSpec
from hil.tracking.detection import Detector
from hil.tracking.learned.dataset import CLASS_ARTIFACT, CLASS_SOURCE, Shard, iter_shards, load_manifest, render_shard
from hil.tracking.registry import make_detector
from hil.tracking.selection import select_tip
from sim_backends.acoustics import ProbeGeometry

__all__ = ["REFLECTION_BINS", "evaluate", "evaluate_rig", "print_rig_table", "print_table", "reflection_bin",
           "score_detector"]

SNR_SPLIT_DB = -1.5
# (name, upper bound of the brightest artifact's amplitude over the source's); "none": no artifact.
# Table I's artifacts are 0.01-0.5 (95 %) or 0.77-1.05 (5 %) against sources of 0.7-1.1.
REFLECTION_BINS = (("below_0.3", 0.3), ("0.3_to_0.7", 0.7), ("above_0.7", math.inf))


def reflection_bin(source_amplitude: float, artifact_amplitudes: list[float]) -> str:
    """The `REFLECTION_BINS` name of a source's frame; "unknown" where an amplitude is not recorded."""
    if not artifact_amplitudes:
        return "none"
    relative = max(artifact_amplitudes) / source_amplitude if source_amplitude > 0 else math.nan
    if not math.isfinite(relative):
        return "unknown"
    return next(name for name, upper in REFLECTION_BINS if relative < upper)


def _stats(err_mm: list[float]) -> dict[str, float]:
    if not err_mm:
        return {"n": 0, "mean": math.nan, "median_abs": math.nan, "p95_abs": math.nan}
    a = np.asarray(err_mm)
    return {"n": int(a.size), "mean": round(float(a.mean()), 4), "median_abs": round(float(np.median(np.abs(a))), 4),
            "p95_abs": round(float(np.percentile(np.abs(a), 95)), 4)}


def _speed_stats(err_m_s: list[float]) -> dict[str, float]:
    if not err_m_s:
        return {"n": 0, "mean": math.nan, "median_abs": math.nan, "p95_abs": math.nan}
    a = np.asarray(err_m_s)
    return {"n": int(a.size), "mean": round(float(a.mean()), 2), "median_abs": round(float(np.median(np.abs(a))), 2),
            "p95_abs": round(float(np.percentile(np.abs(a), 95)), 2)}


def _detectors(names: list[str], precision: str, tip_lit_length_m: float = 0.0) -> list[Detector]:
    """The named detectors, built before any frame is rendered: a bad name costs nothing."""
    detectors = []
    for name in names:
        try:
            detectors.append(make_detector(name, precision=precision, tip_lit_length_m=tip_lit_length_m))
        except ConfigError as exc:
            raise ValueError(f"--detectors: {exc}") from None
    return detectors


def _test_shards(data: Path | None, n_frames: int, seed: int, assumed_sound_speed_m_s: float) -> list[Shard]:
    if data is not None:
        load_manifest(data)
        return list(iter_shards(data))
    return [render_shard(ProbeGeometry(), "amplitude_aware", seed, 0, n_frames,
                         assumed_sound_speed_m_s=assumed_sound_speed_m_s)]


def evaluate(names: list[str], data: Path | None = None, n_frames: int = 1000, seed: int = 12345,
             match_mm: float = 2.0, error_mm: float = 5.0, console: Console | None = None,
             precision: str = "auto", assumed_sound_speed_m_s: float = 1540.0) -> dict[str, Any]:
    if not names:
        raise ValueError("--detectors: no detector named")
    detectors = _detectors(names, precision)
    shards = _test_shards(data, n_frames, seed, assumed_sound_speed_m_s)
    figures: dict[str, Any] = {"test_set": str(data) if data else (f"rendered amplitude_aware, seed {seed}, header "
                                                                  f"{assumed_sound_speed_m_s:.0f} m/s"),
                               "frames": sum(s.n_frames for s in shards), "match_mm": match_mm,
                               "error_mm": error_mm, "detectors": {}}
    for name, det in zip(names, detectors, strict=True):
        figures["detectors"][name] = score_detector(det, shards, match_mm, error_mm)
        if console is not None:
            console.print(f"evaluated {name} in {figures['detectors'][name]['wall_s']} s")
    return figures


def score_detector(det: Detector, shards: list[Shard], match_mm: float = 2.0, error_mm: float = 5.0
                   ) -> dict[str, Any]:
    """One detector's figures on labelled shards (the module's docstring lists them)."""
    n_frames = sum(s.n_frames for s in shards)
    spec = SelectionSpec()
    t_start = time.perf_counter()
    found_in = found_out = n_in = n_out = 0
    by_reflection: dict[str, list[int]] = {}   # bin -> [sources, found]
    art_frames = art_chosen = tips = 0
    errs: dict[str, dict[str, list[float]]] = {}
    tip_errs: dict[str, dict[str, list[float]]] = {}
    times: list[float] = []
    speed_errs: dict[str, list[float]] = {}    # per detected source: measured - medium, m/s
    for shard in shards:
        half_aperture = shard.channel_data.shape[2] * shard.element_pitch_m / 2
        for f in range(shard.n_frames):
            frame = shard.frame(f)
            t = time.perf_counter()
            dets = det.detect(frame)
            times.append(time.perf_counter() - t)
            tip = select_tip(dets, spec)
            rows = shard.labels_of(f)
            src = [r for r in rows if shard.label_class[r] == CLASS_SOURCE]
            arts = [r for r in rows if shard.label_class[r] == CLASS_ARTIFACT]
            snr_key = "snr_low" if shard.snr_db[f] < SNR_SPLIT_DB else "snr_high"
            for r in src:
                sx, sz = 1e3 * float(shard.label_lateral_m[r]), 1e3 * float(shard.label_axial_m[r])
                inside = bool(abs(shard.label_lateral_m[r]) <= half_aperture)
                where = "inside" if inside else "outside"
                n_in, n_out = n_in + inside, n_out + (not inside)
                tally = by_reflection.setdefault(
                    reflection_bin(float(shard.label_amplitude[r]),
                                   [float(shard.label_amplitude[a]) for a in arts]), [0, 0])
                tally[0] += 1
                cands = [(math.hypot(1e3 * d.lateral_m - sx, 1e3 * d.axial_m - sz), d) for d in dets
                         if d.label == "source"]
                if cands:
                    dist, best = min(cands, key=lambda c: c[0])
                    if dist <= match_mm:
                        found_in, found_out = found_in + inside, found_out + (not inside)
                        tally[1] += 1
                        if math.isfinite(best.sound_speed_m_s):
                            speed_errs.setdefault(where, []).append(
                                best.sound_speed_m_s - float(shard.sound_speed_m_s[f]))
                    if dist <= error_mm:
                        for key in (where, snr_key, f"{where}_{snr_key}"):
                            e = errs.setdefault(key, {"lateral": [], "axial": []})
                            e["lateral"].append(1e3 * best.lateral_m - sx)
                            e["axial"].append(1e3 * best.axial_m - sz)
                if tip is not None:
                    tips += 1
                    if math.hypot(1e3 * tip.lateral_m - sx, 1e3 * tip.axial_m - sz) <= error_mm:
                        for key in (where, snr_key):
                            e = tip_errs.setdefault(key, {"lateral": [], "axial": []})
                            e["lateral"].append(1e3 * tip.lateral_m - sx)
                            e["axial"].append(1e3 * tip.axial_m - sz)
            if arts:
                art_frames += 1
            if tip is not None and arts:
                near_src = any(math.hypot(tip.lateral_m - shard.label_lateral_m[r], tip.axial_m
                                          - shard.label_axial_m[r]) * 1e3 <= match_mm for r in src)
                near_art = any(math.hypot(tip.lateral_m - shard.label_lateral_m[r], tip.axial_m
                                          - shard.label_axial_m[r]) * 1e3 <= match_mm for r in arts)
                if near_art and not near_src:
                    art_chosen += 1
    n_total = n_in + n_out
    return {
        "source_recall": round((found_in + found_out) / max(1, n_total), 4),
        "source_recall_inside": round(found_in / max(1, n_in), 4),
        "source_recall_outside": round(found_out / max(1, n_out), 4),
        "sources_inside": n_in,
        "sources_outside": n_out,
        "source_recall_by_reflection": {k: {"sources": by_reflection[k][0],
                                            "recall": round(by_reflection[k][1] / by_reflection[k][0], 4)}
                                        for k in ("none", *(b for b, _ in REFLECTION_BINS), "unknown")
                                        if k in by_reflection},
        "tip_found_rate": round(tips / max(1, n_total), 4),
        "artifact_chosen_as_tip_rate": round(art_chosen / max(1, art_frames), 4),
        "artifact_chosen_as_tip_rate_all_frames": round(art_chosen / max(1, n_frames), 4),
        "frames_with_artifact": art_frames,
        "localisation_mm": {k: {axis: _stats(v[axis]) for axis in ("lateral", "axial")}
                            for k, v in sorted(errs.items())},
        "tip_error_mm": {k: {axis: _stats(v[axis]) for axis in ("lateral", "axial")}
                         for k, v in sorted(tip_errs.items())},
        "speed_error_m_s": {k: _speed_stats(v) for k, v in sorted(speed_errs.items())}
                           | {"all": _speed_stats([e for v in speed_errs.values() for e in v])},
        "detect_ms_median": round(1e3 * float(np.median(times)), 3),
        "wall_s": round(time.perf_counter() - t_start, 1),
        "checksum": getattr(det, "checksum", ""),
        "precision": getattr(det, "precision", ""),
    }


def _speed_cell(stats: dict[str, float] | None) -> str:
    if not stats or not stats["n"]:
        return ""
    return f"{stats['median_abs']:.1f} / {stats['p95_abs']:.1f}"


def print_table(figures: dict[str, Any], console: Console) -> None:
    table = Table(title=f"hil evaluate: {figures['frames']} frames ({figures['test_set']})")
    for col in ("detector", "recall", "in / out", "artifact as tip", "split", "lateral mean / med / p95 mm",
                "axial mean / med / p95 mm", "n", "|speed error| med / p95 m/s", "ms/frame"):
        table.add_column(col)
    for name, d in figures["detectors"].items():
        first = True
        for split in ("inside", "outside", "snr_low", "snr_high"):
            loc = d["localisation_mm"].get(split)
            if loc is None:
                continue
            lat, ax = loc["lateral"], loc["axial"]
            table.add_row(
                name if first else "", f"{100 * d['source_recall']:.2f} %" if first else "",
                f"{100 * d['source_recall_inside']:.1f} / {100 * d['source_recall_outside']:.1f} %" if first else "",
                f"{100 * d['artifact_chosen_as_tip_rate']:.2f} %" if first else "", split,
                f"{lat['mean']:+.3f} / {lat['median_abs']:.3f} / {lat['p95_abs']:.3f}",
                f"{ax['mean']:+.3f} / {ax['median_abs']:.3f} / {ax['p95_abs']:.3f}", str(lat["n"]),
                _speed_cell(d["speed_error_m_s"].get(split)),
                f"{d['detect_ms_median']:.2f}" if first else "")
            first = False
    console.print(table)
    for name, d in figures["detectors"].items():
        split = d.get("source_recall_by_reflection", {})
        cells = [f"{k.replace('_', ' ')}: {100 * v['recall']:.1f} % of {v['sources']}" for k, v in split.items()]
        if cells:
            console.print(f"{name}: recall by the frame's reflection artifact (none, or its amplitude over the "
                          f"source's): " + "; ".join(cells))


def evaluate_rig(names: list[str], rig: Any, n_frames: int = 500, seed: int = 12345, match_mm: float = 2.0,
                 min_score: float = 0.7, precision: str = "auto", console: Console | None = None) -> dict[str, Any]:
    """Detectors on frames of a simulated rig's own world (`hil evaluate --rig`), one frame at a time.

    The tool tip at random places in the true probe's image plane (lateral +-20 mm, 25-60 mm
    deep, `rig_world.draw_tip`) that lie inside the rig's workspace box; each frame is what the
    simulated Vantage would send for a pulse with the tip there (every effect of the rig's `sim`
    section, the frame header's assumed speed). Per detector: the selected tip's rate, how often
    its score passes the validity threshold, how often it lies within `match_mm` of the holder or
    of a mirror image rather than the tip, and its error against the geometric tip (the truth a
    run is scored against).
    """
    from drivers.geometry import rotation_from_euler_xyz_deg, rotation_vector_from_rotation
    from hil.tracking.learned.rig_world import draw_tip, make_world

    if rig.sim is None:
        raise ValueError("--rig: not a simulated rig (no sim section)")
    detectors = _detectors(names, precision, 1e-3 * rig.tip_lit_length_mm)
    rotvec = rotation_vector_from_rotation(rotation_from_euler_xyz_deg(rig.tool_rotation_deg))
    world = make_world(rig.sim, rotvec, seed)
    rng = np.random.default_rng([seed, 11])
    tips = [draw_tip(world, rig, rng) for _ in range(n_frames)]
    frames = [world.frame_at(tip, k + 1, (k + 1) * 100_000_000) for k, tip in enumerate(tips)]
    scenes = [world.scene_at(tip, k + 1)[0] for k, tip in enumerate(tips)]
    spec = SelectionSpec()
    figures: dict[str, Any] = {"rig": rig.name, "frames": n_frames, "seed": seed, "match_mm": match_mm,
                               "detectors": {}}
    for name, det in zip(names, detectors, strict=True):
        found = valid = on_holder = on_image = 0
        lat: list[float] = []
        ax: list[float] = []
        times: list[float] = []
        for tip, frame, absorbers in zip(tips, frames, scenes, strict=True):
            t = time.perf_counter()
            sel = select_tip(det.detect(frame), spec)
            times.append(time.perf_counter() - t)
            if sel is None:
                continue
            found += 1
            valid += sel.score > min_score
            near = {kind: any(math.hypot(sel.lateral_m - a.lateral_m, sel.axial_m - a.axial_m) * 1e3 <= match_mm
                              for a in absorbers if getattr(a, "kind", "") == kind) for kind in ("holder", "image")}
            on_tip = math.hypot(sel.lateral_m - tip[0], sel.axial_m - tip[2]) * 1e3 <= 2 * match_mm
            on_holder += near["holder"] and not on_tip
            on_image += near["image"] and not on_tip
            lat.append(1e3 * (sel.lateral_m - tip[0]))
            ax.append(1e3 * (sel.axial_m - tip[2]))
        figures["detectors"][name] = {
            "tip_found_rate": round(found / n_frames, 4), "valid_rate": round(valid / n_frames, 4),
            "holder_chosen_rate": round(on_holder / n_frames, 4), "image_chosen_rate": round(on_image / n_frames, 4),
            "error_mm": {"lateral": _stats(lat), "axial": _stats(ax)},
            "detect_ms_median": round(1e3 * float(np.median(times)), 3),
        }
        if console is not None:
            console.print(f"evaluated {name} on {rig.name}")
    return figures


def print_rig_table(figures: dict[str, Any], console: Console) -> None:
    table = Table(title=f"hil evaluate --rig: {figures['frames']} frames of {figures['rig']}'s world "
                  f"(seed {figures['seed']}; errors against the geometric tip)")
    for col in ("detector", "tip found", "score > 0.7", "holder as tip", "image as tip",
                "lateral mean / med / p95 mm", "axial mean / med / p95 mm", "ms/frame"):
        table.add_column(col)
    for name, d in figures["detectors"].items():
        lat, ax = d["error_mm"]["lateral"], d["error_mm"]["axial"]
        table.add_row(name, f"{100 * d['tip_found_rate']:.1f} %", f"{100 * d['valid_rate']:.1f} %",
                      f"{100 * d['holder_chosen_rate']:.1f} %", f"{100 * d['image_chosen_rate']:.1f} %",
                      f"{lat['mean']:+.3f} / {lat['median_abs']:.3f} / {lat['p95_abs']:.3f}",
                      f"{ax['mean']:+.3f} / {ax['median_abs']:.3f} / {ax['p95_abs']:.3f}",
                      f"{d['detect_ms_median']:.2f}")
    console.print(table)
