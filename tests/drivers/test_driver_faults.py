"""The drivers' fault handling (issue 17): a stale laser is a fault at once, the readers
resynchronise after garbage and stay linear on noise, P2OS frames must fit their type.

Byte-exact against the emulators where there is one (SICK LMS, P2OS / MobileSim); the PTZ
replies are the public vectors' (there is no PTZ emulator).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import agent.wire.sick_telegram as sick_telegram
from agent.config import load_config
from agent.core.state import build_context, initial_state
from agent.drivers.p2os import MobileSimLaser, P2osBase
from agent.drivers.ptz_units import Vcc4Ptz, ViscaPtz
from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver
from agent.maps.grid import OCCUPIED, OccupancyGrid
from agent.navigation.safety import gate
from agent.runtime import AgentRunner
from agent.types import Odometry, Pose2, RobotId, Role
from agent.wire.p2os import Cmd, PacketReader, build_packet, checksum, command
from agent.wire.p2os_sip import SIP_FIXED_BYTES, Sip, robot_packet_fits
from agent.wire.sick_lms import Units
from agent.wire.sick_telegram import STX, TelegramReader, crc16
from sim_agent.emulators.p2os import P2osEmulator
from sim_agent.emulators.p2os_robot_side import decode_command, encode_sim_laser, encode_sip
from sim_agent.emulators.sick_lms import SickLmsEmulator
from sim_agent.emulators.sick_lms_sensor_side import encode_measurements, encode_ranges
from tests.drivers.test_p2os_driver import KinematicPort, fast_config, wait_until
from tests.drivers.test_sick_driver import SPEEDUP, FakeRobot

ME = RobotId(Role.PURSUER, 1)


# ---- stale laser ---------------------------------------------------------------------------


def sick_config(url: str) -> SickLmsConfig:
    # scan_timeout_s long: the stale fault must come from the staleness, not the re-initialisation
    return SickLmsConfig(port=url, reply_timeout_s=0.25, settle_s=0.01, retry_delay_s=0.1,
                         probe_tries=1, scan_timeout_s=3.0)


def test_the_scan_period_sets_the_stale_limit_on_slow_lines() -> None:
    assert SickLmsConfig(port="loop://", baud=500000).stale_s == pytest.approx(0.3)
    assert SickLmsConfig(port="loop://", baud=38400).stale_s == pytest.approx(0.3)  # 0.19 s a scan
    slow = SickLmsConfig(port="loop://", baud=9600)  # 361 values: 732 bytes, 0.76 s on the line
    assert slow.scan_period_s == pytest.approx(0.7625) and slow.stale_s == pytest.approx(1.5 * 0.7625)


def test_a_silent_lms_is_a_stale_fault_within_the_limit() -> None:
    emu = SickLmsEmulator(FakeRobot(), baud=38400, speedup=SPEEDUP)
    emu.start_tcp()
    driver = SickLmsDriver(sick_config(emu.url))
    try:
        driver.wait_ready(5.0)
        assert wait_until(lambda: driver.stats().scans >= 3)
        assert driver.fault is None
        emu.set_silent(True)
        t0 = time.monotonic()
        assert wait_until(lambda: "stale laser" in (driver.fault or ""), timeout_s=2.0)
        # the newest scan came at most one (sped-up) scan period before the silence
        assert time.monotonic() - t0 < 0.3 + 0.15
        assert driver.streaming  # not yet re-initialising: the reader thread waits scan_timeout_s
        emu.set_silent(False)
        assert wait_until(lambda: driver.fault is None, timeout_s=2.0)
    finally:
        driver.close()
        emu.stop()


class RecordingBase:
    """A parked base that records the commands the runner sends."""

    fault = None

    def __init__(self) -> None:
        self.commands: list[tuple[float, float]] = []

    def command_velocity(self, v_mps: float, w_radps: float) -> None:
        self.commands.append((v_mps, w_radps))

    def stop(self) -> None:
        return None

    def poll(self) -> list[Odometry]:
        return [Odometry(time.monotonic(), Pose2(0.0, 0.0, 0.0), 0.0, 0.0)]

    def close(self) -> None:
        return None


class NoBus:
    def publish(self, msg: object) -> None:
        return None

    def drain(self):  # type: ignore[no-untyped-def]
        from agent.ports import Inbox

        return Inbox()

    def close(self) -> None:
        return None


@pytest.mark.timeout(60)
def test_the_runner_stops_the_robot_on_a_stale_laser() -> None:
    from agent.clock import MonotonicClock

    data = np.zeros((120, 120), dtype=np.int8)
    data[[0, -1], :] = OCCUPIED
    data[:, [0, -1]] = OCCUPIED
    grid = OccupancyGrid(data, 0.05, 0.0, 0.0, name="box")
    cfg = load_config(None, game={"map": "corridor"})
    emu = SickLmsEmulator(FakeRobot(), baud=38400, speedup=SPEEDUP)
    emu.start_tcp()
    laser = SickLmsDriver(sick_config(emu.url))
    clock = MonotonicClock()
    base = RecordingBase()
    ctx = build_context(ME, cfg, grid, Pose2(3.0, 3.0, 0.0), "truth")
    runner = AgentRunner(initial_state(ctx), base, laser, None, NoBus(), clock=clock)
    try:
        laser.wait_ready(5.0)
        out = runner.tick(clock.now())
        assert not any("laser" in text for _, text in out.log)
        emu.set_silent(True)
        time.sleep(0.5)
        out = runner.tick(clock.now())
        assert any("driver fault: laser: stale laser" in text for _, text in out.log)
        assert out.command == (0.0, 0.0) and base.commands[-1] == (0.0, 0.0)
    finally:
        runner.close()
        emu.stop()


def test_the_gate_stops_on_faults_whatever_the_clearance() -> None:
    limits = load_config(None).robot
    kw = dict(pose=Pose2(0.0, 0.0, 0.0), me=ME, peers=[], front_clearance_m=5.0, limits=limits)
    assert gate(0.5, 0.2, faults=True, **kw) == (0.0, 0.0)  # type: ignore[arg-type]
    assert gate(0.5, 0.2, faults=False, **kw)[0] > 0.0  # type: ignore[arg-type]


def test_mobilesim_laser_without_scans_is_stale_while_the_base_is_fine() -> None:
    robot = KinematicPort(np.full(361, 3.0))
    emulator = P2osEmulator(robot, sip_period_s=0.05, watchdog_s=0.5)
    with emulator as emu, P2osBase.open(fast_config(emu.url)) as b:
        laser = MobileSimLaser(b.connection)
        assert wait_until(lambda: laser.poll() != [] and laser.fault is None)
        b.connection.send(command(Cmd.SIM_LRF_ENABLE, 0))  # the simulator stops the laser
        assert wait_until(lambda: "stale laser" in (laser.fault or ""), timeout_s=2.0)
        assert b.fault is None  # the session is up: only the laser is stale
        b.connection.send(command(Cmd.SIM_LRF_ENABLE, 1))
        assert wait_until(lambda: laser.fault is None, timeout_s=2.0)
        laser.close()


# ---- SICK reader: CRC by prefix hash, linear on noise ------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=1, max_size=1500), st.lists(st.integers(1, 400), min_size=1, max_size=8),
       st.data())
def test_window_crc_equals_the_crc_of_the_window(data: bytes, chunks: list[int], draw: st.DataObject) -> None:
    from array import array

    prefix = array("H", (draw.draw(st.integers(0, 0xFFFF)),))
    pos = 0
    for n in chunks * (len(data) // sum(chunks) + 1):
        sick_telegram._extend_prefix(prefix, data[pos : pos + n])
        pos += n
        if pos >= len(data):
            break
    start = draw.draw(st.integers(0, len(data) - 1))
    stop = draw.draw(st.integers(start + 1, min(len(data), start + sick_telegram.MAX_LEN + 4)))
    assert sick_telegram._window_crc(prefix, bytearray(data), start, stop) == crc16(data[start:stop])


@pytest.mark.parametrize("chunk", [1, 7, 4096])
@pytest.mark.parametrize("addresses", [None, {0x80}])
def test_stx_noise_needs_no_crc_loop_and_hides_no_telegram(
    monkeypatch: pytest.MonkeyPatch, chunk: int, addresses: set[int] | None
) -> None:
    """Every byte of a run of 0x02 starts a plausible candidate (LEN 0x0202); its CRC used to be
    a Python loop over 518 bytes per byte of noise. Now no per-candidate CRC loop runs."""
    scan = encode_measurements(encode_ranges(np.linspace(0.5, 4.0, 181), Units.MM), Units.MM)
    stream = bytes([STX]) * 3000 + scan + bytes([STX]) * 1000 + scan
    monkeypatch.setattr(sick_telegram, "crc16", lambda _data: pytest.fail("crc16 loop in the reader"))
    reader = TelegramReader(addresses)
    got = []
    for i in range(0, len(stream), chunk):
        got += reader.feed(stream[i : i + chunk])
    got += reader.feed(bytes(1000))  # the last noise candidates complete and fail
    assert [t.command for t in got if t.address is not None] == [0xB0, 0xB0]
    assert reader.buffered < 1000


def noise_cost_us_per_byte(noise: bytes, total: int = 65536, chunk: int = 65536) -> float:
    """CPU µs per byte the SICK reader spends on ``noise`` fed ``chunk`` bytes at a time."""
    reader = TelegramReader({0x80})
    data = (noise * (chunk // len(noise) + 1))[:chunk]
    t0 = time.process_time()
    for _ in range(max(1, total // chunk)):
        reader.feed(data)
    return (time.process_time() - t0) / (max(1, total // chunk) * chunk) * 1e6


# ---- P2OS: frames fit their type; -32768 ---------------------------------------------------------


def sip_packet(k: int = 0) -> bytes:
    """A SIP as the emulator encodes it (moving, two sonars, a tail up to fault_flags)."""
    sip = Sip(0x33, x_raw=(100 + 7 * k) & 0x7FFF, y_raw=(50 + 3 * k) & 0x7FFF, theta_raw=k % 360,
              left_raw=120, right_raw=118, battery_dv=125, sonars=((0, 1000 + k % 700), (7, 500)),
              grip_state=0, anport=1, analog_raw=128, digin=0x3C, digout=0, battery_x10=125,
              charge_state=0, rot_vel_x10=0, fault_flags=0)
    return build_packet(encode_sip(sip))


def checksums(payloads: np.ndarray) -> np.ndarray:
    """P2OS checksums of equal-length payloads (rows), vectorised."""
    p = payloads.astype(np.int64)
    n = p.shape[1]
    c = ((p[:, 0 : n - 1 : 2] << 8) | p[:, 1:n:2]).sum(axis=1) & 0xFFFF
    return c ^ p[:, -1] if n & 1 else c


def bogus_cases(drop: int) -> list[bytes]:
    """SIPs (the X counter varied) that, with byte ``drop`` lost, make a frame ending on the next
    packet's FA whose checksum matches: what a 16-bit checksum lets through."""
    base = np.frombuffer(sip_packet(), dtype=np.uint8)
    v = np.arange(65536)
    pkts = np.repeat(base[None, :], len(v), axis=0)
    pkts[:, 4], pkts[:, 5] = v & 0xFF, v >> 8  # XPOS, the payload's first field
    ck = checksums(pkts[:, 3:-2])
    pkts[:, -2], pkts[:, -1] = ck >> 8, ck & 0xFF
    bogus = np.concatenate([pkts[:, 3:drop], pkts[:, drop + 1 : -1]], axis=1)
    ok = checksums(bogus) == ((pkts[:, -1].astype(np.int64) << 8) | 0xFA)
    return [bytes(pkts[i]) for i in np.flatnonzero(ok)]


