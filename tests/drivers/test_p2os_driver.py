"""The P2OS driver against the P2OS emulator, over TCP on 127.0.0.1 and over a pty.

Every network test uses loopback only, bounded waits and a timeout. Periods are shortened via
config (SIPs every 50 ms, keep-alive 0.1 s) to keep the suite fast.
"""

from __future__ import annotations

import errno
import itertools
import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

import numpy as np
import pytest
import serial

from agent.drivers.p2os import MobileSimLaser, P2osBase, close_on_signals
from agent.drivers.p2os_link import P2osConfig
from agent.ports import (
    BaseDriver,
    DeviceNotFound,
    LaserDriver,
    PermissionDeniedOnPort,
    ProtocolError,
)
from agent.types import BeamFlag, LaserScan, Odometry, Pose2, wrap_angle
from agent.wire.p2os import Cmd, PacketReader, RobotIdentity, build_packet, command
from agent.wire.p2os_sip import decode_sip
from sim_agent.emulators.p2os import P2osEmulator
from sim_agent.emulators.p2os_robot_side import encode_sync2

pytestmark = pytest.mark.timeout(30)

T = TypeVar("T")


class KinematicPort:
    """Test double for SimRobotPort: an ideal unicycle that follows commands at once."""

    name = "pursuer/1"

    def __init__(self, scan_ranges_m: np.ndarray | None = None) -> None:
        self._lock = threading.Lock()
        self._t = time.monotonic()
        self._pose = Pose2(0.0, 0.0, 0.0)
        self._v = self._w = 0.0
        self.commands: list[tuple[float, float]] = []
        self.truth_offset = Pose2(2.0, -1.0, 0.5)
        self.scan_ranges_m = scan_ranges_m
        self.stalled = False

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        p = self._pose
        self._pose = Pose2(
            p.x_m + self._v * dt * math.cos(p.theta_rad),
            p.y_m + self._v * dt * math.sin(p.theta_rad),
            p.theta_rad + self._w * dt,
        )

    def command(self, v_mps: float, w_radps: float) -> None:
        with self._lock:
            self._advance()
            self._v, self._w = v_mps, w_radps
            self.commands.append((v_mps, w_radps))

    @property
    def last_command(self) -> tuple[float, float] | None:
        with self._lock:
            return self.commands[-1] if self.commands else None

    def latest_odometry(self) -> Odometry:
        with self._lock:
            self._advance()
            return Odometry(
                self._t, self._pose, self._v, self._w, stalled=self.stalled, battery_v=12.7
            )

    def latest_scan(self) -> LaserScan | None:
        if self.scan_ranges_m is None:
            return None
        stamp = math.floor(time.monotonic() * 10.0) / 10.0
        inc = math.radians(0.5)
        return LaserScan(stamp, -math.pi / 2, inc, self.scan_ranges_m, max_range_m=8.0)

    def truth(self) -> Pose2:
        with self._lock:
            self._advance()
            return self.truth_offset.compose(self._pose)


class FastForwardPort(KinematicPort):
    """A KinematicPort on a simulated clock: each SIP cycle (one ``latest_odometry`` call by
    the emulator) advances the robot by ``step_s`` of robot time, the truth query does not.

    Long drives (tens of metres, several 15-bit wraps) then take seconds, and every SIP-to-SIP
    step is exactly ``v * step_s`` whatever the machine's scheduling jitter.
    """

    def __init__(self, step_s: float) -> None:
        super().__init__()
        self.step_s = step_s
        self.heading_travelled_rad = 0.0
        self.path_m = 0.0

    def _advance(self) -> None:
        pass  # time only moves with the SIP cycle

    @property
    def pose(self) -> Pose2:
        with self._lock:
            return self._pose

    def latest_odometry(self) -> Odometry:
        with self._lock:
            p, dt = self._pose, self.step_s
            self._pose = Pose2(
                p.x_m + self._v * dt * math.cos(p.theta_rad),
                p.y_m + self._v * dt * math.sin(p.theta_rad),
                p.theta_rad + self._w * dt,
            )
            self.heading_travelled_rad += self._w * dt
            self.path_m += abs(self._v) * dt
            return Odometry(self._t, self._pose, self._v, self._w, battery_v=12.7)


