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
  they differ by more than `leading_switch_ns` of timing scatter can explain): what that choice
  buys and costs. `full window only` is what a rig whose tip is lit along more than 2.1 mm runs
  (`sound_speed.for_tip`).

Per stage: source recall (a `source` detection within 2 mm), the median |error| of the nearest
`source` detection within 5 mm inside and outside the aperture, and ms per frame. Not in CI:

    python scripts/ablation.py --frames 1000 --seed 12345
    python scripts/ablation.py --data KWAVE_OUT/ds
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable
from pathlib import Path

from drivers.interfaces import ChannelFrame
from hil.tracking.coherent import baseband
from hil.tracking.detection import Detection
from hil.tracking.learned.dataset import iter_shards, load_manifest, render_shard
from hil.tracking.learned.detector import LearnedDetector, default_weights
from hil.tracking.learned.evaluate import score_detector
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


@dataclasses.dataclass
class _Stage:
    """One stage of the detector as `score_detector` takes a detector."""

    name: str
    detect: Callable[[ChannelFrame], list[Detection]]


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
    for name, switch_ns in (("full window only", math.inf), ("leading part only", -1.0)):
        variant = LearnedDetector(default_weights("amplitude_aware"), precision=args.precision)
        variant.detector_config = dataclasses.replace(
            variant.detector_config,
            speed_fit=dataclasses.replace(variant.detector_config.speed_fit, leading_switch_ns=switch_ns))
        stages[name] = variant.detect
    print(f"{'stage':17s} {'recall':>8s} {'in':>7s} {'out':>7s}  median |err| inside lat/ax mm  outside lat/ax mm  ms")
    for name, run in stages.items():
        figures = score_detector(_Stage(name, run), shards)
        med = {where: f"{e['lateral']['median_abs']:.3f} / {e['axial']['median_abs']:.3f}"
               for where, e in figures["localisation_mm"].items()}
        print(f"{name:17s} {100 * figures['source_recall']:7.1f}% {100 * figures['source_recall_inside']:6.1f}% "
              f"{100 * figures['source_recall_outside']:6.1f}%  {med.get('inside', '-'):>28s}  "
              f"{med.get('outside', '-'):>17s}  "
              f"{figures['detect_ms_median']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
