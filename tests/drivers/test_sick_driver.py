"""SICK LMS driver against the emulator: baud detection, streaming, recovery, shutdown."""

from __future__ import annotations

import errno
import json
import math
import socket
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import serial

from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver, open_port
from agent.ports import (
    DeviceNotFound,
    DriverError,
    LaserDriver,
    PermissionDeniedOnPort,
    ProtocolError,
)
from agent.types import BeamFlag, LaserScan, Odometry, Pose2
from agent.wire.sick_lms import (
    Command,
    Mode,
    Reply,
    Units,
    Variant,
    decode_measurements,
    decode_status,
    wire_time_s,
)
from agent.wire.sick_telegram import ACK, NAK, TelegramReader
from sim_agent.emulators.sick_lms import SickLmsEmulator, scan_period_s
from sim_agent.emulators.sick_lms_sensor_side import encode_reply

pytestmark = pytest.mark.timeout(30)

MOUNT = Pose2(0.12, 0.0, 0.0)
SPEEDUP = 20.0  # pacing for tests where the rate itself is not under test


class FakeRobot:
    """SimRobotPort double: a fixed 1° full-circle scan, range = 1 m + 1 cm per degree
    from -180°, no return around +45°, dazzle at -30°."""

    name = "pursuer/1"

    def __init__(self) -> None:
        deg = np.arange(-180, 180)
        self.ranges = 1.0 + 0.01 * (deg + 180)
        flags = np.zeros(360, np.uint8)
        flags[np.abs(deg - 45) <= 2] = BeamFlag.NO_RETURN
        flags[deg == -30] = BeamFlag.DAZZLE
        self._scan = LaserScan(0.0, -math.pi, math.radians(1.0), self.ranges, 8.0, flags)

    def command(self, v_mps: float, w_radps: float) -> None:
        pass

    def latest_odometry(self) -> Odometry:
        return Odometry(0.0, Pose2(0.0, 0.0, 0.0), 0.0, 0.0)

    def latest_scan(self) -> LaserScan | None:
        return self._scan

    def truth(self) -> Pose2:
        return Pose2(0.0, 0.0, 0.0)


def fast_config(port: str, **kw: object) -> SickLmsConfig:
    base = SickLmsConfig(
        port=port,
        mount=MOUNT,
        reply_timeout_s=0.25,
        settle_s=0.01,
        retry_delay_s=0.1,
        probe_tries=1,
        scan_timeout_s=0.5,
    )
    return replace(base, **kw)


@pytest.fixture
def make_emulator() -> Iterator[Callable[..., SickLmsEmulator]]:
    made: list[SickLmsEmulator] = []

    def make(**kw: object) -> SickLmsEmulator:
        kw.setdefault("speedup", SPEEDUP)
        emu = SickLmsEmulator(FakeRobot(), **kw)  # type: ignore[arg-type]
        made.append(emu)
        return emu

    yield make
    for emu in made:
        emu.stop()


@pytest.fixture
def make_driver() -> Iterator[Callable[..., SickLmsDriver]]:
    made: list[SickLmsDriver] = []

    def make(cfg: SickLmsConfig, **kw: Callable[[], float]) -> SickLmsDriver:
        d = SickLmsDriver(cfg, **kw)
        made.append(d)
        return d

    yield make
    for d in made:
        d.close()


