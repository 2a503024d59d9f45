"""Deadlines on the robot's first connect: a controller that accepts and stays silent, and a port
with nothing listening, against the RTDE probe, `hil doctor` and `hil run` (wall times measured).

ur_rtde always uses port 30004, so each case takes a loopback address of its own (127.0.0.7x).
"""

from __future__ import annotations

import errno
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from drivers.interfaces import DeviceError, DeviceTimeout
from drivers.robot.rtde_probe import RTDE_PORT, probe_rtde

ROOT = Path(__file__).resolve().parents[1]
SILENT_HOST, CLOSED_HOST, SIM_HOST = "127.0.0.70", "127.0.0.71", "127.0.0.72"


class SilentController:
    """Accepts every connection on (host, 30004), reads what comes, and never answers."""

    def __init__(self, host: str) -> None:
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.listener.bind((host, RTDE_PORT))
        except OSError as exc:
            self.listener.close()
            if exc.errno == errno.EADDRNOTAVAIL:
                pytest.skip(f"cannot bind {host} (only 127.0.0.1 on this OS?)")
            raise
        self.listener.listen(8)
        self.accepted = 0
        self.conns: list[socket.socket] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        self.listener.settimeout(0.05)
        while not self.stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.accepted += 1
            self.conns.append(conn)  # held open, never answered

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        for c in self.conns:
            c.close()
        self.listener.close()


@pytest.fixture
def silent() -> Iterator[SilentController]:
    s = SilentController(SILENT_HOST)
    yield s
    s.close()


def test_probe_times_out_on_a_silent_controller(silent: SilentController) -> None:
    started = time.monotonic()
    with pytest.raises(DeviceTimeout, match=r"accepted the connection but sent no reply within 0\.5 s"):
        probe_rtde(SILENT_HOST, 0.5)
    assert 0.45 < time.monotonic() - started < 1.5
    assert silent.accepted == 1


def test_probe_reports_a_closed_port_as_absent_at_once() -> None:
    started = time.monotonic()
    with pytest.raises(DeviceError, match="absent: the connection was refused") as info:
        probe_rtde(CLOSED_HOST, 3.0)
    assert not isinstance(info.value, DeviceTimeout)
    assert time.monotonic() - started < 1.0


def test_probe_passes_a_controller_that_speaks_rtde(sim_controllers) -> None:
    ctl = sim_controllers(SIM_HOST, control_ports=False)
    probe_rtde(SIM_HOST, 2.0)
    assert ctl.connections == 1


def unreachable_rig(tmp_path: Path, robot_host: str) -> Path:
    rig = yaml.safe_load((ROOT / "protocols" / "lab_rig.example.yaml").read_text())
    rig["robot"]["host"] = robot_host
    rig["laser"]["port"] = str(tmp_path / "no-such-tty")
    rig["trigger"]["port"] = str(tmp_path / "no-such-box")
    rig["scanner"].update(host="127.0.0.1", port=9)  # discard: nothing listens
    path = tmp_path / "lab.yaml"
    path.write_text(yaml.safe_dump(rig))
    return path


def hil(*args: str, timeout_s: float = 30) -> tuple[int, str, float]:
    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "hil.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout_s, env={"COLUMNS": "400", "PATH": "/usr/bin:/bin"})
    return proc.returncode, " ".join((proc.stdout + proc.stderr).split()), time.monotonic() - started


def rows(text: str) -> dict[str, str]:
    """The doctor table's rows, by device: 'status detail'."""
    cells = [c.strip() for c in text.split("│")]
    out = {}
    for i, cell in enumerate(cells[:-2]):
        if cell in ("robot", "laser", "trigger", "scanner"):
            out[cell] = f"{cells[i + 1]} {cells[i + 2]}"
    return out


@pytest.mark.parametrize("case", ["silent", "closed"])
def test_doctor_returns_within_10_s_naming_the_robot(tmp_path: Path, request: pytest.FixtureRequest,
                                                      case: str) -> None:
    host = SILENT_HOST if case == "silent" else CLOSED_HOST
    if case == "silent":
        request.getfixturevalue("silent")
    rc, text, wall_s = hil("doctor", "--rig", str(unreachable_rig(tmp_path, host)))
    assert rc == 1, text
    assert wall_s <= 10.0, f"hil doctor took {wall_s:.1f} s"
    found = rows(text.replace("┃", "│"))
    assert set(found) == {"robot", "laser", "trigger", "scanner"}, text
    if case == "silent":
        assert found["robot"].startswith("not answering"), found["robot"]
        assert "sent no reply within 3 s" in found["robot"]
    else:
        assert found["robot"].startswith("absent"), found["robot"]
        assert "refused" in found["robot"]
    assert host in found["robot"]
    for device in ("laser", "trigger", "scanner"):
        assert found[device].startswith("absent"), found[device]
    assert "no-such-tty" in found["laser"] and "127.0.0.1:9" in found["scanner"]


def test_run_on_an_unreachable_robot_exits_1_before_any_emission(tmp_path: Path, silent: SilentController,
                                                                 read_mcap) -> None:
    out = tmp_path / "out"
    rc, text, wall_s = hil("run", str(ROOT / "protocols" / "lateral_sweep.yaml"), "--rig",
                           str(unreachable_rig(tmp_path, SILENT_HOST)), "--out", str(out), "--quiet")
    assert rc == 1, text
    assert "not answering" in text and SILENT_HOST in text
    assert wall_s < 15.0
    rec = read_mcap(out / "recording.mcap")
    codes = [m.code for _, _, m in rec["/events"]]
    assert "abort" in codes and "emission_on" not in codes
    assert "/laser/pulse" not in rec


@pytest.mark.parametrize(("value", "message"), [(0, "greater than 0"), (120, "less than or equal to 60"),
                                                 ("soon", "valid number")])
def test_a_bad_deadline_is_refused_naming_the_field(tmp_path: Path, value: object, message: str) -> None:
    from typer.testing import CliRunner

    from hil.cli import app

    path = unreachable_rig(tmp_path, CLOSED_HOST)
    rig = yaml.safe_load(path.read_text())
    rig["deadlines"] = {"robot_s": value}
    path.write_text(yaml.safe_dump(rig))
    for command in (["doctor", "--rig", str(path)],
                    ["run", str(ROOT / "protocols" / "lateral_sweep.yaml"), "--rig", str(path), "--out",
                     str(tmp_path / "out")]):
        result = CliRunner().invoke(app, command, env={"COLUMNS": "400"})
        assert result.exit_code == 2, result.output
        assert "deadlines.robot_s" in result.output and message in result.output, result.output
    assert not (tmp_path / "out").exists()
