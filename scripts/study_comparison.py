"""The study's Section III comparison, in simulation: amplitude_aware against point_source + proximal.

Runs the lateral sweep with each detector on the default sim rig (0-1 reflection artifacts per
frame) and on the clutter rig (plus 1-2 weak absorbers above the tip), for the given seeds, and
prints per rig and detector the rejection rate and the MAE against the simulator's truth, with
the validity rule and without it (every frame with a detected tip), as a Markdown table. Takes
about 15 s per run on this machine; not part of CI.

    .venv/bin/python scripts/study_comparison.py --seeds 0 1 2 --out runs/comparison
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

RIGS = ("protocols/sim_rig.yaml", "protocols/sim_rig_clutter.yaml")
PROTOCOLS = {
    "amplitude_aware": "protocols/lateral_sweep.yaml",
    "point_source + proximal": "protocols/lateral_sweep_point_source_proximal.yaml",
}


def _run(protocol: str, rig: str, seed: int, out: Path) -> dict[str, object]:
    hil = Path(sys.executable).with_name("hil")
    subprocess.run([str(hil), "run", protocol, "--rig", rig, "--seed", str(seed), "--out", str(out), "--quiet"],
                   check=True, stdout=subprocess.DEVNULL)
    report: dict[str, object] = json.loads((out / "report.json").read_text())
    return report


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
    a = p.parse_args()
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