def wait_until(predicate: Callable[[], object], timeout_s: float = 5.0) -> bool:
    """Poll ``predicate`` every 20 ms until it is truthy or the timeout passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


def gather(poll: Callable[[], list[T]], into: list[T]) -> bool:
    """Append what ``poll`` returns to ``into``; True once anything has been gathered."""
    into.extend(poll())
    return bool(into)


def fast_config(url: str, **overrides: object) -> P2osConfig:
    values: dict[str, object] = dict(
        keepalive_s=0.1,
        link_timeout_s=0.5,
        sync_timeout_s=0.3,
        sync_attempts=3,
        reconnect_min_s=0.05,
        reconnect_max_s=0.2,
    )
    values.update(overrides)
    return P2osConfig(url, **values)  # type: ignore[arg-type]


@pytest.fixture
def robot() -> KinematicPort:
    return KinematicPort()


@pytest.fixture
def emulator(robot: KinematicPort) -> Iterator[P2osEmulator]:
    with P2osEmulator(robot, sip_period_s=0.05, watchdog_s=0.5, name="robot-7") as emu:
        yield emu


@pytest.fixture
def base(emulator: P2osEmulator) -> Iterator[P2osBase]:
    b = P2osBase.open(fast_config(emulator.url))
    yield b
    b.close()


def _close(a: float, b: float, tol: float = 1e-6) -> bool:
    return abs(a - b) <= tol


# --------------------------------------------------------------------------------------------
# Driver against the emulator over TCP
# --------------------------------------------------------------------------------------------


def test_handshake_reports_identity_and_enables_motors(
    base: P2osBase, emulator: P2osEmulator
) -> None:
    assert isinstance(base, BaseDriver)
    assert base.identity == RobotIdentity("robot-7", "Pioneer", "p2dx")
    assert base.fault is None
    assert wait_until(lambda: emulator.stats().motors_enabled)
    assert wait_until(lambda: base.last_sip is not None and base.last_sip.motors_enabled)
    assert wait_until(lambda: base.connection.robot_config is not None)
    cfg = base.connection.robot_config
    assert cfg is not None and cfg.name == "robot-7" and cfg.watchdog_s == 2.0


def test_velocity_reaches_the_robot_clamped(base: P2osBase, robot: KinematicPort) -> None:
    base.command_velocity(0.3, math.radians(20.0))
    assert wait_until(lambda: robot.last_command == pytest.approx((0.3, math.radians(20.0))))
    base.command_velocity(5.0, -10.0)  # far beyond the 0.75 m/s and 100 deg/s limits
    assert wait_until(lambda: robot.last_command == pytest.approx((0.75, -math.radians(100.0))))
    base.command_velocity(float("nan"), 0.0)
    assert wait_until(lambda: robot.last_command == (0.0, 0.0))


def test_vel2_mode_and_configured_limits(emulator: P2osEmulator, robot: KinematicPort) -> None:
    with P2osBase.open(fast_config(emulator.url, use_vel2=True, max_v_mps=0.4)) as b:
        b.command_velocity(1.0, 0.0)
        assert wait_until(lambda: robot.last_command == pytest.approx((0.4, 0.0)))
        b.command_velocity(0.0, math.radians(32.09))  # VEL2 -5, +5
        assert wait_until(lambda: robot.last_command == pytest.approx((0.0, 0.56)))
        assert emulator.stats().commands.get(Cmd.VEL2, 0) >= 2


def test_odometry_comes_back_in_si_units(base: P2osBase, robot: KinematicPort) -> None:
    base.poll()
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        base.command_velocity(0.5, 0.0)
        time.sleep(0.05)
    base.stop()
    assert wait_until(lambda: robot.last_command == (0.0, 0.0))
    time.sleep(0.15)
    readings = base.poll()
    assert len(readings) >= 15  # SIPs every 50 ms
    stamps = [r.stamp_s for r in readings]
    assert stamps == sorted(stamps)
    moving = [r for r in readings if r.v_mps > 0.4]
    assert moving and all(r.v_mps == pytest.approx(0.5, abs=0.002) for r in moving)
    last = readings[-1]
    true_pose = robot.latest_odometry().pose
    assert last.pose.x_m == pytest.approx(true_pose.x_m, abs=0.03)
    assert last.pose.x_m == pytest.approx(0.5, abs=0.08)
    assert last.battery_v == pytest.approx(12.7) and not last.stalled and last.truth is None


def _assert_odometry_matches_truth(readings: list[Odometry], truth_offset: Pose2) -> int:
    """Each reading's odometry, mapped into the truth frame, equals its cycle's SIMSTAT pose.

    SIMSTAT carries whole mm and whole degrees; the SIP 0.84 mm and 360/4096 deg units.
    Returns how many readings carried a true pose.
    """
    checked = 0
    for r in readings:
        if r.truth is None:
            continue
        expected = truth_offset.compose(r.pose)
        assert (r.truth.x_m, r.truth.y_m) == pytest.approx((expected.x_m, expected.y_m), abs=0.002)
        assert abs(wrap_angle(r.truth.theta_rad - expected.theta_rad)) <= math.radians(0.6)
        checked += 1
    return checked


def test_0_3_mps_for_2_s_reads_0_6_m_matching_the_true_pose(
    emulator: P2osEmulator, robot: KinematicPort
) -> None:
    """Issue 4's acceptance drive: VEL 300 for 2 s, then odometry against SIMSTAT ground truth."""
    with P2osBase.open(fast_config(emulator.url, sim_truth=True)) as b:
        before: list[Odometry] = []
        assert wait_until(lambda: gather(lambda: [r for r in b.poll() if r.truth], before))
        start = before[-1]
        t0 = time.monotonic()
        while (left := t0 + 2.0 - time.monotonic()) > 0.0:
            b.command_velocity(0.3, 0.0)
            time.sleep(min(0.02, left))
        b.stop()
        driven_s = time.monotonic() - t0
        assert wait_until(lambda: robot.last_command == (0.0, 0.0))
        time.sleep(0.25)  # stationary SIPs (every 50 ms), each with its SIMSTAT
        drive = b.poll()
    end = drive[-1]
    assert end.truth is not None and start.truth is not None and end.v_mps == 0.0
    moving = [r for r in drive if r.v_mps > 0.0]
    assert len(moving) >= 30  # 40 SIPs in 2 s at 50 ms
    assert all(r.v_mps == pytest.approx(0.3, abs=0.001) for r in moving)
    odo_m = start.pose.distance_to(end.pose)
    assert odo_m == pytest.approx(0.6, abs=0.03)
    assert odo_m == pytest.approx(0.3 * driven_s, abs=0.015)
    assert end.pose.y_m == pytest.approx(start.pose.y_m, abs=0.002)
    assert end.pose.theta_rad == pytest.approx(start.pose.theta_rad, abs=1e-3)
    assert start.truth.distance_to(end.truth) == pytest.approx(odo_m, abs=0.003)
    assert _assert_odometry_matches_truth([start, *drive], robot.truth_offset) >= len(drive) - 1


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_long_drive_wraps_counters_and_heading_through_the_driver() -> None:
    """Tens of metres through driver and emulator: X and Y pass 27.5 m (15-bit counters wrap
    32767 -> 0) and come back below 0 (0 -> 32767, twice), heading crosses +-180 deg both
    ways. Every reading must still agree with the emulator's true pose, and the last one
    with the simulated robot's pose."""
    robot = FastForwardPort(step_s=1.0)  # per 30 ms SIP: 0.75 m at most (glitch limit 1 m)
    wrap_m = 32768 * 0.84 / 1000.0
    readings: list[Odometry] = []
    with (
        P2osEmulator(robot, sip_period_s=0.03) as emu,
        P2osBase.open(fast_config(emu.url, sim_truth=True)) as b,
    ):

        def drive(v: float, w_deg: float, until: Callable[[], bool]) -> None:
            deadline = time.monotonic() + 15.0
            while not until():
                assert time.monotonic() < deadline, f"leg ({v} m/s, {w_deg} deg/s) unfinished"
                b.command_velocity(v, math.radians(w_deg))
                readings.extend(b.poll())
                time.sleep(0.01)
            b.stop()
            assert wait_until(lambda: robot.last_command == (0.0, 0.0))

        # CCW through +180 deg to about 45-65 deg (10 deg per SIP).
        drive(0.0, 10.0, lambda: robot.heading_travelled_rad >= math.radians(405.0))
        drive(0.75, 0.0, lambda: min(robot.pose.x_m, robot.pose.y_m) > wrap_m + 0.5)
        drive(-0.75, 0.0, lambda: max(robot.pose.x_m, robot.pose.y_m) < -0.5)
        # CW through -180 deg.
        drive(0.0, -10.0, lambda: robot.heading_travelled_rad <= math.radians(-200.0))
        time.sleep(0.2)
        readings.extend(b.poll())
        assert b.connection.reconnects == 0
    assert robot.path_m > 2 * (wrap_m + 0.5)
    xs = [r.pose.x_m for r in readings]
    ys = [r.pose.y_m for r in readings]
    assert min(max(xs), max(ys)) > wrap_m and max(min(xs), min(ys)) < -0.5
    steps = [(p.pose.theta_rad, q.pose.theta_rad) for p, q in itertools.pairwise(readings)]
    assert any(q - p < -math.pi and wrap_angle(q - p) > 0 for p, q in steps)  # CCW past 180
    assert any(q - p > math.pi and wrap_angle(q - p) < 0 for p, q in steps)  # CW past -180
    assert _assert_odometry_matches_truth(readings, robot.truth_offset) >= len(readings) - 1
    last, final = readings[-1].pose, robot.pose
    assert (last.x_m, last.y_m) == pytest.approx((final.x_m, final.y_m), abs=0.001)
    assert abs(wrap_angle(last.theta_rad - final.theta_rad)) <= math.radians(0.1)


