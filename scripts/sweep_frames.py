"""How often a detector loses the tip on frames of the lateral sweep's world, counted over many frames.

A sweep run holds about 600 frames and loses the tip in 0-3 of them, so its rejection rate swings
by a percent from seed to seed; this renders many independent frames of the same world (the rig's
`sim` section: tip, reflection artifacts, clutter, SNR, via `sim_backends.world.scene_around_tip`)
at tip positions spread evenly along the protocol's sweep (planned in the rig's nominal probe
frame, seen in the true one, as in a run: on the default rig the ends are at -20.0 and +18.0 mm,
elevation -0.4 to +0.1 mm; the nominal frame alone would miss the far end's hardest frames),
runs the detector and the protocol's
selection on each, and counts the frames where the validity rule would lose the tip: no source,
the selected tip more than `--miss-mm` from the truth, or its score under the rule's `min_score`.
Each such frame costs a run up to `window_frames` valid frames.

    .venv/bin/python scripts/sweep_frames.py --frames 12000 --seed 102 --detector amplitude_aware
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from drivers.interfaces import ChannelFrame
from hil.config import load_protocol, load_rig
from hil.tracking.registry import make_detector
from hil.tracking.selection import select_tip
from sim_backends.acoustics import ProbeGeometry, ReflectionArtifact, Scene, render_frames
from sim_backends.world import scene_around_tip

ROOT = Path(__file__).resolve().parents[1]
BRIGHT = 0.77        # Table I's bright artifacts: 0.77-1.05


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rig", type=Path, default=ROOT / "protocols" / "sim_rig.yaml")
    p.add_argument("--protocol", type=Path, default=ROOT / "protocols" / "lateral_sweep.yaml")
    p.add_argument("--detector", default=None, help="default: the protocol's tracking.detector")
    p.add_argument("--frames", type=int, default=6000)
    p.add_argument("--seed", type=int, default=102)
    p.add_argument("--miss-mm", type=float, default=3.0)
    p.add_argument("--chunk", type=int, default=500, help="frames rendered at once")
    p.add_argument("--verbose", action="store_true", help="list every lost frame")
    a = p.parse_args()

    rig, protocol = load_rig(a.rig), load_protocol(a.protocol)
    if rig.sim is None:
        raise SystemExit(f"{a.rig}: not a simulated rig (no sim section)")
    name = a.detector or protocol.tracking.detector
    detector = make_detector(name, a.protocol.parent, protocol.tracking.precision,
                             tip_lit_length_m=1e-3 * rig.tip_lit_length_mm)
    selection, min_score = protocol.tracking.selection, protocol.tracking.validity.min_score
    geometry = ProbeGeometry()
    c = rig.sim.sound_speed_m_s                 # the medium's, for rendering
    c_header = rig.sim.assumed_sound_speed_m_s  # what the frames say, as the simulated Vantage stamps them
    centre = np.asarray(protocol.sweep.centre_mm, dtype=np.float64) / 1000.0
    half_m = protocol.sweep.length_mm / 2000.0
    positions = np.random.default_rng([a.seed, 0]).uniform(-half_m, half_m, a.frames)
    # the sweep is planned in the nominal probe frame; the world sees the tip in the true one
    true_probe_in_base = rig.sim.probe_pose_in_base.transform()
    nominal_to_true = true_probe_in_base.inverse().compose(rig.nominal_probe_pose_in_base.transform())
    lost: list[tuple[int, str, float, float, float | None]] = []
    bright_frames = 0
    for start in range(0, a.frames, a.chunk):
        scenes, truths, brights = [], [], []
        for i in range(start, min(start + a.chunk, a.frames)):
            x, y, z = nominal_to_true.apply(centre + np.array([positions[i], 0.0, 0.0]))
            truth = (float(x), float(y), float(z))
            absorbers, snr_db = scene_around_tip(rig.sim, truth, np.random.default_rng([a.seed, i, 1]))
            scenes.append(Scene(tuple(absorbers), c, snr_db))
            truths.append(truth)
            art = [x.amplitude for x in absorbers if isinstance(x, ReflectionArtifact)]
            brights.append(max(art) if art and max(art) >= BRIGHT else None)
        data = render_frames(geometry, scenes, np.random.default_rng([a.seed, start, 2]))
        for k, (truth, bright) in enumerate(zip(truths, brights, strict=True)):
            i = start + k
            bright_frames += bright is not None
            frame = ChannelFrame(data[k], geometry.fs_hz, c_header, geometry.pitch_m, 0.0, i, i, 0)
            tip = select_tip(detector.detect(frame), selection)
            if tip is None:
                lost.append((i, "no source", truth[0], math.nan, bright))
                continue
            miss_mm = 1e3 * math.hypot(tip.lateral_m - truth[0], tip.axial_m - truth[2])
            if miss_mm > a.miss_mm:
                lost.append((i, f"{miss_mm:.1f} mm off", truth[0], tip.score, bright))
            elif tip.score < min_score:
                lost.append((i, "score", truth[0], tip.score, bright))
    with_bright = sum(1 for row in lost if row[4] is not None)
    print(f"{name}: lost the tip in {len(lost)} of {a.frames} frames ({100 * len(lost) / a.frames:.2f} %); "
          f"{with_bright} of them hold a bright reflection (>= {BRIGHT}), which {bright_frames} frames "
          f"({100 * bright_frames / a.frames:.1f} %) do")
    kinds: dict[str, int] = {}
    for row in lost:
        kind = "off" if row[1].endswith("off") else row[1]
        kinds[kind] = kinds.get(kind, 0) + 1
    print("  " + ", ".join(f"{k}: {v}" for k, v in sorted(kinds.items())))
    if a.verbose:
        for i, why, x, score, bright in lost:
            print(f"  frame {i}: {why}, tip lateral {1e3 * x:+.1f} mm, score {score:.2f}, "
                  f"bright reflection {'-' if bright is None else f'{bright:.2f}'}")


if __name__ == "__main__":
    main()
