"""What each frame's tracked detection was in the simulated world: a simulation-only analysis.

A detector that fails on the bench fails for a reason: it took the holder for the tip, or a
reflection, or it found nothing. This module says which, frame by frame, for a recording of a
simulated rig. It reads the simulator's truth, which no detector, calibration or score reads:
`/sim/truth` (the true tip at each pulse) and the world itself, rebuilt from the rig text and
seed the recording carries. For each frame it asks the world's own `scene_at` for the absorbers
that pulse lit (the tip's spheres, the holder, the mirror images in the scene's reflectors, the
random reflections, the clutter), and its own `pickup_trace` for how long the Q-switch pickup
rings, so the attribution cannot drift from what the world renders; a few frames are rendered
again and compared with the recorded channel data first, and a recording whose frames the
rebuilt world does not reproduce is refused.

Each recorded detection is attributed to the absorber whose `label_m` (the point a detector must
report for it) lies nearest in the image plane, when that is within `match_mm`; else to `pickup`
when it lies no deeper than the pickup's ringing reaches (its last non-zero sample, at the speed
the detection was placed with); else to `none`. The selected one (`DetectionArray.chosen`) is the
frame's category; a frame without a selection is `nothing_selected`.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from hil.config import Rig
from hil.recording.reader import Recording, read_metadata, read_recording

__all__ = [
    "CATEGORIES", "MATCH_MM", "FrameAttribution", "attribute_recording", "category_of", "check_rendering",
    "pickup_duration_s", "summarise", "world_of_recording",
]

MATCH_MM = 2.0                # `hil evaluate`'s match radius
CATEGORIES = ("tip", "holder", "wall_image", "random_reflection", "clutter", "pickup", "none", "nothing_selected")
_KIND_CATEGORY = {"source": "tip", "holder": "holder", "image": "wall_image", "clutter": "clutter"}


@dataclass(frozen=True)
class FrameAttribution:
    """One frame: what the selected detection was, and what the candidates held."""

    t_ns: int
    category: str                     # one of CATEGORIES
    score: float                      # the selected detection's (NaN without one)
    axial_offset_mm: float            # selected minus true tip, axial (negative: shallower); NaN without one
    tip_among_candidates: bool        # some recorded detection lies within the match radius of the tip
    tip_candidate_score: float        # the best score of those (NaN without one)
    holder_among_candidates: bool
    shallower_than_tip: bool          # the tip was a candidate, another one was selected, and it lies shallower


def _category(absorber: Any) -> str:
    kind = getattr(absorber, "kind", None)
    return _KIND_CATEGORY.get(kind, "random_reflection") if kind is not None else "random_reflection"


def pickup_duration_s(world: Any) -> float:
    """How long after the laser's instant the world's Q-switch pickup is non-zero (0 without one)."""
    from sim_backends.electronics import pickup_trace

    e, g = world.electronics, world.geometry
    if e.pickup_counts == 0:
        return 0.0
    trace = pickup_trace(g.n_samples, g.fs_hz, e.pickup_counts, e.pickup_ring_s, e.pickup_frequency_hz)
    return float(np.flatnonzero(trace).max() + 1) / float(g.fs_hz)


def category_of(lateral_m: float, axial_m: float, absorbers: Sequence[Any], match_mm: float = MATCH_MM,
                pickup_depth_m: float = 0.0) -> str:
    """The category of the absorber whose label point lies nearest (lateral, axial) within `match_mm`;
    else `pickup` no deeper than `pickup_depth_m`; else `none`."""
    best, best_mm = "none", math.inf
    for a in absorbers:
        x, z = a.label_m
        d_mm = 1e3 * math.hypot(lateral_m - x, axial_m - z)
        if d_mm < best_mm:
            best, best_mm = _category(a), d_mm
    if best_mm <= match_mm:
        return best
    return "pickup" if axial_m <= pickup_depth_m else "none"


def world_of_recording(path: Path, seed: int | None = None) -> Any:
    """The simulated world of the recording's rig and seed (or `seed`), with a robot holding the rig's
    tool rotation: the tool axis is all `scene_at` takes of the robot."""
    from drivers.geometry import rotation_from_euler_xyz_deg, rotation_vector_from_rotation
    from sim_backends.clock import SimClock
    from sim_backends.robot import SimRobot
    from sim_backends.world import SimWorld

    run = read_metadata(path).get("hil.run", {})
    if run.get("mode") != "sim" or not run.get("seed"):
        raise ValueError(f"{path}: not a recording of a simulated rig (hil.run mode {run.get('mode')!r})")
    rig = Rig.model_validate(yaml.safe_load(run["rig"]))
    assert rig.sim is not None
    rotvec = rotation_vector_from_rotation(rotation_from_euler_xyz_deg(rig.tool_rotation_deg))
    return SimWorld(rig.sim, SimRobot(SimClock(), [0.0, 0.0, 0.0], rotvec), int(run["seed"]) if seed is None else seed)


def check_rendering(world: Any, rec: Recording, stamps: Sequence[int], truth: dict[int, tuple[float, float, float]],
                     n_frames: int) -> None:
    """Render the first frames again from the truth; refuse when they differ from the recorded ones."""
    data = rec.channel_data
    assert data is not None
    index = {t: k for k, t in enumerate(data.t_ns)}
    checked = 0
    for t in stamps:
        if t not in index or t not in truth:
            continue
        pulse_id = int(rec.frame_info[t].pulse_id)
        again = world.frame_at(truth[t], pulse_id, t).samples.astype(np.int32)
        recorded = np.frombuffer(data.data[index[t]], dtype="<i2").reshape(data.shape).astype(np.int32)
        worst = int(np.abs(again - recorded).max())
        if worst > 1:
            raise ValueError(f"{rec.path}: frame at {t} ns (pulse {pulse_id}) rendered again differs from the "
                             f"recording by up to {worst} counts: the world is not the recording's")
        checked += 1
        if checked >= n_frames:
            return
    if checked == 0:
        raise ValueError(f"{rec.path}: no frame with channel data and /sim/truth to check the world against")


def _placed_speed(detection: Any, header_m_s: float) -> float:
    """The speed a detection was placed with: its own measurement, else the frame header's."""
    own = float(getattr(detection, "sound_speed_m_s", math.nan))
    return own if math.isfinite(own) else header_m_s