def test_stall_reaches_odometry(base: P2osBase, robot: KinematicPort) -> None:
    robot.stalled = True  # e.g. pushing into a wall: MobileSim sets both wheel bits
    assert wait_until(lambda: any(r.stalled for r in base.poll()))
    sip = base.last_sip
    assert sip is not None and sip.stall_left and sip.stall_right


def test_ground_truth_from_simstat(emulator: P2osEmulator, robot: KinematicPort) -> None:
    with P2osBase.open(fast_config(emulator.url, sim_truth=True)) as b:
        assert wait_until(lambda: any(r.truth is not None for r in b.poll()))
        truth = b.truth()
        assert truth is not None
        expected = robot.truth()
        assert (truth.x_m, truth.y_m) == pytest.approx((expected.x_m, expected.y_m), abs=0.002)
        assert truth.theta_rad == pytest.approx(expected.theta_rad, abs=math.radians(0.6))


def test_keepalive_keeps_the_watchdog_quiet(base: P2osBase, emulator: P2osEmulator) -> None:
    pulses_before = emulator.stats().commands.get(Cmd.PULSE, 0)
    time.sleep(1.2)  # more than twice the emulator's 0.5 s watchdog, no caller traffic
    stats = emulator.stats()
    assert stats.watchdog_trips == 0
    assert stats.commands.get(Cmd.PULSE, 0) - pulses_before >= 8
    assert base.fault is None


