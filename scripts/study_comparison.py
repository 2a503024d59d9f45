"""The study's Section III comparison, in simulation: amplitude_aware against point_source + proximal.

Default: runs the lateral sweep with each detector on the default sim rig (0-1 reflection
artifacts per frame) and on the clutter rig (plus 1-2 weak absorbers above the tip), for the given
seeds, and prints per rig and detector the rejection rate and the MAE against the simulator's
truth, with the validity rule and without it (every frame with a detected tip), as a Markdown
table. Takes about 15 s per run on a 2-core CPU; not part of CI.

    .venv/bin/python scripts/study_comparison.py --seeds 0 1 2 --out runs/comparison

`--bench RIG` runs it as the study did, on the bench rig (`protocols/sim_rig_bench.yaml`):
`hil calibrate --rig RIG` first, then each detector's sweep with that calibration for each seed,
and prints the rejection and the MAE against the robot per axis, with and without the validity
rule, beside the study's figures, and the ratio between the detectors. A calibration the protocol
refuses (its residual over `max_calibration_residual_mm`) is reported, and the sweeps then run on
the nominal probe pose.

    .venv/bin/python scripts/study_comparison.py --bench protocols/sim_rig_bench.yaml --seeds 0 1 2

Beside that table it prints what each detector's selected detection was, frame by frame over
all seeds (`hil/sim_attribution.py`: a simulation-only analysis that reads the simulator's truth,
which no detector, calibration or score reads): the true tip, the holder, the beaker wall's
mirror image, a random reflection, clutter (the nearest within 2 mm, the match radius of `hil
evaluate`), the laser's Q-switch pickup (no deeper than its ringing reaches), none, or nothing
selected; each share with, in brackets, the part scoring above the
validity rule's `min_score`; how often the tip was among the recorded candidates and a shallower
one was selected instead. Everything printed goes to `OUT/bench.json` too.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

RIGS = ("protocols/sim_rig.yaml", "protocols/sim_rig_clutter.yaml")
PROTOCOLS = {
    "amplitude_aware": "protocols/lateral_sweep.yaml",
    "point_source + proximal": "protocols/lateral_sweep_point_source_proximal.yaml",
}


# The study's Section III figures: rejection %, MAE against the robot axial / lateral mm (with validity)
STUDY = {"amplitude_aware": (1.32, 0.42, 0.91), "point_source + proximal": (90.84, 4.42, 3.03)}


def _hil() -> str:
    return str(Path(sys.executable).with_name("hil"))


def _run(protocol: str, rig: str, seed: int, out: Path, calibration: Path | None = None) -> dict[str, object]:
    extra = ["--calibration", str(calibration)] if calibration is not None else []
    subprocess.run([_hil(), "run", protocol, "--rig", rig, "--seed", str(seed), "--out", str(out), "--quiet", *extra],
                   check=True, stdout=subprocess.DEVNULL)
    report: dict[str, object] = json.loads((out / "report.json").read_text())
    return report


def _mean(reports: list[dict[str, object]], key: str) -> float:
    values = [float(r[key]) for r in reports if r.get(key) is not None]  # type: ignore[arg-type]
    return statistics.fmean(values) if values else float("nan")


def _attribution_table(frames: dict[str, list[Any]], min_scores: dict[str, float]) -> dict[str, Any]:
    """Print the attribution of each detector's selected detections; return the summaries."""
    from hil.sim_attribution import MATCH_MM, summarise

    names = ("tip", "holder", "wall_image", "random_reflection", "pickup", "none", "nothing_selected")
    print(f"\nWhat the selected detection was (nearest absorber within {MATCH_MM} mm; in brackets: "
          "scoring above the validity rule's min_score):")
    print("| detector | frames | " + " | ".join(n.replace("_", " ") for n in names)
          + " | tip among candidates (above min_score) | holder among candidates "
          "| tip a candidate, a shallower one selected | selected minus true depth, median (p10 / p90) |")
    print("|---|---|" + "---|" * (len(names) + 4))
    summaries: dict[str, Any] = {}
    for name, per_frame in frames.items():
        s = summarise(per_frame, min_scores[name])
        summaries[name] = s
        cells = [f"{100 * s['selected'][c]:.1f} % ({100 * s['selected_above_min_score'][c]:.1f})" for c in names]
        off = s["axial_offset_mm"]
        offset = f"{off['median']:+.2f} ({off['p10']:+.2f} / {off['p90']:+.2f}) mm" if off else "-"
        print(f"| {name} | {s['frames']} | " + " | ".join(cells) + f" | {100 * s['tip_among_candidates']:.1f} % "
              f"({100 * s['tip_candidate_above_min_score']:.1f}) | {100 * s['holder_among_candidates']:.1f} % | "
              f"{100 * s['tip_candidate_but_shallower_selected']:.1f} % | {offset} |", flush=True)
    return summaries


