"""SICK LMS driver against the emulator: baud detection, streaming, recovery, shutdown."""

from __future__ import annotations

import errno
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace

import numpy as np
import pytest
import serial

from agent.core.types import BeamFlag, LaserScan, Odometry, Pose2
from agent.drivers.base import (
    DeviceNotFound,
    DriverError,
    LaserDriver,
    PermissionDeniedOnPort,
    ProtocolError,
)
from agent.drivers.sick_lms import (
    Command,
    Mode,
    SickLmsConfig,
    SickLmsDriver,
    Units,
    Variant,
    open_port,
)
from sim_agent.sick_emulator import SickLmsEmulator, scan_period_s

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
def make_driver() -> Iterator[Callable[[SickLmsConfig], SickLmsDriver]]:
    made: list[SickLmsDriver] = []

    def make(cfg: SickLmsConfig) -> SickLmsDriver:
        d = SickLmsDriver(cfg)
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


# ---- initialisation ------------------------------------------------------------------------


@pytest.mark.parametrize("start_baud", [9600, 19200, 38400, 500000])
def test_initialises_from_each_baud_rate_on_a_pty(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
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
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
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
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
) -> None:
    emu = make_emulator(baud=9600, streaming=True)
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url, fov_deg=180, resolution_deg=1.0))
    driver.wait_ready(10.0)
    check_scan(collect(driver, 3)[-1], Variant(180, 100), 0.001)


def test_wrong_password_is_a_protocol_error(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
) -> None:
    emu = make_emulator(baud=38400)
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url, password=b"NOT_SICK"))
    wait_for(lambda: "installation mode" in (driver.fault or ""))
    with pytest.raises(ProtocolError, match="wrong password"):
        driver.wait_ready(0.05)
    assert driver.poll() == []


def test_silent_port_reports_no_answer(
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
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


@pytest.mark.parametrize("resolution_deg", [1.0, 0.5])
def test_scans_arrive_at_the_rate_the_line_allows(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
    resolution_deg: float,
) -> None:
    emu = make_emulator(baud=38400, speedup=1.0)
    emu.start_tcp()
    cfg = fast_config(emu.url, resolution_deg=resolution_deg, units=Units.CM)
    driver = make_driver(cfg)
    driver.wait_ready(5.0)
    variant = cfg.variant
    expected_hz = 1.0 / scan_period_s(variant, 38400)  # 10.3 Hz at 1°, 5.2 Hz at 0.5°
    scans = collect(driver, 9, timeout_s=4.0)
    stamps = np.array([s.stamp_s for s in scans])
    assert (np.diff(stamps) > 0).all()
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert rate == pytest.approx(expected_hz, rel=0.08)
    assert stamps[-1] <= time.monotonic()
    assert driver.stats().dropped_scans == 0


# ---- recovery ------------------------------------------------------------------------------


def test_recovers_from_power_cycle_mid_scan_via_power_up_telegram(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
) -> None:
    emu = make_emulator(baud=38400)  # powers up at the operating rate: its 0x90 is heard
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url, queue_size=1000))
    driver.wait_ready(5.0)
    polled = len(collect(driver, 3))
    emu.restart(mid_scan=True)
    wait_for(lambda: driver.stats().initialisations >= 2)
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
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
) -> None:
    emu = make_emulator(baud=9600)
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url))
    driver.wait_ready(5.0)
    collect(driver, 2)
    emu.restart(mid_scan=True)
    assert emu.baud == 9600
    wait_for(lambda: driver.fault is not None)
    assert "no scan" in (driver.fault or "")
    # scans received before the fault stay queued for the agent
    driver.wait_ready(5.0)
    assert emu.baud == 38400 and emu.streaming
    collect(driver, 2)


def test_recovers_from_a_lost_link(
    make_emulator: Callable[..., SickLmsEmulator],
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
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
    make_driver: Callable[[SickLmsConfig], SickLmsDriver],
) -> None:
    emu = make_emulator(baud=38400)
    emu.start_tcp()
    driver = make_driver(fast_config(emu.url))
    driver.wait_ready(5.0)
    emu.set_silent(True)
    wait_for(lambda: "no answer from the LMS" in (driver.fault or ""), timeout_s=5.0)
    assert not driver.streaming and driver.poll() is not None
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