def test_deadman_stops_a_robot_whose_caller_went_silent(
    emulator: P2osEmulator, robot: KinematicPort
) -> None:
    with P2osBase.open(fast_config(emulator.url, command_timeout_s=0.3)) as b:
        t0 = time.monotonic()
        b.command_velocity(0.2, 0.0)
        assert wait_until(lambda: robot.last_command == pytest.approx((0.2, 0.0)))
        assert wait_until(lambda: robot.last_command == (0.0, 0.0), timeout_s=2.0)
        assert time.monotonic() - t0 >= 0.3
        assert emulator.stats().watchdog_trips == 0  # the driver, not the firmware, stopped it


def test_close_leaves_the_robot_stopped_and_disabled(
    emulator: P2osEmulator, robot: KinematicPort
) -> None:
    b = P2osBase.open(fast_config(emulator.url))
    try:
        b.command_velocity(0.4, math.radians(17.0))  # RVEL carries whole deg/s
        assert wait_until(lambda: robot.last_command == pytest.approx((0.4, math.radians(17.0))))
    finally:
        b.close()
    b.close()  # idempotent
    assert robot.last_command == (0.0, 0.0)
    assert wait_until(lambda: not emulator.stats().client_connected)
    stats = emulator.stats()
    assert not stats.motors_enabled and not stats.opened
    assert stats.commands[Cmd.ENABLE] >= 2 and stats.commands[Cmd.CLOSE] >= 2  # SYNC2 + CLOSE
    assert b.fault == "closed"
    b.command_velocity(0.5, 0.0)  # ignored after close, no exception
    assert robot.last_command == (0.0, 0.0)