def bench(rig: str, seeds: list[int], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    cal = out / "calibration.json"
    subprocess.run([_hil(), "calibrate", "--rig", rig, "--out", str(cal), "--seed", str(seeds[0])], check=True,
                   stdout=subprocess.DEVNULL)
    from hil.config import load_protocol
    from hil.sim_attribution import attribute_recording

    saved = json.loads(cal.read_text())
    residual = float(saved["rms_residual_mm"])
    limit = min(load_protocol(Path(p)).max_calibration_residual_mm for p in PROTOCOLS.values())
    calibration: Path | None = cal
    print(f"calibration {cal}: rms residual {residual:.3f} mm, lag {saved.get('lag_ms')} ms")
    if residual > limit:
        print(f"the protocols refuse it (residual over max_calibration_residual_mm {limit} mm): "
              "the sweeps run on the nominal probe pose")
        calibration = None
    print("| detector | rejection (study) | MAE vs robot axial / lateral, validity (study) "
          "| rejection, MAE axial / lateral without validity |")
    print("|---|---|---|---|")
    rows: dict[str, tuple[float, float, float]] = {}
    attributed: dict[str, list[Any]] = {}
    min_scores = {name: load_protocol(Path(p)).tracking.validity.min_score for name, p in PROTOCOLS.items()}
    runs: dict[str, list[dict[str, object]]] = {}
    for name, protocol in PROTOCOLS.items():
        dirs = [out / f"{Path(protocol).stem}-{s}" for s in seeds]
        reports = [_run(protocol, rig, s, d, calibration) for s, d in zip(seeds, dirs, strict=True)]
        runs[name] = reports
        attributed[name] = [f for d in dirs for f in attribute_recording(d / "recording.mcap")]
        without = [r["without_validity"] for r in reports]  # type: ignore[misc]
        rej, ax, lat = 100 * _mean(reports, "rejection_rate"), _mean(reports, "mae_axial_mm"), _mean(
            reports, "mae_lateral_mm")
        rows[name] = (rej, ax, lat)
        st = STUDY[name]
        print(f"| {name} | {rej:.2f} % ({st[0]} %) | {ax:.3f} / {lat:.3f} mm ({st[1]} / {st[2]} mm) | "
              f"{100 * _mean(without, 'rejection_rate'):.2f} %, {_mean(without, 'mae_axial_mm'):.3f} / "
              f"{_mean(without, 'mae_lateral_mm'):.3f} mm |", flush=True)
    a, b = rows["point_source + proximal"], rows["amplitude_aware"]
    sa, sb = STUDY["point_source + proximal"], STUDY["amplitude_aware"]
    print(f"| ratio baseline / amplitude_aware | {a[0] / max(b[0], 1e-9):.1f} ({sa[0] / sb[0]:.1f}) | "
          f"{a[1] / b[1]:.1f} / {a[2] / b[2]:.1f} ({sa[1] / sb[1]:.1f} / {sa[2] / sb[2]:.1f}) | |")
    summaries = _attribution_table(attributed, min_scores)
    figures = {
        "rig": rig, "seeds": seeds, "calibration": {"rms_residual_mm": residual, "lag_ms": saved.get("lag_ms"),
                                                    "used": calibration is not None},
        "detectors": {name: {"protocol": PROTOCOLS[name], "rejection_pct": rows[name][0],
                             "mae_axial_mm": rows[name][1], "mae_lateral_mm": rows[name][2],
                             "study": dict(zip(("rejection_pct", "mae_axial_mm", "mae_lateral_mm"), STUDY[name],
                                               strict=True)),
                             "per_seed": runs[name], "attribution": summaries[name]} for name in PROTOCOLS},
    }
    (out / "bench.json").write_text(json.dumps(figures, indent=2) + "\n")
    print(f"\nfigures: {out / 'bench.json'}")


def _cell(reports: list[dict[str, object]]) -> str:
    def mean(key: str) -> float:
        values = [float(r[key]) for r in reports if r.get(key) is not None]  # type: ignore[arg-type]
        return statistics.fmean(values) if values else float("nan")

    rejection = 100 * mean("rejection_rate")
    return f"{rejection:.1f} %, {mean('truth_mae_lateral_mm'):.3f} / {mean('truth_mae_axial_mm'):.3f} mm"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--out", type=Path, default=Path("runs/comparison"))
    p.add_argument("--bench", default=None, metavar="RIG", help="the study's comparison on this bench rig")
    a = p.parse_args()
    if a.bench:
        bench(a.bench, a.seeds, a.out)
        return
    print("| rig | detector | with validity: rejection, truth MAE lateral / axial "
          "| without validity: rejection, truth MAE lateral / axial |")
    print("|---|---|---|---|")
    for rig in RIGS:
        for name, protocol in PROTOCOLS.items():
            reports = [_run(protocol, rig, s, a.out / f"{Path(rig).stem}-{Path(protocol).stem}-{s}") for s in a.seeds]
            without = [r["without_validity"] for r in reports]
            print(f"| {Path(rig).stem} | {name} | {_cell(reports)} | {_cell(without)} |", flush=True)  # type: ignore[arg-type]


if __name__ == "__main__":
    main()