@pytest.mark.parametrize("drop", [10, 16, 29, 36])  # before and after the sonar count (offset 22)
def test_a_frame_a_dropped_byte_made_does_not_swallow_the_next_packet(drop: int) -> None:
    """Drop one byte of a SIP: the frame then ends on the next packet's first byte, and about 1
    in 65536 such frames passes the checksum. The next SIP (and the one after) must survive; a
    frame whose sonar count the drop moved is refused by its layout."""
    following, last = sip_packet(1), sip_packet(2)
    cases = bogus_cases(drop)
    assert cases, "no SIP whose cut frame passes the checksum"
    for a in cases[:3]:
        cut = a[:drop] + a[drop + 1 :]
        frame = cut + following[:1]
        assert checksum(frame[3:-2]) == (frame[-2] << 8 | frame[-1])  # the threat is real
        stream = cut + following + last
        for bytewise in (False, True):
            reader = PacketReader(robot_packet_fits)
            if bytewise:
                got = [p for k in range(len(stream)) for p in reader.feed(stream[k : k + 1])]
            else:
                got = reader.feed(stream)
            assert got[-2:] == [following[3:-2], last[3:-2]]
            if drop < 3 + SIP_FIXED_BYTES:  # the sonar count moved: the layout check refuses it
                assert len(got) == 2 and reader.bad_layout == 1