def test_estop(base: P2osBase, emulator: P2osEmulator, robot: KinematicPort) -> None:
    base.command_velocity(0.5, 0.0)
    assert wait_until(lambda: robot.last_command == pytest.approx((0.5, 0.0)))
    base.estop()
    assert wait_until(lambda: robot.last_command == (0.0, 0.0))
    assert emulator.stats().commands.get(Cmd.E_STOP) == 1


def test_reconnects_after_the_emulator_restarts(
    base: P2osBase, emulator: P2osEmulator, robot: KinematicPort
) -> None:
    for _ in range(8):
        base.command_velocity(0.3, 0.0)
        time.sleep(0.05)
    emulator.stop()
    assert robot.last_command == (0.0, 0.0)
    assert wait_until(lambda: base.fault is not None and "lost" in base.fault)
    time.sleep(0.3)  # let a few reconnect attempts fail (connection refused)
    before = base.poll()
    assert before and before[-1].pose.x_m > 0.05
    emulator.start()
    assert wait_until(lambda: base.fault is None)
    assert base.connection.reconnects == 1
    assert wait_until(lambda: emulator.stats().motors_enabled)  # re-enabled after reconnect
    after: list[Odometry] = []
    assert wait_until(lambda: gather(base.poll, after))
    # The odometric frame stays continuous although the new session restarted at zero.
    assert after[0].pose.x_m == pytest.approx(before[-1].pose.x_m, abs=0.03)
    base.command_velocity(0.2, 0.0)
    assert wait_until(lambda: robot.last_command == pytest.approx((0.2, 0.0)))


def test_lost_link_commands_the_robot_to_stop(
    base: P2osBase, emulator: P2osEmulator, robot: KinematicPort
) -> None:
    base.command_velocity(0.3, 0.0)
    assert wait_until(lambda: robot.last_command == pytest.approx((0.3, 0.0)))
    muted_at = time.monotonic()
    emulator.mute()  # the robot still obeys but sends nothing: the driver must give up on it
    assert wait_until(lambda: base.fault is not None and "no packet" in base.fault)

    def stop_received() -> bool:
        recent = emulator.stats().recent
        return any(t > muted_at and c.number == Cmd.VEL and c.value == 0 for t, c in recent)

    assert wait_until(stop_received, timeout_s=2.0), "no VEL 0 on losing the link"
    emulator.mute(False)
    assert wait_until(lambda: base.fault is None)


def test_reconnects_after_an_abrupt_drop(base: P2osBase, emulator: P2osEmulator) -> None:
    emulator.drop_client()
    assert wait_until(lambda: base.fault is not None)
    assert wait_until(lambda: base.fault is None)
    assert emulator.stats().sessions == 2
    assert wait_until(lambda: emulator.stats().motors_enabled)


def test_after_a_drop_the_robot_stays_stopped_until_commanded_again(
    emulator: P2osEmulator, robot: KinematicPort
) -> None:
    """The link drops while the robot drives: it stops with the link, the driver reconnects
    and does not replay the old target (the deadman is set long so it cannot be what stops
    the robot); the caller's next command drives it again."""
    with P2osBase.open(fast_config(emulator.url, command_timeout_s=10.0)) as b:
        b.command_velocity(0.3, 0.0)
        assert wait_until(lambda: robot.last_command == pytest.approx((0.3, 0.0)))
        emulator.drop_client()
        assert wait_until(lambda: b.fault is not None)
        assert robot.last_command == (0.0, 0.0)
        assert wait_until(lambda: b.fault is None)
        back_at = time.monotonic()
        assert wait_until(lambda: emulator.stats().motors_enabled)
        x = robot.latest_odometry().pose.x_m
        time.sleep(0.5)  # five keep-alive periods: a replayed target would have gone out
        assert robot.last_command == (0.0, 0.0)
        assert robot.latest_odometry().pose.x_m == x
        recent = emulator.stats().recent
        assert [c.value for t, c in recent if t > back_at and c.number == Cmd.VEL] in ([], [0])
        assert b.connection.reconnects == 1
        b.command_velocity(0.2, 0.0)
        assert wait_until(lambda: robot.last_command == pytest.approx((0.2, 0.0)))