def wait_for(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def collect(driver: SickLmsDriver, n: int, timeout_s: float = 5.0) -> list[LaserScan]:
    scans: list[LaserScan] = []
    deadline = time.monotonic() + timeout_s
    while len(scans) < n:
        assert time.monotonic() < deadline, f"only {len(scans)} of {n} scans"
        scans += driver.poll()
        time.sleep(0.005)
    return scans


def check_scan(scan: LaserScan, variant: Variant, unit_m: float) -> None:
    assert len(scan.ranges_m) == variant.values
    assert scan.angle_min_rad == pytest.approx(variant.angle_min_rad)
    assert scan.angle_increment_rad == pytest.approx(variant.increment_rad)
    assert scan.mount == MOUNT
    assert scan.flags is not None and not scan.ranges_m.flags.writeable
    deg = np.degrees(scan.bearings_rad)
    ahead = int(np.argmin(np.abs(deg)))
    assert scan.ranges_m[ahead] == pytest.approx(2.8, abs=unit_m)  # 1 m + 180 cm
    no_return = np.abs(deg - 45) <= 1.5
    assert (scan.flags[no_return] == BeamFlag.NO_RETURN).all()
    assert (scan.ranges_m[no_return] == scan.max_range_m).all()
    assert scan.flags[int(np.argmin(np.abs(deg + 30)))] == BeamFlag.DAZZLE
    ok = scan.flags == BeamFlag.OK
    expected = 1.0 + 0.01 * (deg[ok] + 180)
    # nearest 1° source beam: at most half a degree (5 mm of range) away
    np.testing.assert_allclose(scan.ranges_m[ok], expected, atol=0.005 + unit_m / 2 + 1e-9)


FULL_SEQUENCE = [
    Command.MODE,  # probe: "switch" to the rate probed
    Command.MODE,  # request mode
    Command.STATUS,
    Command.MODE,  # raise baud rate
    Command.STATUS,  # confirm at the new rate
    Command.VARIANT,
    Command.MODE,  # installation mode
    Command.READ_CONFIG,
    Command.WRITE_CONFIG,  # units cm -> mm
    Command.MODE,  # continuous output
]


# ---- the emulator on the wire --------------------------------------------------------------


def public_vectors(shared_dir: Path) -> dict[str, bytes]:
    doc = json.loads((shared_dir / "protocols" / "vectors_public.json").read_text())
    return {v["name"]: bytes.fromhex(v["hex"]) for v in doc["vectors"] if v["protocol"] == "sick_lms2xx"}


class RawHost:
    """A host that writes telegrams by hand and reads the emulator's raw answer bytes."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.sock = socket.create_connection(address, timeout=2.0)
        self.rx = bytearray()

    def ask(self, raw: bytes, n_units: int = 2, timeout_s: float = 2.0) -> bytes:
        """Send ``raw``; return the bytes received until ``n_units`` units (ACK/NAK or
        telegram) have arrived, framed by a fresh TelegramReader."""
        self.rx.clear()
        self.sock.sendall(raw)
        reader = TelegramReader({0x80})
        units = 0
        deadline = time.monotonic() + timeout_s
        while units < n_units:
            assert time.monotonic() < deadline, f"only {bytes(self.rx).hex()} in answer to {raw.hex()}"
            self.sock.settimeout(max(deadline - time.monotonic(), 0.01))
            try:
                chunk = self.sock.recv(4096)
            except TimeoutError:
                continue
            assert chunk, "emulator closed the connection"
            self.rx += chunk
            units += len(reader.feed(chunk))
        return bytes(self.rx)

    def close(self) -> None:
        self.sock.close()


def test_emulator_answers_the_public_telegrams_byte_for_byte(
    shared_dir: Path, make_emulator: Callable[..., SickLmsEmulator]
) -> None:
    """The public host telegrams, written by hand: ACK, then the exact reply telegram; a
    corrupted telegram gets a NAK and nothing else."""
    vec = public_vectors(shared_dir)
    emu = make_emulator(baud=9600)
    host = RawHost(emu.start_tcp())
    try:
        accepted = bytes((ACK,)) + vec["reply_A0_ok_synthetic"]  # 06 02 80 03 00 A0 00 10 16 0A
        assert host.ask(vec["baud_9600"]) == accepted  # names the current rate: a no-op
        status = host.ask(vec["status_request_0x31"])
        assert status[0] == ACK
        st = decode_status(TelegramReader().feed(status[1:])[0])
        assert (st.operating_mode, st.fov_deg, st.resolution_cdeg, st.units) == (Mode.REQUEST, 180, 50, 0)
        assert host.ask(vec["type_req"]) == bytes((ACK,)) + encode_reply(Reply.TYPE, b"LMS200;30106")
        for name, values in [
            ("variant_180_100", 181),
            ("variant_100_050", 201),
            ("variant_180deg_0p5deg", 361),
        ]:
            data = vec[name][5:9]  # angle and resolution words
            assert host.ask(vec[name]) == bytes((ACK,)) + encode_reply(Reply.VARIANT, b"\x01" + data), name
            scan = host.ask(vec["single_scan_req"])
            assert scan[0] == ACK
            tel = TelegramReader().feed(scan[1:])[0]
            assert len(decode_measurements(tel).values) == values, name
        config = host.ask(vec["config_req"])
        assert config[0] == ACK and config[1:5] == bytes.fromhex("02802400") and config[5] == Reply.CONFIG
        assert host.ask(vec["install_mode_SICK_LMS"]) == accepted
        assert emu.operating_mode == Mode.INSTALLATION
        corrupted = bytearray(vec["status_request_0x31"])
        corrupted[-1] ^= 0x01
        assert host.ask(bytes(corrupted), n_units=1) == bytes((NAK,))
        host.sock.settimeout(0.1)
        with pytest.raises(TimeoutError):  # and no reply telegram after the NAK
            host.sock.recv(4096)
        # start continuous output: the accepted reply, then 0xB0 telegrams, 361 values in cm
        answer = host.ask(vec["start_continuous_0x24"], n_units=4)
        assert answer.startswith(accepted)
        streamed = TelegramReader().feed(answer[len(accepted) :])
        assert len(streamed) >= 2 and {t.command for t in streamed} == {Reply.VALUES}
        scan0 = decode_measurements(streamed[0])
        assert len(scan0.values) == 361 and scan0.units is Units.CM and scan0.status == 0x10
        assert emu.streaming
    finally:
        host.close()


# ---- initialisation ------------------------------------------------------------------------


@pytest.mark.parametrize("start_baud", [9600, 19200, 38400, 500000])
def test_initialises_from_each_baud_rate_on_a_pty(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
    start_baud: int,
) -> None:
    emu = make_emulator(baud=start_baud)
    driver = make_driver(fast_config(emu.start_pty()))
    driver.wait_ready(10.0)
    assert isinstance(driver, LaserDriver)
    assert driver.fault is None and driver.baud == 38400
    assert (emu.baud, emu.streaming, emu.units) == (38400, True, Units.MM)
    assert emu.variant == Variant(180, 50)
    # probes at the wrong rates went unheard; the first heard telegram was the right probe
    expected = list(FULL_SEQUENCE)
    if start_baud == 38400:
        del expected[3:5]
    assert list(emu.commands) == expected
    check_scan(collect(driver, 2)[-1], Variant(180, 50), 0.001)


def test_initialises_over_tcp_and_to_500k_in_cm(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    emu = make_emulator(baud=19200)
    emu.start_tcp()
    cfg = fast_config(emu.url, baud=500000, fov_deg=100, resolution_deg=0.25, units=Units.CM)
    driver = make_driver(cfg)
    driver.wait_ready(10.0)
    assert (emu.baud, emu.variant, emu.units) == (500000, Variant(100, 25), Units.CM)
    # factory units are cm already: no configuration write
    assert Command.WRITE_CONFIG not in emu.commands
    check_scan(collect(driver, 2)[-1], Variant(100, 25), 0.01)


def test_finds_a_sensor_left_streaming(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    emu = make_emulator(baud=9600, streaming=True)
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url, fov_deg=180, resolution_deg=1.0))
    driver.wait_ready(10.0)
    check_scan(collect(driver, 3)[-1], Variant(180, 100), 0.001)


def test_wrong_password_is_a_protocol_error(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    emu = make_emulator(baud=38400)
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url, password=b"NOT_SICK"))
    wait_for(lambda: "installation mode" in (driver.fault or ""))
    with pytest.raises(ProtocolError, match="wrong password"):
        driver.wait_ready(0.05)
    assert driver.poll() == []


def test_silent_port_reports_no_answer(
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        host, port = server.getsockname()
        driver = make_driver(fast_config(f"socket://{host}:{port}"))
        wait_for(lambda: "no answer" in (driver.fault or ""))
        with pytest.raises(DriverError, match="at 38400, 9600, 19200, 500000 baud"):
            driver.wait_ready(0.05)


# ---- streaming -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("resolution_deg", "speedup", "n_scans"), [(1.0, 1.0, 9), (0.5, 1.0, 9), (0.5, 10.0, 60)]
)
def test_scans_arrive_at_the_rate_the_line_allows(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
    resolution_deg: float,
    speedup: float,
    n_scans: int,
) -> None:
    """38400 baud: 10.3 scans/s at 1°, 5.2 at 0.5°, in real time and (emulator time, as
    the sim's clock counts it) when the emulator runs ten times faster."""
    emu = make_emulator(baud=38400, speedup=speedup)
    emu.start_tcp()
    cfg = fast_config(emu.url, resolution_deg=resolution_deg, units=Units.CM, queue_size=100)

    def clock() -> float:
        return time.monotonic() * speedup

    driver = make_driver(cfg, clock=clock)
    driver.wait_ready(5.0)
    # the protocol notes' figures: 372 / 732 bytes per scan, 3840 bytes/s at 38400 baud
    telegram_bytes = {1.0: 372, 0.5: 732}[resolution_deg]
    expected_hz = 3840 / telegram_bytes
    assert 1.0 / scan_period_s(cfg.variant, 38400) == pytest.approx(expected_hz)
    scans = collect(driver, n_scans, timeout_s=4.0)
    stamps = np.array([s.stamp_s for s in scans])
    assert (np.diff(stamps) > 0).all()
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert rate == pytest.approx(expected_hz, rel=0.05), f"{rate:.2f} scans/s, {emu.scans_sent} sent"
    assert stamps[-1] <= clock()
    assert driver.stats().dropped_scans == 0


def test_scans_read_together_keep_their_own_stamps(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    """A late reader thread gets several telegrams in one read: each scan is still stamped
    one telegram's line time after the previous one, not all with the read's time."""
    speedup = 50.0
    emu = make_emulator(baud=38400, speedup=speedup)
    emu.start_tcp()

    def late_clock() -> float:
        time.sleep(0.01)  # the reader thread is slow: ~5 telegrams pile up per read
        return time.monotonic() * speedup  # the emulator's time, as the sim's clock is

    cfg = fast_config(emu.url, resolution_deg=1.0, queue_size=1000, reply_timeout_s=0.5)
    driver = make_driver(cfg, clock=late_clock)
    driver.wait_ready(10.0)
    scans = collect(driver, 60, timeout_s=10.0)
    gaps = np.diff([s.stamp_s for s in scans])
    line_s = wire_time_s(372, 38400)  # 181 values: the line, not the mirror, sets the pace
    assert (gaps > 0).all()
    assert statistics.median(gaps) == pytest.approx(line_s, rel=0.1)


# ---- recovery ------------------------------------------------------------------------------


def test_recovers_from_power_cycle_mid_scan_via_power_up_telegram(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    emu = make_emulator(baud=38400)  # powers up at the operating rate: its 0x90 is heard
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url, queue_size=1000))
    driver.wait_ready(5.0)
    polled = len(collect(driver, 3))
    before = driver.stats()
    emu.restart(mid_scan=True)
    wait_for(lambda: driver.stats().initialisations >= 2)
    # the half telegram reached the driver and was dropped, not decoded
    after = driver.stats()
    assert after.framing_errors + after.crc_errors > before.framing_errors + before.crc_errors
    driver.wait_ready(5.0)
    ready_at = driver.stats().scans
    wait_for(lambda: driver.stats().scans >= ready_at + 3)
    scans = driver.poll()
    stats = driver.stats()
    assert emu.power_ups == 2 and emu.streaming
    # every scan received, before and after the power cycle, reaches the agent
    assert polled + len(scans) == stats.scans and stats.dropped_scans == 0
    assert stats.decode_errors == 0
    check_scan(scans[-1], Variant(180, 50), 0.001)


def test_recovers_from_power_cycle_back_to_9600(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    emu = make_emulator(baud=9600)
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url))
    driver.wait_ready(5.0)
    polled = len(collect(driver, 2))
    wait_for(lambda: driver.stats().scans >= polled + 2)  # not polled yet
    emu.restart(mid_scan=True)
    assert emu.baud == 9600
    wait_for(lambda: driver.fault is not None)
    assert "no scan" in (driver.fault or "")
    # scans received before the fault stay queued for the agent
    waiting = driver.poll()
    assert len(waiting) >= 2 and polled + len(waiting) == driver.stats().scans
    driver.wait_ready(5.0)
    assert emu.baud == 38400 and emu.streaming
    collect(driver, 2)


def test_recovers_from_a_lost_link(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    emu = make_emulator(baud=38400)
    _, port = emu.start_tcp()
    driver = make_driver(fast_config(emu.url))
    driver.wait_ready(5.0)
    collect(driver, 2)
    emu.stop()  # server gone: reconnects fail until it is back
    wait_for(lambda: "lost" in (driver.fault or ""))
    wait_for(lambda: "retrying" in (driver.fault or ""))  # reconnects are refused
    assert "no LMS port" in (driver.fault or "")
    emu.start_tcp(port=port)
    driver.wait_ready(5.0)
    collect(driver, 2)
    emu.drop_link()
    wait_for(lambda: driver.fault is not None)
    driver.wait_ready(5.0)
    collect(driver, 2)
    assert driver.stats().initialisations >= 3


def test_recovers_when_the_sensor_stops_answering(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[..., SickLmsDriver],
) -> None:
    emu = make_emulator(baud=38400)
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url))
    driver.wait_ready(5.0)
    wait_for(lambda: driver.stats().scans >= 2)  # not polled yet
    emu.set_silent(True)
    wait_for(lambda: "no scan from the LMS" in (driver.fault or ""), timeout_s=5.0)
    wait_for(lambda: "no answer from the LMS" in (driver.fault or ""), timeout_s=5.0)
    assert not driver.streaming and driver.baud == 38400
    with pytest.raises(DriverError, match="check power, cable"):
        driver.wait_ready(0.05)
    # what arrived before the sensor went quiet is still delivered
    waiting = driver.poll()
    assert len(waiting) >= 2 and len(waiting) == driver.stats().scans
    check_scan(waiting[-1], Variant(180, 50), 0.001)
    emu.set_silent(False)
    driver.wait_ready(5.0)
    collect(driver, 2)


