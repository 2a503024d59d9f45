"""The laser and its trigger box: dialect, reply parser, and the real drivers against the pty sims."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.interfaces import (
    DeviceError,
    DeviceTimeout,
    Laser,
    LaserFault,
    LaserPulse,
    LaserState,
    PulseTrigger,
)
from drivers.laser.dialect import (
    COMMAND_PARAMS,
    DEFAULT_DIALECT_PATH,
    DialectError,
    ReplyKind,
    default_dialect,
    load_dialect,
    parse_reply,
)
from drivers.laser.opotek import OpotekLaser
from drivers.laser.trigger import BoxPulse, BoxTime, SerialTriggerBox, parse_box_line
from sim_backends.clock import SIM_EPOCH_NS, SimClock
from sim_backends.laser import SimOpotekLaser, SimTriggerBox

PERIOD_NS = 100_000_000  # 10 Hz
SHORT_TIMEOUT_S = 0.2


# ---------------------------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------------------------


@pytest.fixture
def clock() -> SimClock:
    return SimClock()


@pytest.fixture
def sim_laser(clock: SimClock) -> Iterator[SimOpotekLaser]:
    sim = SimOpotekLaser(clock, seed=7)
    sim.start()
    yield sim
    sim.stop()


@pytest.fixture
def laser(sim_laser: SimOpotekLaser) -> Iterator[OpotekLaser]:
    driver = OpotekLaser(sim_laser.port, timeout_s=1.0)
    driver.connect()
    yield driver
    driver.close()


@pytest.fixture
def pulses_seen(sim_laser: SimOpotekLaser) -> list[LaserPulse]:
    seen: list[LaserPulse] = []
    sim_laser.add_pulse_listener(seen.append)
    return seen


@pytest.fixture
def sim_box(clock: SimClock, sim_laser: SimOpotekLaser) -> Iterator[SimTriggerBox]:
    box = SimTriggerBox(clock)
    box.start()
    sim_laser.add_pulse_listener(box.on_pulse)
    yield box
    box.stop()


@pytest.fixture
def trigger(clock: SimClock, sim_box: SimTriggerBox) -> Iterator[SerialTriggerBox]:
    driver = SerialTriggerBox(sim_box.port, clock.now_ns)
    driver.connect()
    yield driver
    driver.close()


def _write_dialect(tmp_path: Path, edit: Callable[[dict[str, object]], None]) -> Path:
    data = yaml.safe_load(DEFAULT_DIALECT_PATH.read_text())
    edit(data)
    path = tmp_path / "dialect.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# ---------------------------------------------------------------------------------------------
# dialect
# ---------------------------------------------------------------------------------------------


def test_default_dialect_loads_with_every_command() -> None:
    dialect = load_dialect()
    assert dialect.serial.command_eol == "\r" and dialect.serial.reply_eol == "\r\n"
    assert dialect.laser.prf_hz == 10.0
    for name in COMMAND_PARAMS:
        assert dialect.commands.get(name).send
    assert "manual" in DEFAULT_DIALECT_PATH.read_text().split("\n\n")[0].lower()


def test_commands_round_trip_through_the_simulators_reading() -> None:
    dialect = default_dialect()
    for name, params in COMMAND_PARAMS.items():
        values = {param: 752.5 for param in params}
        line = dialect.format_command(name, **values).decode("ascii")
        assert line.endswith(dialect.serial.command_eol)
        assert dialect.match_command(line.removesuffix(dialect.serial.command_eol)) == (name, values)
    assert dialect.match_command("WL abc") is None


def test_bad_dialect_names_the_file_and_the_fields(tmp_path: Path) -> None:
    def edit(data: dict[str, object]) -> None:
        commands = data["commands"]
        assert isinstance(commands, dict)
        del commands["arm"]
        commands["set_wavelength"]["send"] = "WL {wl}"
        serial_settings = data["serial"]
        assert isinstance(serial_settings, dict)
        serial_settings["baud"] = -5

    path = _write_dialect(tmp_path, edit)
    with pytest.raises(DialectError) as caught:
        load_dialect(path)
    message = str(caught.value)
    assert str(path) in message
    assert "commands.arm" in message
    assert "commands.set_wavelength" in message and "wavelength_nm" in message
    assert "serial.baud" in message


def test_bad_yaml_and_missing_file_are_dialect_errors(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nserial: [unclosed\n")
    with pytest.raises(DialectError, match=r"broken\.yaml: not valid YAML at line"):
        load_dialect(path)
    with pytest.raises(DialectError, match="cannot read"):
        load_dialect(tmp_path / "absent.yaml")
    path.write_text("- a list\n")
    with pytest.raises(DialectError, match="mapping"):
        load_dialect(path)


def test_dialect_rejects_a_status_command_that_lacks_a_field_the_driver_reads(tmp_path: Path) -> None:
    def edit(data: dict[str, object]) -> None:
        data["commands"]["status"]["keys"] = ["STATE", "WL"]  # type: ignore[index]

    with pytest.raises(DialectError, match=r"commands\.status\.keys lacks"):
        load_dialect(_write_dialect(tmp_path, edit))


# ---------------------------------------------------------------------------------------------
# reply parser
# ---------------------------------------------------------------------------------------------


def test_parse_reply_ok_error_and_fields() -> None:
    assert parse_reply(b"OK\r\n").kind is ReplyKind.OK
    error = parse_reply("ERR 101 interlock open")
    assert (error.kind, error.error_code, error.error_text) == (ReplyKind.ERROR, 101, "interlock open")
    assert parse_reply("ERR 7").error_text == ""
    fields = parse_reply(b"STATE=ARMED;WL=750.0;PRF=10.0;ILK=1;FAULT=0;E=12.1\r\n")
    assert fields.kind is ReplyKind.FIELDS
    assert fields.fields == {
        "STATE": "ARMED", "WL": "750.0", "PRF": "10.0", "ILK": "1", "FAULT": "0", "E": "12.1"
    }
    assert parse_reply("MSG=").fields == {"MSG": ""}


@pytest.mark.parametrize(
    "garbage",
    [
        b"",
        b"\r\n",
        b"ok",
        b"OK ",
        b"OK\r\n\r\n",
        b"ERR",
        b"ERR x text",
        b"STATE",
        b"=1",
        b"state=1",
        b"A=1;;B=2",
        b"A=1;A=2",
        b"A=1\x00",
        b"\xffOK",
        b"WL=750\n",
        b"X" * 1000,
    ],
)
def test_parse_reply_rejects_garbage_quoting_the_line(garbage: bytes) -> None:
    with pytest.raises(DeviceError) as caught:
        parse_reply(garbage)
    assert type(caught.value) is DeviceError
    shown = garbage.decode("ascii", "backslashreplace").rstrip("\r\n")[:3]
    assert shown in str(caught.value)


def _parse_cleanly(raw: str | bytes) -> None:
    try:
        reply = parse_reply(raw)
    except DeviceError:
        return
    assert reply.kind in ReplyKind


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_fuzz_parse_reply_bytes(raw: bytes) -> None:
    _parse_cleanly(raw)


@settings(max_examples=300, deadline=None)
@given(
    st.one_of(
        # any code points, surrogates included, without hypothesis's slow first-use unicode tables
        st.lists(st.integers(0, 0x10FFFF), max_size=200).map(lambda points: "".join(map(chr, points))),
        st.text(alphabet="OKER 0123456789=;ABCILKWL.\r\n-", max_size=80),
    )
)
def test_fuzz_parse_reply_text(raw: str) -> None:
    _parse_cleanly(raw)


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=100), st.text(alphabet="PT 0123456789\r-x", max_size=40).map(str.encode)))
def test_fuzz_trigger_box_line_parser(raw: bytes) -> None:
    assert parse_box_line(raw) is None or isinstance(parse_box_line(raw), BoxPulse | BoxTime)


def test_trigger_box_line_parser() -> None:
    assert parse_box_line(b"P 12 123456789\r") == BoxPulse(12, 123456789)
    assert parse_box_line(b"T 5") == BoxTime(5)
    assert parse_box_line(b"P 1 5 6") == BoxPulse(1, 5, 6)          # with the pulse's energy (uJ)
    for bad in (b"P 1", b"P -1 5", b"P 1 5 x", b"P 1 5 6 7", b"P  1 5", b"T x", b"Q 1 2", b"P 1 " + b"9" * 30, b"\xff"):
        assert parse_box_line(bad) is None


# ---------------------------------------------------------------------------------------------
# OpotekLaser against the simulated laser on a pty
# ---------------------------------------------------------------------------------------------


def test_driver_satisfies_the_interfaces(laser: OpotekLaser, trigger: SerialTriggerBox) -> None:
    assert isinstance(laser, Laser)
    assert isinstance(trigger, PulseTrigger)


def test_identify_status_and_wavelength(laser: OpotekLaser, sim_laser: SimOpotekLaser) -> None:
    assert laser.identify() == SimOpotekLaser.FIRMWARE
    status = laser.status()
    assert status.state is LaserState.STANDBY
    assert status.interlock_closed and status.fault is None
    assert status.prf_hz == 10.0 and status.firmware == SimOpotekLaser.FIRMWARE
    laser.set_wavelength_nm(780.0)
    assert laser.wavelength_nm() == 780.0 == sim_laser.wavelength_nm
    assert laser.status().wavelength_nm == 780.0
    with pytest.raises(ValueError, match="outside"):
        laser.set_wavelength_nm(1064.0)
    # connect left the laser at its internal rate with the Q-switch closed
    assert sim_laser.commands_received[:4] == ["*IDN?", "QS OFF", "PRF 10.0", "PRF?"]


def test_arm_start_and_stop_emission(laser: OpotekLaser, sim_laser: SimOpotekLaser) -> None:
    with pytest.raises(LaserFault, match="not armed"):
        laser.start_emission()
    laser.arm()
    assert laser.status().state is LaserState.ARMED
    laser.start_emission()
    assert laser.status().state is LaserState.EMITTING and sim_laser.emitting
    laser.stop_emission()
    assert laser.status().state is LaserState.ARMED and not sim_laser.emitting
    laser.disarm()
    assert laser.status().state is LaserState.STANDBY
    assert 11.0 < laser.energy_mj() < 13.0


def test_pulses_fall_on_the_grid_only_while_emitting(
    clock: SimClock, laser: OpotekLaser, sim_laser: SimOpotekLaser, pulses_seen: list[LaserPulse]
) -> None:
    t0_ns = clock.now_ns()
    assert t0_ns % PERIOD_NS == 0
    clock.sleep_until_ns(t0_ns + 5 * PERIOD_NS)  # lamp ticks, Q-switch closed
    assert pulses_seen == [] and sim_laser.pulses_emitted == 0

    laser.arm()
    laser.start_emission()  # at t0 + 5 periods: the first pulse is the next tick
    clock.sleep_until_ns(t0_ns + 15 * PERIOD_NS)
    assert [p.pulse_id for p in pulses_seen] == list(range(1, 11))
    assert [p.t_ns for p in pulses_seen] == [t0_ns + k * PERIOD_NS for k in range(6, 16)]
    assert all(11.0 < p.energy_mj < 13.0 for p in pulses_seen)
    assert len({p.energy_mj for p in pulses_seen}) > 1

    laser.stop_emission()
    clock.sleep_until_ns(t0_ns + 25 * PERIOD_NS)
    assert len(pulses_seen) == 10

    laser.start_emission()  # ids run on across emission windows
    clock.sleep_until_ns(t0_ns + 27 * PERIOD_NS)
    assert [(p.pulse_id, p.t_ns) for p in pulses_seen[10:]] == [
        (11, t0_ns + 26 * PERIOD_NS),
        (12, t0_ns + 27 * PERIOD_NS),
    ]
    assert sim_laser.pulses_emitted == 12


def test_lamp_grid_is_aligned_to_clock_zero_whatever_the_start() -> None:
    clock = SimClock(start_ns=SIM_EPOCH_NS + 37_000_123)
    sim = SimOpotekLaser(clock, seed=1)
    seen: list[LaserPulse] = []
    sim.add_pulse_listener(seen.append)
    sim.start()
    try:
        with OpotekLaser(sim.port, timeout_s=1.0) as laser:
            laser.arm()
            laser.start_emission()
            clock.sleep_until_ns(SIM_EPOCH_NS + 3 * PERIOD_NS)
            assert [p.t_ns for p in seen] == [SIM_EPOCH_NS + k * PERIOD_NS for k in (1, 2, 3)]
    finally:
        sim.stop()


def test_same_seed_same_pulse_energies(clock: SimClock) -> None:
    energies = []
    for _ in range(2):
        sim = SimOpotekLaser(clock, seed=3)
        seen: list[LaserPulse] = []
        sim.add_pulse_listener(seen.append)
        sim.start()
        try:
            with OpotekLaser(sim.port, timeout_s=1.0) as laser:
                laser.arm()
                laser.start_emission()
                clock.sleep_s(0.5)
        finally:
            sim.stop()
        energies.append([p.energy_mj for p in seen])
    assert len(energies[0]) == 5 and energies[0] == energies[1]


def test_interlock_open_stops_emission_and_refuses_arm(
    clock: SimClock, laser: OpotekLaser, sim_laser: SimOpotekLaser, pulses_seen: list[LaserPulse]
) -> None:
    laser.arm()
    laser.start_emission()
    clock.sleep_s(0.3)
    assert len(pulses_seen) == 3
    sim_laser.open_interlock()
    clock.sleep_s(0.5)
    assert len(pulses_seen) == 3  # emission stopped at once
    status = laser.status()
    assert status.state is LaserState.FAULT and not status.interlock_closed
    assert status.fault is not None and "interlock" in status.fault
    with pytest.raises(LaserFault, match="interlock open"):
        laser.arm()
    with pytest.raises(LaserFault):
        laser.start_emission()
    laser.stop_emission()  # still safe
    with pytest.raises(LaserFault, match="interlock"):
        laser.clear_fault()
    sim_laser.close_interlock()
    laser.clear_fault()
    assert laser.status().state is LaserState.STANDBY
    laser.arm()


def test_error_reply_is_a_laser_fault(laser: OpotekLaser, sim_laser: SimOpotekLaser) -> None:
    sim_laser.report_error(42, "lamp over temperature")
    status = laser.status()
    assert status.state is LaserState.FAULT and status.fault == "42: lamp over temperature"
    with pytest.raises(LaserFault, match="lamp over temperature"):
        laser.arm()
    laser.clear_fault()
    laser.arm()


def test_wavelength_out_of_the_lasers_range_is_refused_by_the_laser(laser: OpotekLaser) -> None:
    # The driver's own range check is bypassed, so the laser's ERR reply is what is tested.
    with pytest.raises(LaserFault, match="error 20"):
        laser._transact("set_wavelength", wavelength_nm=1064.0)


def test_unresponsive_laser_times_out_quickly_naming_port_and_command(sim_laser: SimOpotekLaser) -> None:
    with OpotekLaser(sim_laser.port, timeout_s=SHORT_TIMEOUT_S) as laser:
        sim_laser.set_unresponsive(True)
        started_s = time.monotonic()
        with pytest.raises(DeviceTimeout) as caught:
            laser.status()
        assert time.monotonic() - started_s < 3 * SHORT_TIMEOUT_S
        assert sim_laser.port in str(caught.value) and "status" in str(caught.value)
        sim_laser.set_unresponsive(False)
        assert laser.status().state is LaserState.STANDBY  # the driver resynchronises


def test_connect_to_a_silent_laser_fails_and_releases_the_port(sim_laser: SimOpotekLaser) -> None:
    sim_laser.set_unresponsive(True)
    laser = OpotekLaser(sim_laser.port, timeout_s=SHORT_TIMEOUT_S)
    with pytest.raises(DeviceTimeout, match="identify"):
        laser.connect()
    assert not laser.connected


def test_stop_emission_is_idempotent_in_every_state(laser: OpotekLaser, sim_laser: SimOpotekLaser) -> None:
    laser.stop_emission()
    laser.stop_emission()  # standby
    laser.arm()
    laser.stop_emission()  # armed
    laser.start_emission()
    laser.stop_emission()  # emitting
    laser.stop_emission()
    assert not sim_laser.emitting
    sim_laser.report_error(9, "x")
    laser.stop_emission()  # fault
    laser.stop_emission()


def test_close_stops_emission_and_never_raises(clock: SimClock, sim_laser: SimOpotekLaser) -> None:
    laser = OpotekLaser(sim_laser.port, timeout_s=1.0)
    laser.connect()
    laser.arm()
    laser.start_emission()
    assert sim_laser.emitting
    laser.close()
    assert not sim_laser.emitting and sim_laser.state is LaserState.ARMED
    laser.close()
    with pytest.raises(DeviceError, match="not connected"):
        laser.status()
    # A laser that stopped answering: close still returns, promptly.
    with OpotekLaser(sim_laser.port, timeout_s=SHORT_TIMEOUT_S) as again:
        sim_laser.set_unresponsive(True)
        again.close()
        assert not again.connected


def test_close_after_the_laser_vanished_does_not_raise(sim_laser: SimOpotekLaser) -> None:
    laser = OpotekLaser(sim_laser.port, timeout_s=SHORT_TIMEOUT_S)
    laser.connect()
    sim_laser.stop()  # the cable is pulled: the pty's master end is gone
    with pytest.raises(DeviceError):
        laser.status()
    laser.close()
    assert not laser.connected


def test_a_lab_edit_to_the_dialect_reaches_driver_and_simulator(tmp_path: Path, clock: SimClock) -> None:
    def edit(data: dict[str, object]) -> None:
        data["commands"]["arm"]["send"] = "FLASHLAMP 1"  # type: ignore[index]
        data["commands"]["set_wavelength"]["send"] = "LAMBDA={wavelength_nm:.2f}"  # type: ignore[index]
        data["serial"]["command_eol"] = "\n"  # type: ignore[index]
        data["serial"]["reply_eol"] = "\r"  # type: ignore[index]
        data["status"]["states"] = {"O": "off", "S": "standby", "A": "armed", "E": "emitting", "F": "fault"}  # type: ignore[index]

    dialect = load_dialect(_write_dialect(tmp_path, edit))
    sim = SimOpotekLaser(clock, dialect=dialect)
    sim.start()
    try:
        with OpotekLaser(sim.port, dialect=dialect, timeout_s=1.0) as laser:
            laser.set_wavelength_nm(800.25)
            laser.arm()
            assert laser.status().state is LaserState.ARMED
        assert "FLASHLAMP 1" in sim.commands_received and "LAMBDA=800.25" in sim.commands_received
    finally:
        sim.stop()


def test_sim_lifecycle_is_idempotent(clock: SimClock) -> None:
    sim = SimOpotekLaser(clock)
    with pytest.raises(RuntimeError):
        _ = sim.port
    sim.stop()
    sim.start()
    sim.start()
    assert sim.port.startswith("/dev/")
    sim.stop()
    sim.stop()
    clock.sleep_s(0.5)  # the lamp's timer is cancelled: nothing runs against closed fds


# ---------------------------------------------------------------------------------------------
# OpotekLaser against a fake serial port: paths the simulator never takes
# ---------------------------------------------------------------------------------------------


class FakeSerial:
    """A serial port whose replies a test scripts: `respond(command_line) -> reply bytes`."""

    def __init__(self, respond: Callable[[str], bytes]) -> None:
        self._respond = respond
        self._rx = bytearray()
        self._lock = threading.Lock()
        self.written: list[str] = []
        self.closed = False
        self.fail_writes = False

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        with self._lock:
            chunk = bytes(self._rx[:size])
            del self._rx[:size]
        if not chunk:
            time.sleep(0.002)
        return chunk

    def write(self, data: bytes, /) -> int:
        if self.fail_writes:
            raise OSError(5, "Input/output error")
        line = data.decode("ascii").rstrip("\r\n")
        self.written.append(line)
        with self._lock:
            self._rx += self._respond(line)
        return len(data)

    def reset_input_buffer(self) -> None:
        with self._lock:
            self._rx.clear()

    def close(self) -> None:
        self.closed = True


def _healthy(overrides: dict[str, bytes]) -> Callable[[str], bytes]:
    standard = {
        "*IDN?": b"MODEL=PHOCUS;FW=2.0\r\n",
        "QS OFF": b"OK\r\n",
        "PRF 10.0": b"OK\r\n",
        "PRF?": b"PRF=10.0;TRIG=INT\r\n",
        "STATUS?": b"STATE=STBY;WL=750.0;PRF=10.0;ILK=1;FAULT=0;E=12.0\r\n",
    }

    def respond(line: str) -> bytes:
        return overrides.get(line, standard.get(line, b"ERR 1 unknown command\r\n"))

    return respond


def _fake_laser(overrides: dict[str, bytes]) -> tuple[OpotekLaser, FakeSerial]:
    fake = FakeSerial(_healthy(overrides))
    laser = OpotekLaser("fake://laser", timeout_s=SHORT_TIMEOUT_S, serial_factory=lambda *a, **k: fake)
    laser.connect()
    return laser, fake


def test_garbled_reply_is_a_device_error_quoting_the_line() -> None:
    laser, _ = _fake_laser({"STATUS?": b"ST#TE=AR\x07MED\r\n"})
    with pytest.raises(DeviceError) as caught:
        laser.status()
    assert not isinstance(caught.value, LaserFault)
    assert "fake://laser" in str(caught.value) and "ST#TE" in str(caught.value)


@pytest.mark.parametrize(
    ("reply", "why"),
    [
        (b"STATE=WARP;WL=750.0;PRF=10.0;ILK=1;FAULT=0;E=1\r\n", "unknown state"),
        (b"STATE=STBY;WL=blue;PRF=10.0;ILK=1;FAULT=0;E=1\r\n", "not a number"),
        (b"STATE=STBY;WL=nan;PRF=10.0;ILK=1;FAULT=0;E=1\r\n", "not a finite"),
        (b"STATE=STBY;WL=750.0;PRF=10.0;ILK=maybe;FAULT=0;E=1\r\n", "interlock value"),
        (b"STATE=STBY;WL=750.0\r\n", "missing fields"),
        (b"OK\r\n", "expected fields"),
        (b"STATE=STBY;WL=750.0;PRF=10.0;ILK=1;FAULT=0", "partial line"),
        (b"STATE=" + b"A" * 600, "longer than"),
    ],
)
def test_unreadable_status_replies(reply: bytes, why: str) -> None:
    laser, _ = _fake_laser({"STATUS?": reply})
    with pytest.raises(DeviceError, match=why):
        laser.status()


def test_fields_where_ok_was_expected_is_a_device_error() -> None:
    laser, _ = _fake_laser({"LAMP OFF": b"STATE=STBY\r\n"})
    with pytest.raises(DeviceError, match="expected an ok reply"):
        laser.disarm()


def test_connect_refuses_a_laser_on_external_trigger() -> None:
    fake = FakeSerial(_healthy({"PRF?": b"PRF=10.0;TRIG=EXT\r\n"}))
    laser = OpotekLaser("fake://laser", timeout_s=SHORT_TIMEOUT_S, serial_factory=lambda *a, **k: fake)
    with pytest.raises(LaserFault, match="EXT"):
        laser.connect()
    assert fake.closed


def test_stop_refused_while_not_emitting_is_fine_but_while_emitting_is_loud() -> None:
    laser, fake = _fake_laser({})
    fake._respond = _healthy({"QS OFF": b"ERR 33 not emitting\r\n"})
    laser.stop_emission()
    fake._respond = _healthy({
        "QS OFF": b"ERR 34 shutter jammed\r\n",
        "STATUS?": b"STATE=EMIT;WL=750.0;PRF=10.0;ILK=1;FAULT=0;E=12.0\r\n",
    })
    with pytest.raises(LaserFault, match=r"STILL EMITTING.*shutter jammed"):
        laser.stop_emission()


def test_close_survives_a_dead_port() -> None:
    laser, fake = _fake_laser({})
    fake.fail_writes = True
    with pytest.raises(DeviceError, match="port failed"):
        laser.status()
    laser.close()
    assert fake.closed and not laser.connected


# ---------------------------------------------------------------------------------------------
# SerialTriggerBox against the simulated trigger box
# ---------------------------------------------------------------------------------------------


def test_sync_recovers_the_box_offset_exactly(trigger: SerialTriggerBox, sim_box: SimTriggerBox) -> None:
    assert trigger.offset_ns == sim_box.box_offset_us * 1000
    assert trigger.sync_rtt_ns == 0  # the virtual clock stands still during the sync


def test_pulses_are_stamped_on_the_host_clock(
    clock: SimClock,
    laser: OpotekLaser,
    trigger: SerialTriggerBox,
    pulses_seen: list[LaserPulse],
) -> None:
    laser.arm()
    laser.start_emission()
    clock.sleep_s(0.8)
    assert len(pulses_seen) == 8
    stamped = [trigger.next_pulse(1.0) for _ in pulses_seen]
    assert [(p.pulse_id, p.t_ns) for p in stamped] == [(p.pulse_id, p.t_ns) for p in pulses_seen]
    with pytest.raises(DeviceTimeout):
        trigger.next_pulse(0.05)
    assert trigger.malformed_lines == 0 and trigger.pulses_dropped == 0


def test_malformed_lines_are_counted_and_skipped(
    trigger: SerialTriggerBox, sim_box: SimTriggerBox, clock: SimClock
) -> None:
    sim_box.inject_line(b"P 1\r\n")
    sim_box.inject_line(b"\xff\xfe garbage\r\n")
    sim_box.inject_line(b"P x 12\r\n")
    sim_box.inject_line(b"B" * 200)  # overlong, however it is chunked, counts once
    sim_box.inject_line(b"B" * 100 + b"\r\n")
    sim_box.inject_line(b"\r\n")  # blank: not a line worth counting
    sim_box.on_pulse(LaserPulse(7, clock.now_ns()))
    pulse = trigger.next_pulse(1.0)
    assert (pulse.pulse_id, pulse.t_ns) == (7, clock.now_ns())
    assert trigger.malformed_lines == 4


def test_resync_while_pulses_stream_loses_none(
    clock: SimClock, laser: OpotekLaser, trigger: SerialTriggerBox, pulses_seen: list[LaserPulse]
) -> None:
    laser.arm()
    laser.start_emission()
    clock.sleep_s(0.3)
    assert trigger.sync_clock() == 123_456_000
    clock.sleep_s(0.2)
    assert [trigger.next_pulse(1.0).pulse_id for _ in range(5)] == [1, 2, 3, 4, 5]


def test_silent_trigger_box_fails_connect_with_a_timeout(clock: SimClock) -> None:
    fake = FakeSerial(lambda line: b"")
    box = SerialTriggerBox(
        "fake://box", clock.now_ns, serial_factory=lambda *a, **k: fake, sync_timeout_s=0.05
    )
    with pytest.raises(DeviceTimeout, match="SYNC"):
        box.connect()
    assert fake.closed
    with pytest.raises(DeviceError, match="not connected"):
        box.next_pulse(0.01)


def test_trigger_box_offset_uses_the_midpoint_of_the_shortest_round_trip() -> None:
    host_ns = iter([1_000, 3_000, 10_000, 10_400, 20_000, 26_000])  # trips of 2000, 400 and 6000 ns
    box_us = iter([b"T 1002\r\n", b"T 1010\r\n", b"T 1019\r\n"])
    fake = FakeSerial(lambda line: next(box_us) if line == "SYNC?" else b"")
    box = SerialTriggerBox(
        "fake://box", lambda: next(host_ns), serial_factory=lambda *a, **k: fake, sync_rounds=3
    )
    box.connect()
    try:
        assert box.sync_rtt_ns == 400
        assert box.offset_ns == 1_010_000 - 10_200
    finally:
        box.close()
