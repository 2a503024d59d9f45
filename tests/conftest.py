from __future__ import annotations

import errno
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]


def run_sim_sweep(tmp_path: Path, faults: list[dict] | None = None, cycles: int = 1, length_mm: float = 18.0,
                  watchdog: dict | None = None, rig_changes: dict | None = None,
                  sim_changes: dict | None = None) -> tuple[Any, Path]:
    """`hil run` of a short lateral sweep on the default sim rig with the given faults and changes:
    (the CLI result, the recording's path)."""
    from hil.cli import app

    protocol = yaml.safe_load((ROOT / "protocols" / "lateral_sweep.yaml").read_text())
    protocol["sweep"].update(cycles=cycles, length_mm=length_mm)
    protocol["watchdog"].update(watchdog or {})
    rig = yaml.safe_load((ROOT / "protocols" / "sim_rig.yaml").read_text())
    rig["sim"]["faults"] = faults or []
    rig["sim"].update(sim_changes or {})
    rig.update(rig_changes or {})
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(protocol))
    (tmp_path / "rig.yaml").write_text(yaml.safe_dump(rig))
    out = tmp_path / "out"
    result = CliRunner().invoke(app, ["run", str(tmp_path / "p.yaml"), "--rig", str(tmp_path / "rig.yaml"),
                                      "--out", str(out), "--quiet"])
    return result, out / "recording.mcap"


@pytest.fixture
def sim_controllers() -> Iterator[Callable[..., Any]]:
    """Starts simulated UR controllers (`sim_controllers(host, **kwargs)`) and always stops them.

    A host other than 127.0.0.1 that the OS cannot bind skips the test rather than failing it.
    """
    from sim_backends.rtde_controller import SimRTDEController

    made: list[SimRTDEController] = []

    def make(host: str, **kwargs: Any) -> SimRTDEController:
        ctl = SimRTDEController(host, **kwargs)
        try:
            ctl.start()
        except OSError as exc:
            if exc.errno == errno.EADDRNOTAVAIL:
                pytest.skip(f"cannot bind {host} (only 127.0.0.1 on this OS?)")
            raise
        made.append(ctl)
        return ctl

    yield make
    for ctl in made:
        ctl.stop()


@pytest.fixture
def read_mcap():
    """Read a recording with rosbags (an independent reader): {topic: [(msgtype, raw cdr, message)]}."""

    def read(path: Path, deserialize: bool = True) -> dict[str, list]:
        out: dict[str, list] = {}
        with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            for conn, _t, raw in reader.messages():
                msg = reader.deserialize(raw, conn.msgtype) if deserialize else None
                out.setdefault(conn.topic, []).append((conn.msgtype, bytes(raw), msg))
        return out

    return read