def test_laser_view_assembles_scans(emulator: P2osEmulator, robot: KinematicPort) -> None:
    ranges = np.linspace(0.5, 4.0, 361)
    ranges[10] = 8.0  # no return (at the port's max range)
    robot.scan_ranges_m = ranges
    with P2osBase.open(fast_config(emulator.url)) as b:
        laser = MobileSimLaser(b.connection)
        assert isinstance(laser, LaserDriver)
        scans: list[LaserScan] = []
        assert wait_until(lambda: gather(laser.poll, scans))
        scan = scans[0]
        assert len(scan.ranges_m) == 181
        assert scan.angle_min_rad == pytest.approx(-math.pi / 2)
        assert scan.angle_increment_rad == pytest.approx(math.radians(1.0))
        assert scan.ranges_m[0] == pytest.approx(0.5, abs=0.001)
        assert scan.ranges_m[90] == pytest.approx(ranges[180], abs=0.001)
        assert scan.flags is not None and scan.flags[5] == BeamFlag.NO_RETURN
        assert scan.ranges_m[5] == scan.max_range_m
        assert emulator.stats().laser_mode == 1
        laser.close()
        assert wait_until(lambda: emulator.stats().laser_mode == 0)
        ext = MobileSimLaser(b.connection, extended=True, resolution_deg=0.5)
        scans.clear()
        assert wait_until(lambda: gather(ext.poll, scans))
        assert len(scans[0].ranges_m) == 361
        assert scans[0].ranges_m[10] == scans[0].max_range_m
        ext.close()


def test_aux_pass_through_for_the_ptz_camera(robot: KinematicPort) -> None:
    sent: list[bytes] = []

    def camera(data: bytes) -> bytes:
        sent.append(data)
        return b"\x90\x41\xff\x90\x51\xff"

    with (
        P2osEmulator(robot, sip_period_s=0.05, aux1=camera) as emu,
        P2osBase.open(fast_config(emu.url)) as b,
    ):
        got = bytearray()
        b.connection.on_aux(got.extend)
        assert b.connection.send_aux(bytes.fromhex("883001ff"))
        assert wait_until(lambda: sent == [bytes.fromhex("883001ff")])
        assert b.connection.request_aux(6)
        assert wait_until(lambda: bytes(got) == bytes.fromhex("9041ff9051ff"))


# --------------------------------------------------------------------------------------------
# Errors and edge URLs
# --------------------------------------------------------------------------------------------


def test_missing_device_gives_a_helpful_error(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFound, match="not found") as info:
        P2osBase.open(str(tmp_path / "ttyUSB9"))
    assert "ttyUSB9" in str(info.value)


def test_refused_tcp_port_gives_device_not_found() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(DeviceNotFound, match="nothing is listening"):
        P2osBase.open(f"socket://127.0.0.1:{port}")


def test_permission_error_names_the_dialout_group(monkeypatch: pytest.MonkeyPatch) -> None:
    def denied(url: str, **_: object) -> None:
        raise serial.SerialException(errno.EACCES, f"could not open port {url}: Permission denied")

    monkeypatch.setattr(serial, "serial_for_url", denied)
    with pytest.raises(PermissionDeniedOnPort, match="dialout"):
        P2osBase.open("/dev/ttyS0")


def test_loop_url_echo_is_not_a_robot() -> None:
    with pytest.raises(ProtocolError, match="no SIP"):
        P2osBase.open(fast_config("loop://", link_timeout_s=0.3))


def test_no_handshake_gives_protocol_error() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        url = f"socket://127.0.0.1:{server.getsockname()[1]}"
        with pytest.raises(ProtocolError, match="handshake"):
            P2osBase.open(fast_config(url, sync_attempts=2, sync_timeout_s=0.2))


def test_close_on_signals_stops_the_robot(base: P2osBase, robot: KinematicPort) -> None:
    seen: list[int] = []
    previous = signal.signal(signal.SIGUSR1, lambda s, _f: seen.append(s))
    try:
        restore = close_on_signals(base, signums=(signal.SIGUSR1,))
        base.command_velocity(0.3, 0.0)
        assert wait_until(lambda: robot.last_command == pytest.approx((0.3, 0.0)))
        os.kill(os.getpid(), signal.SIGUSR1)
        assert wait_until(lambda: seen == [signal.SIGUSR1])
        assert base.fault == "closed" and robot.last_command == (0.0, 0.0)
        restore()
    finally:
        signal.signal(signal.SIGUSR1, previous)


REPO = Path(__file__).resolve().parents[2]