def test_every_emulator_packet_fits_its_type() -> None:
    assert all(robot_packet_fits(sip_packet(k)[3:-2]) for k in range(50))
    for extended in (False, True):
        for chunk in encode_sim_laser(list(range(1000, 1361)), extended=extended):
            assert robot_packet_fits(chunk)
            assert not robot_packet_fits(chunk + b"\x00\x00\x00")
    assert robot_packet_fits(b"\x00") and not robot_packet_fits(b"\x00\xfa")
    assert robot_packet_fits(b"\xb0anything")  # SERAUX: any length


def test_minus_32768_goes_out_as_the_wire_allows() -> None:
    raw = command(Cmd.VEL, -32768)
    assert raw[3:7] == bytes((Cmd.VEL, 0x1B, 0x00, 0x80))  # magnitude 32768, negative type
    (payload,) = PacketReader().feed(raw)
    assert decode_command(payload).value == -32768
    assert command(Cmd.VEL, -40000) == raw and command(Cmd.VEL, 40000) == command(Cmd.VEL, 32767)


# ---- PTZ readers resynchronise after garbage ---------------------------------------------------


def visca_position_reply(shared_dir: Path) -> bytes:
    doc = json.loads((shared_dir / "protocols" / "vectors_public.json").read_text())
    (v,) = [v for v in doc["vectors"] if v["name"] == "pantilt_position_inquiry"]
    return bytes.fromhex(v["decoded"]["example_reply_hex"])


