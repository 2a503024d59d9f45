"""What each stage of the learned detector buys, on frames whose header says 1540 m/s.

Three detectors on the same frames (Table I by default, or a dataset folder such as the k-Wave
frames of `scripts/kwave_frames.py`):
- `network`: the network alone, its peaks decoded with the header's speed, labelled by the larger
  of its two class evidences;
- `+ placement`: the beamformer places each peak's apex (`waveforms.locate_waveforms`), and the
  speed fit places it again at the speed its arrival times give (`sound_speed.with_measured_speed`);
  labels and scores still the network's;
- `+ head`: the shipped detector, the waveform head labelling and scoring the placed waveforms;
- `full window only` and `leading part only`: the shipped detector with its speed fit reading one
  part of each window (`sound_speed.fit_speed` reads both and takes the leading one only where
  they differ by more than `leading_switch_m_s`): what that choice buys and costs.

Per stage: source recall (a `source` detection within 2 mm), the median |error| of the nearest
`source` detection within 5 mm inside and outside the aperture, and ms per frame. Not in CI:

    python scripts/ablation.py --frames 1000 --seed 12345
    python scripts/ablation.py --data KWAVE_OUT/ds
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from drivers.interfaces import ChannelFrame
from hil.tracking.coherent import baseband
from hil.tracking.detection import Detection
from hil.tracking.learned.dataset import CLASS_SOURCE, iter_shards, load_manifest, render_shard
from hil.tracking.learned.detector import LearnedDetector, default_weights
from hil.tracking.learned.waveforms import locate_waveforms, placement_band
from hil.tracking.sound_speed import with_measured_speed
from sim_backends.acoustics import ProbeGeometry


def _network(det: LearnedDetector, frame: ChannelFrame) -> list[Detection]:
    _, peaks = det.network(frame)
    return [Detection("source" if d.evidence[0] >= d.evidence[1] else "artifact", d.lateral_m, d.axial_m,
                      max(d.evidence), 0.0) for d in peaks]


def _placed(det: LearnedDetector, frame: ChannelFrame) -> list[Detection]:
    out, peaks = det.network(frame)
    if not peaks:
        return []
    band = placement_band(frame)
    iq = baseband(frame, band)
    waves = locate_waveforms(frame, peaks, out, det.config, iq)
    found = [Detection("source" if w.evidence[0] >= w.evidence[1] else "artifact", w.apex.lateral_m,
                       w.apex.axial_m, max(w.evidence), 0.0) for w in waves]
    return with_measured_speed(frame, found, iq, band)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help="dataset folder (default: render Table I frames)")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--precision", default="float32")
    args = ap.parse_args(argv)
    if args.data is not None:
        load_manifest(args.data)
        shards = list(iter_shards(args.data))
    else:
        shards = [render_shard(ProbeGeometry(), "amplitude_aware", args.seed, 0, args.frames)]
    bare = LearnedDetector(default_weights("amplitude_aware"), use_head=False, precision=args.precision)
    full = LearnedDetector(default_weights("amplitude_aware"), precision=args.precision)
    stages = {"network": lambda f: _network(bare, f), "+ placement": lambda f: _placed(bare, f),
              "+ head": full.detect}
    for name, switch_m_s in (("full window only", math.inf), ("leading part only", -1.0)):
        variant = LearnedDetector(default_weights("amplitude_aware"), precision=args.precision)
        variant.detector_config = dataclasses.replace(
            variant.detector_config,
            speed_fit=dataclasses.replace(variant.detector_config.speed_fit, leading_switch_m_s=switch_m_s))
        stages[name] = variant.detect
    print(f"{'stage':17s} {'recall':>8s} {'in':>7s} {'out':>7s}  median |err| inside lat/ax mm  outside lat/ax mm  ms")
    for name, run in stages.items():
        found = {"inside": 0, "outside": 0}
        count = {"inside": 0, "outside": 0}
        errs: dict[str, list[tuple[float, float]]] = {"inside": [], "outside": []}
        times = []
        for shard in shards:
            half = shard.channel_data.shape[2] * shard.element_pitch_m / 2
            for f in range(shard.n_frames):
                frame = shard.frame(f)
                t = time.perf_counter()
                dets = [d for d in run(frame) if d.label == "source"]
                times.append(time.perf_counter() - t)
                for r in shard.labels_of(f):
                    if shard.label_class[r] != CLASS_SOURCE:
                        continue
                    x, z = float(shard.label_lateral_m[r]), float(shard.label_axial_m[r])
                    where = "inside" if abs(x) <= half else "outside"
                    count[where] += 1
                    if not dets:
                        continue
                    best = min(dets, key=lambda d: math.hypot(d.lateral_m - x, d.axial_m - z))
                    dist = math.hypot(best.lateral_m - x, best.axial_m - z)
                    found[where] += dist <= 2e-3
                    if dist <= 5e-3:
                        errs[where].append((abs(best.lateral_m - x) * 1e3, abs(best.axial_m - z) * 1e3))

        def med(rows: list[tuple[float, float]]) -> str:
            if not rows:
                return "      -"
            a = np.asarray(rows)
            return f"{np.median(a[:, 0]):.3f} / {np.median(a[:, 1]):.3f}"

        total = count["inside"] + count["outside"]
        rec = 100 * (found["inside"] + found["outside"]) / max(total, 1)
        print(f"{name:17s} {rec:7.1f}% {100 * found['inside'] / max(count['inside'], 1):6.1f}% "
              f"{100 * found['outside'] / max(count['outside'], 1):6.1f}%  {med(errs['inside']):>28s}  "
              f"{med(errs['outside']):>17s}  {1e3 * statistics.median(times):.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