# ---- shutdown and errors -------------------------------------------------------------------


def test_close_leaves_the_sensor_out_of_continuous_mode(
    make_emulator: Callable[..., SickLmsEmulator],
) -> None:
    emu = make_emulator(baud=38400)
    emu.start_tcp()
    driver = SickLmsDriver(fast_config(emu.url))
    driver.wait_ready(5.0)
    collect(driver, 2)
    driver.close()
    assert emu.operating_mode == Mode.REQUEST and not emu.streaming
    assert driver.fault == "closed" and not driver.streaming
    driver.close()  # idempotent
    # no thread left behind
    assert not [t for t in threading.enumerate() if t.name.startswith("sick-lms")]


def test_open_errors_are_typed(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(DeviceNotFound):
        SickLmsDriver(fast_config("/dev/does-not-exist-lms"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free_port = s.getsockname()[1]
    with pytest.raises(DeviceNotFound):
        open_port(f"socket://127.0.0.1:{free_port}")

    def denied(*_a: object, **_k: object) -> None:
        raise serial.SerialException(errno.EACCES, "could not open port /dev/ttyS0")

    monkeypatch.setattr(serial, "serial_for_url", denied)
    with pytest.raises(PermissionDeniedOnPort, match="dialout"):
        open_port("/dev/ttyS0")


@pytest.mark.parametrize(
    "kw",
    [
        {"baud": 115200},
        {"fov_deg": 180, "resolution_deg": 0.25},
        {"fov_deg": 90},
        {"measuring_mode": 0x3F},
        {"password": b"short"},
    ],
)
def test_config_validation(kw: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        SickLmsConfig(port="loop://", **kw)  # type: ignore[arg-type]