@pytest.mark.parametrize("garbage", [b"\x00", b"\x85", b"\x90", b"\x90\x50", b"\xff\x90", bytes(30)])
def test_visca_reply_after_garbage_is_read(shared_dir: Path, garbage: bytes) -> None:
    reply = visca_position_reply(shared_dir)
    clean = ViscaPtz().feed(reply)
    assert [k for k, _ in clean] == ["pan", "tilt"]
    unit = ViscaPtz()
    assert unit.feed(garbage + reply) == clean
    # split across reads, the garbage in the first
    assert unit.feed(garbage + reply[:4]) == [] and unit.feed(reply[4:]) == clean


VCC4_PAN_TILT = b"\xfe\x30\x30\x30\x30" + b"8000" + b"8000" + b"\xef"


@pytest.mark.parametrize("garbage", [b"\xfe", b"\x00", b"\xfe\x30\x30", b"\xef\xfe"])
def test_vcc4_reply_after_garbage_is_read(garbage: bytes) -> None:
    clean = Vcc4Ptz().feed(VCC4_PAN_TILT)
    assert [k for k, _ in clean] == ["pan", "tilt"] and math.isclose(clean[0][1], 0.0, abs_tol=1e-9)
    unit = Vcc4Ptz()
    assert unit.feed(garbage + VCC4_PAN_TILT) == clean
    assert unit.feed(garbage) == [] and unit.feed(VCC4_PAN_TILT) == clean


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_ptz_readers_find_a_reply_after_any_garbage(garbage: bytes) -> None:
    """Garbage that does not end in a reply's terminator (which would end it) never hides the reply
    that follows."""
    reply = bytes.fromhex("90500f0d0f080000030cff")
    garbage_v = garbage.replace(b"\xff", b"")
    assert ViscaPtz().feed(garbage_v + reply)[-2:] == ViscaPtz().feed(reply)
    garbage_c = garbage.replace(b"\xef", b"")
    assert Vcc4Ptz().feed(garbage_c + VCC4_PAN_TILT)[-2:] == Vcc4Ptz().feed(VCC4_PAN_TILT)



@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=40), max_size=12))
def test_ptz_readers_never_raise_and_stay_bounded(chunks: list[bytes]) -> None:
    for unit in (ViscaPtz(), Vcc4Ptz()):
        for chunk in chunks:
            unit.feed(chunk)
            assert len(unit._rx) < 16


if __name__ == "__main__":  # the measurement of the report: python -m tests.drivers.test_driver_faults
    for name, noise in (("0x02", b"\x02"), ("02 80 01", b"\x02\x80\x01"), ("random", bytes(range(256)))):
        for chunk in (65536, 64):
            cost = noise_cost_us_per_byte(noise, 65536, chunk)
            print(f"{name:9s} reads of {chunk:5d} B: {cost:7.2f} µs CPU/byte")