_DRIVE_UNTIL_SIGNALLED = """
import signal, sys, time
# a child of a background job starts with SIGINT ignored (inherited): take Python's default back
signal.signal(signal.SIGINT, signal.default_int_handler)
from agent.drivers.p2os import P2osBase, close_on_signals
from agent.drivers.p2os_link import P2osConfig

with P2osBase.open(P2osConfig(sys.argv[1], keepalive_s=0.1)) as base:
    close_on_signals(base)  # SIGTERM, SIGHUP; SIGINT unwinds the with block
    said = False
    while True:
        base.command_velocity(0.3, 0.0)
        sip = base.last_sip
        if not said and sip is not None and sip.left_raw == sip.right_raw == 300:
            print("driving", flush=True)
            said = True
        time.sleep(0.02)
"""


@pytest.mark.timeout(60)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signalled_driver_process_stops_the_robot(
    signum: int, emulator: P2osEmulator, robot: KinematicPort
) -> None:
    """A process driving the robot gets SIGINT or SIGTERM: before its link closes the robot
    must receive VEL 0, ENABLE 0 and CLOSE from it (a link that merely drops would not send
    them), and the process must still end by that signal."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _DRIVE_UNTIL_SIGNALLED, emulator.url],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stderr is not None
        ready, _, _ = select.select([proc.stdout], [], [], 20.0)
        line = proc.stdout.readline() if ready else ""
        assert line == "driving\n", proc.stderr.read() if proc.poll() is not None else "no output"
        assert robot.last_command == pytest.approx((0.3, 0.0))
        signalled_at = time.monotonic()
        proc.send_signal(signum)
        code = proc.wait(timeout=30.0)  # well under a second when the machine is idle
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert code == -signum
    after = [c for t, c in emulator.stats().recent if t >= signalled_at]
    assert [c.value for c in after if c.number == Cmd.VEL][-1:] == [0], after
    assert any(c.number == Cmd.ENABLE and c.value == 0 for c in after), after
    assert after[-1].number == Cmd.CLOSE, after
    assert robot.last_command == (0.0, 0.0)


# --------------------------------------------------------------------------------------------
# Over a pty (the serial-cable path)
# --------------------------------------------------------------------------------------------


def _raw_session(url: str) -> serial.SerialBase:
    """Handshake and OPEN by hand, then leave the robot open (no CLOSE), like a crashed client."""
    port = serial.serial_for_url(url, timeout=0.5)
    reader = PacketReader()
    for n in range(3):
        port.write(command(n))
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not any(
            p[0] == n for p in reader.feed(port.read(64))
        ):
            pass
    port.write(command(Cmd.OPEN))
    return port


def test_driver_over_a_pty(robot: KinematicPort) -> None:
    with P2osEmulator(robot, transport="pty", sip_period_s=0.05) as emu:
        assert emu.url.startswith("/dev/")
        stale = _raw_session(emu.url)
        assert wait_until(lambda: emu.stats().opened)
        stale.close()  # the robot is left open and streaming
        with P2osBase.open(fast_config(emu.url, baud=9600)) as b:
            assert b.identity == RobotIdentity("MobileSim", "Pioneer", "p2dx")
            b.command_velocity(0.25, 0.0)
            assert wait_until(lambda: robot.last_command == pytest.approx((0.25, 0.0)))
            assert wait_until(lambda: any(r.v_mps > 0.2 for r in b.poll()))
        assert robot.last_command == (0.0, 0.0)
        assert wait_until(lambda: not emu.stats().motors_enabled)


# --------------------------------------------------------------------------------------------
# The emulator on its own, byte for byte
# --------------------------------------------------------------------------------------------


class RawClient:
    """A bare TCP client that speaks packets to the emulator."""

    def __init__(self, emu: P2osEmulator) -> None:
        self.sock = socket.create_connection(emu.address, timeout=2.0)
        self.reader = PacketReader()

    def send(self, packet: bytes) -> None:
        self.sock.sendall(packet)

    def recv_raw(self, n: int) -> bytes:
        data = b""
        while len(data) < n:
            chunk = self.sock.recv(n - len(data))
            assert chunk, "emulator closed the link"
            data += chunk
        return data

    def wait_for(self, packet_type: int, timeout_s: float = 2.0) -> bytes:
        deadline = time.monotonic() + timeout_s
        self.sock.settimeout(0.1)
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            for payload in self.reader.feed(data):
                if payload[0] == packet_type:
                    return payload
        raise AssertionError(f"no packet 0x{packet_type:02x} within {timeout_s} s")

    def close(self) -> None:
        self.sock.close()


def test_emulator_handshake_is_byte_exact(robot: KinematicPort) -> None:
    with P2osEmulator(robot, name="Pioneer") as emu:
        c = RawClient(emu)
        c.send(bytes.fromhex("fafb03000000"))
        assert c.recv_raw(6) == bytes.fromhex("fafb03000000")
        c.send(bytes.fromhex("fafb03010001"))
        assert c.recv_raw(6) == bytes.fromhex("fafb03010001")
        c.send(bytes.fromhex("fafb03020002"))
        expected = bytes.fromhex("fafb180250696f6e6565720050696f6e6565720070326478002800")
        assert c.recv_raw(len(expected)) == expected
        assert build_packet(encode_sync2("Pioneer", "Pioneer", "p2dx")) == expected
        c.send(command(Cmd.OPEN))
        sip = decode_sip(c.wait_for(0x32))
        assert not sip.motors_enabled and sip.battery_v == pytest.approx(12.7)
        assert sip.temperature_c == -127  # MobileSim's tail is present
        c.close()


def test_emulator_drops_motion_while_motors_are_disabled(robot: KinematicPort) -> None:
    with P2osEmulator(robot, sip_period_s=0.05) as emu:
        c = RawClient(emu)
        for n in range(3):
            c.send(command(n))
            c.wait_for(n)
        c.send(command(Cmd.OPEN) + command(Cmd.VEL, 300))
        c.wait_for(0x32)
        assert robot.last_command is None  # dropped, not latched
        c.send(command(Cmd.ENABLE, 1) + command(Cmd.VEL, 300) + command(Cmd.RVEL, -30))
        assert wait_until(lambda: robot.last_command == pytest.approx((0.3, math.radians(-30))))
        c.send(command(Cmd.VEL, 2000))
        assert wait_until(lambda: robot.last_command == pytest.approx((0.75, math.radians(-30))))
        bad = bytearray(command(Cmd.VEL, 100))
        bad[-1] ^= 0xFF
        c.send(bytes(bad))
        c.send(command(Cmd.PULSE))
        assert wait_until(lambda: emu.stats().bad_packets == 1)
        assert robot.last_command == pytest.approx((0.75, math.radians(-30)))
        c.close()


def test_emulator_watchdog_stops_a_silent_client(robot: KinematicPort) -> None:
    with P2osEmulator(robot, sip_period_s=0.05, watchdog_s=0.3) as emu:
        c = RawClient(emu)
        for n in range(3):
            c.send(command(n))
            c.wait_for(n)
        c.send(command(Cmd.OPEN) + command(Cmd.ENABLE, 1) + command(Cmd.VEL, 200))
        assert wait_until(lambda: robot.last_command == pytest.approx((0.2, 0.0)))
        assert wait_until(lambda: emu.stats().watchdog_trips == 1, timeout_s=2.0)
        assert robot.last_command == (0.0, 0.0)
        assert emu.stats().opened  # SIPs keep coming; only the drives stop
        c.close()


def test_sim_agent_drivers_stamp_odometry_on_the_world_clock(emulator: P2osEmulator) -> None:
    """In `pe-agent --sim --base p2os` the P2OS driver stamps on the world's clock, the clock of
    the simulated laser's scans: SLAM looks up the odometry at each scan's stamp, and a wall
    clock stamp (seconds since boot) would pair every scan with the wrong odometry."""
    from agent.config import load_config
    from sim_agent.drivers.simulated import RobotIO
    from sim_agent.run.agent_process import SimClock, _drivers

    clock = SimClock(speed=1.0)
    clock.frame(100.0)  # the world's time at the agent's first frame
    io = RobotIO(send_velocity=lambda v, w: None, send_pan=lambda p: None)
    base, _ = _drivers(load_config(None), {"base": emulator.url}, io, False, clock)
    try:
        deadline = time.monotonic() + 5.0
        readings: list[Odometry] = []
        while len(readings) < 3 and time.monotonic() < deadline:
            readings += base.poll()
            time.sleep(0.05)
        assert len(readings) >= 3
        assert all(100.0 <= r.stamp_s < 100.0 + 6.0 for r in readings)
    finally:
        base.close()