def attribute_recording(path: Path, match_mm: float = MATCH_MM, check_frames: int = 3,
                        world: Any = None) -> list[FrameAttribution]:
    """Every tracked frame's attribution, in stamp order; `world`: the recording's own unless given."""
    path = Path(path)
    rec = read_recording(path, channel_data=check_frames > 0, detections=True)
    if not len(rec.truth_t_ns):
        raise ValueError(f"{path}: no /sim/truth: attribution needs a simulated recording")
    truth = {int(t): (float(p[0]), float(p[1]), float(p[2]))
             for t, p in zip(rec.truth_t_ns, rec.truth_in_probe_m, strict=True)}
    stamps = [int(t) for t in rec.tips.t_ns]
    world = world_of_recording(path) if world is None else world
    if check_frames > 0:
        check_rendering(world, rec, stamps, truth, check_frames)
    pickup_s = pickup_duration_s(world)
    out: list[FrameAttribution] = []
    for t in stamps:
        if t not in truth or t not in rec.frame_info:
            continue
        tip = truth[t]
        absorbers, _ = world.scene_at(tip, int(rec.frame_info[t].pulse_id))
        found = rec.detections.get(t, [])
        header_m_s = float(rec.frame_info[t].sound_speed_m_s)
        cats = [category_of(float(d.lateral_m), float(d.axial_m), absorbers, match_mm,
                            pickup_s * _placed_speed(d, header_m_s)) for d in found]
        k = rec.chosen.get(t, -1)
        tip_axials = [float(d.axial_m) for d, c in zip(found, cats, strict=True) if c == "tip"]
        tip_score = max((float(d.score) for d, c in zip(found, cats, strict=True) if c == "tip"), default=math.nan)
        if 0 <= k < len(found):
            sel = found[k]
            category, score = cats[k], float(sel.score)
            offset_mm = 1e3 * (float(sel.axial_m) - tip[2])
            shallower = category != "tip" and bool(tip_axials) and float(sel.axial_m) < min(tip_axials)
        else:
            category, score, offset_mm, shallower = "nothing_selected", math.nan, math.nan, False
        out.append(FrameAttribution(t, category, score, offset_mm, bool(tip_axials), tip_score, "holder" in cats,
                                    shallower))
    return out


def summarise(frames: Sequence[FrameAttribution], min_score: float, match_mm: float = MATCH_MM) -> dict[str, Any]:
    """Per category the share of frames and how many of them scored above the validity rule's `min_score`;
    how often the tip and the holder were among the candidates; the selected detection's axial offset."""
    n = len(frames)
    counts = Counter(f.category for f in frames)
    confident = Counter(f.category for f in frames if f.score > min_score)
    offsets = np.asarray([f.axial_offset_mm for f in frames if math.isfinite(f.axial_offset_mm)])

    def share(k: int) -> float:
        return round(k / n, 4) if n else 0.0

    return {
        "frames": n, "match_mm": match_mm, "min_score": min_score,
        "selected": {c: share(counts[c]) for c in CATEGORIES},
        "selected_above_min_score": {c: share(confident[c]) for c in CATEGORIES},
        "tip_among_candidates": share(sum(f.tip_among_candidates for f in frames)),
        "tip_candidate_above_min_score": share(sum(f.tip_candidate_score > min_score for f in frames)),
        "holder_among_candidates": share(sum(f.holder_among_candidates for f in frames)),
        "tip_candidate_but_shallower_selected": share(sum(f.shallower_than_tip for f in frames)),
        "axial_offset_mm": ({"median": round(float(np.median(offsets)), 3),
                             "p10": round(float(np.percentile(offsets, 10)), 3),
                             "p90": round(float(np.percentile(offsets, 90)), 3)} if offsets.size else None),
    }
