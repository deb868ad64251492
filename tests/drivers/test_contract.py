"""One driver contract, checked on every implementation: the real drivers on their emulators and
the simulated drivers, each driven by the same simulated :class:`~sim_agent.world.simulator.World`.

Implementations (fixture ids):

* bases: ``real-on-emulator`` (:class:`~agent.drivers.p2os.P2osBase` over TCP to a
  :class:`~sim_agent.emulators.p2os.P2osEmulator` of the world's robot, wired as the world
  process and the agent process of a multi-process simulation wire them) and ``simulated``
  (:class:`~sim_agent.drivers.simulated.SimBase` over a :class:`RobotIO`, fed as lock-step feeds it);
* lasers: ``sick-on-emulator`` (:class:`~agent.drivers.sick_lms.SickLmsDriver` on a
  :class:`~sim_agent.emulators.sick_lms.SickLmsEmulator`), ``mobilesim-on-emulator``
  (:class:`~agent.drivers.p2os.MobileSimLaser` over the P2OS emulator's link) and ``simulated``
  (:class:`~sim_agent.drivers.simulated.SimLaser`).

The rig: one robot in a 20 x 6 m room, a slab 2 m ahead of it; a pacer thread steps the world
(100 ms) whenever the rig's clock has passed the next step, and after each step hands the
odometry and the due scan to the simulated drivers' RobotIO and the emulators' port, as the
world process and lock-step do. The rig's clock is simulated time (``SPEED`` x wall time, from
``T0_S``): the real drivers are given it, the simulated ones pass on the world's stamps, which
are that clock's too. Loopback only; every wait is bounded.

Where an implementation lacks a contract item the test says so. (The suite found four breaks of
``agent.ports`` in the simulated drivers, since fixed: a NaN command drove at full speed, the
base obeyed commands after close, the laser streamed after close, and the multi-process clock
could go back.)
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import TypeVar

import numpy as np
import pytest

from agent.config import RobotConfig, SimConfig
from agent.drivers.p2os import MobileSimLaser, P2osBase
from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver
from agent.maps.grid import FREE, OCCUPIED, OccupancyGrid
from agent.ports import BaseDriver, LaserDriver
from agent.types import BeamFlag, LaserScan, Odometry, Pose2, RobotId, Role, wrap_angle
from sim_agent.drivers.simulated import RobotIO, SimBase, SimLaser
from sim_agent.emulators.p2os import P2osEmulator
from sim_agent.emulators.sick_lms import SickLmsEmulator
from sim_agent.world.port import WorldRobotPort
from sim_agent.world.simulator import DT_S, World

pytestmark = [pytest.mark.timeout(30), pytest.mark.slow]  # real-time rigs: ~40 s in all

T = TypeVar("T")

SPEED = 2.0
"""Simulated seconds per wall second: a 3 s drive takes 1.5 s, and the emulators' 50 ms SIP
cycle and the SICK stream still keep up on a loaded 2-core machine."""
T0_S = 1.0e6
"""Where the world's clock starts: days away from ``time.monotonic()`` and ``time.time()``, so a
stamp taken from a wall clock instead of the injected one is out by far more than any tolerance."""
RID = RobotId(Role.PURSUER, 1)
START = Pose2(3.0, 2.0, 0.0)
LIMITS = RobotConfig(max_v_mps=0.3, max_w_radps=math.radians(60.0))
"""The robot limits, below the Pioneer's (0.75 m/s, 100 deg/s) so that a clamped drive reaches
them within a second of simulated time (0.3 m/s^2 acceleration)."""
SIM = SimConfig(pursuers=1, odometry_error=0.0)
"""Default sensors (181 beams over 180 deg, 8 m, 5 mm noise); exact odometry, so odometry and
ground truth may be compared directly."""
BEAMS = 181
FOV_RAD = math.pi

# The room, in metres: 20 x 6 m, walls one 5 cm cell thick on the border, and a slab whose near
# face is 2 m ahead of START, 1 m wide (beams within +-14 deg hit it).
RES_M = 0.05
ROOM_W_M, ROOM_H_M = 20.0, 6.0
SLAB_X0_M, SLAB_X1_M, SLAB_Y0_M, SLAB_Y1_M = 5.0, 5.2, 1.5, 2.5
FRONT_M = SLAB_X0_M - START.x_m  # 2.0: the slab ahead
LEFT_M = (ROOM_H_M - RES_M) - START.y_m  # 3.95: the top wall's inner face, at +90 deg
RIGHT_M = START.y_m - RES_M  # 1.95: the bottom wall's inner face, at -90 deg
NO_RETURN_DEG = (17.0, 27.0)
"""Bearings (deg, robot frame) between the slab (< 14.0) and where the top wall comes within 8 m
(> 29.6): their beams pass the slab and reach the far wall 17 m away, beyond the laser's range."""
WALL_TOL_M = 0.03
"""A few cm: 5 mm range noise, the world's ray cast (a quarter cell), the 1 mm wire resolution,
and for MobileSimLaser its default mount (1.7 cm ahead, 0.8 cm left), which the P2OS emulator
does not model: it serves the world's scan, cast from the robot's centre."""


def room() -> OccupancyGrid:
    data = np.full((round(ROOM_H_M / RES_M), round(ROOM_W_M / RES_M)), FREE, dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    rows = slice(round(SLAB_Y0_M / RES_M), round(SLAB_Y1_M / RES_M))
    cols = slice(round(SLAB_X0_M / RES_M), round(SLAB_X1_M / RES_M))
    data[rows, cols] = OCCUPIED
    return OccupancyGrid(data, RES_M, 0.0, 0.0, name="contract")


class RigClock:
    """Simulated time (s): ``T0_S`` plus ``SPEED`` times the wall time since the rig started.

    Monotone by construction; the world never runs ahead of it (the pacer steps only once the
    clock has passed the step's end), so a world stamp is never later than ``now()``."""

    def __init__(self, t0_s: float, speed: float) -> None:
        self.t0_s, self.speed = t0_s, speed
        self._wall0 = time.monotonic()

    def now(self) -> float:
        return self.t0_s + (time.monotonic() - self._wall0) * self.speed


class Rig:
    """One robot in :func:`room`, the world stepped on :class:`RigClock`, and the drivers opened
    on it (closed, with their emulators, by :meth:`close`)."""

    def __init__(self) -> None:
        self.world = World(room(), [(RID, START)], SIM, LIMITS, np.random.default_rng(0))
        self.world.time_s = T0_S
        self.clock = RigClock(T0_S, SPEED)
        self.lock = threading.Lock()
        self.port = WorldRobotPort(self.world, RID, self.lock)
        self.io = RobotIO(send_velocity=self.port.command, send_pan=lambda _pan: None)
        self.history: deque[tuple[float, float, float]] = deque(maxlen=1000)
        """(world time s, true x m, true speed m/s) after every step."""
        self.p2os: P2osBase | None = None
        self._closers: list[Callable[[], None]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pace, name="contract-world", daemon=True)
        self._thread.start()

    def _pace(self) -> None:
        """Step the world whenever the clock has passed the next step; feed the readings."""
        w = self.world
        while not self._stop.is_set():
            ahead_s = w.time_s + DT_S - self.clock.now()
            if ahead_s > 0.0:
                self._stop.wait(ahead_s / SPEED)
                continue
            with self.lock:
                w.step()
                odo = w.odometry(RID)
                scan = w.scan(RID) if w.laser_due() else None  # also what the emulators serve
                r = w.robots[RID]
                self.history.append((w.time_s, r.pose.x_m, r.v_mps))
            self.io.odometry.append(odo)
            if scan is not None:
                self.io.scans.append(scan)

    # -- opening the implementations ----------------------------------------------------------

    def open_base(self, kind: str, clock: Callable[[], float] | None = None) -> BaseDriver:
        if kind == "simulated":
            base: BaseDriver = SimBase(self.io)
        else:
            # as the world process serves a robot: emulator on wall time, cycle and watchdog
            # scaled by the speed, limits those of the robot; the driver as the agent opens it
            emu = P2osEmulator(
                self.port,
                max_v_mps=LIMITS.max_v_mps,
                max_w_radps=LIMITS.max_w_radps,
                sip_period_s=DT_S / SPEED,
                watchdog_s=SIM.watchdog_s / SPEED,
            ).start()
            self._closers.append(emu.stop)
            base = P2osBase.open(
                emu.url,
                clock=clock or self.clock.now,
                max_v_mps=LIMITS.max_v_mps,
                max_w_radps=LIMITS.max_w_radps,
            )
            self.p2os = base
        self._closers.append(base.close)
        return base

    def open_laser(self, kind: str) -> LaserDriver:
        laser: LaserDriver
        if kind == "simulated":
            laser = SimLaser(self.io)
        elif kind == "mobilesim-on-emulator":
            self.open_base("real-on-emulator")
            assert self.p2os is not None
            laser = MobileSimLaser(self.p2os.connection)  # as the agent process makes it (default mount)
        else:
            lms = SickLmsEmulator(self.port, baud=9600, speedup=SPEED)  # as the world process
            lms.start_tcp()
            self._closers.append(lms.stop)
            # the agent process's driver (1 deg, default mount), with short test timeouts
            laser = SickLmsDriver(
                SickLmsConfig(
                    port=lms.url,
                    resolution_deg=1.0,
                    reply_timeout_s=0.25,
                    settle_s=0.01,
                    retry_delay_s=0.1,
                    probe_tries=1,
                ),
                clock=self.clock.now,
            )
            laser.wait_ready(5.0)
        self._closers.append(laser.close)
        return laser

    # -- driving and waiting ------------------------------------------------------------------

    def sim_wait(self, sim_s: float, then: Callable[[], object] = lambda: None) -> None:
        """Call ``then`` every 20 ms (wall) until the world has advanced ``sim_s``."""
        end = self.world.time_s + sim_s
        deadline = time.monotonic() + sim_s / SPEED * 4.0 + 2.0
        while self.world.time_s < end - 1e-9:
            assert time.monotonic() < deadline, "the world stopped advancing"
            then()
            time.sleep(0.02)
        then()

    def command(self, v_mps: float, w_radps: float) -> None:
        """Drive the robot without a base driver under test: through the P2OS driver when one
        holds the emulator's link (it would otherwise hold the robot at its zero target), else
        straight into the world, as the world process applies a simulated robot's commands."""
        if self.p2os is not None:
            self.p2os.command_velocity(v_mps, w_radps)
        else:
            self.port.command(v_mps, w_radps)

    def truth(self) -> tuple[Pose2, float, float]:
        """The robot's true pose, speed (m/s) and turn rate (rad/s)."""
        with self.lock:
            r = self.world.robots[RID]
            return r.pose, r.v_mps, r.w_radps

    def world_command(self) -> tuple[float, float]:
        """The velocity the world was last commanded (what the physics will follow)."""
        with self.lock:
            return self.world.robots[RID].cmd

    def close(self) -> None:
        for close in reversed(self._closers):
            close()
        self._stop.set()
        self._thread.join(timeout=2.0)


def drive(rig: Rig, base: BaseDriver, v_mps: float, w_radps: float, sim_s: float) -> list[Odometry]:
    """Command (v, w) every 20 ms wall, as a control loop would, for ``sim_s``; the odometry."""
    got: list[Odometry] = []

    def step() -> None:
        base.command_velocity(v_mps, w_radps)
        got.extend(base.poll())

    rig.sim_wait(sim_s, step)
    return got


def steady(readings: list[Odometry], v_mps: float, w_radps: float) -> list[Odometry]:
    """The readings from the first one at the commanded speeds on (acceleration done)."""
    for i, o in enumerate(readings):
        if abs(o.v_mps - v_mps) < 0.01 and abs(o.w_radps - w_radps) < 0.02:
            return readings[i:]
    return []


def wait_for(cond: Callable[[], bool], timeout_s: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def gather(poll: Callable[[], list[T]], n: int, timeout_s: float = 3.0) -> list[T]:
    """At least ``n`` items from ``poll`` (fewer only at the timeout); each poll timed < 50 ms."""
    out: list[T] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        t = time.perf_counter()
        out.extend(poll())
        assert time.perf_counter() - t < 0.05, "poll() blocked"
        time.sleep(0.01)
    return out


BASES = ["real-on-emulator", "simulated"]
LASERS = ["sick-on-emulator", "mobilesim-on-emulator", "simulated"]


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


@pytest.fixture(params=BASES)
def base_kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def base(rig: Rig, base_kind: str) -> BaseDriver:
    return rig.open_base(base_kind)


@pytest.fixture(params=LASERS)
def laser_kind(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def laser(rig: Rig, laser_kind: str) -> LaserDriver:
    return rig.open_laser(laser_kind)


def check_stamps(stamps: list[float], rig: Rig, t_before: float, strict: bool) -> None:
    """Stamps on the rig's clock: after ``t_before``, never after now, fresh, increasing."""
    now = rig.clock.now()
    assert abs(now - time.monotonic()) > 1e5 and abs(now - time.time()) > 1e5  # the premise
    assert all(t_before <= s <= now for s in stamps), (t_before, stamps, now)
    assert now - stamps[-1] < 1.0, "the newest reading is more than 1 s (simulated) old"
    steps = np.diff(stamps)
    assert (steps > 0).all() if strict else (steps >= 0).all(), stamps
    assert stamps[-1] > stamps[0]


# --------------------------------------------------------------------------------------------
# Bases
# --------------------------------------------------------------------------------------------


def test_base_odometry_arrives_stamped_on_the_injected_clock(base: BaseDriver, rig: Rig) -> None:
    """Readings flow after open, stamped on the rig's clock (simulated time, not a wall clock),
    in order; poll() does not block; no fault while healthy.

    Stamps only non-decreasing: the P2OS driver stamps each SIP when it is read, and two SIPs
    read together can share a stamp on a coarse clock; the SICK driver and the world's readings
    are strictly increasing."""
    assert isinstance(base, BaseDriver)
    readings = gather(base.poll, 8)
    assert len(readings) >= 8
    check_stamps([o.stamp_s for o in readings], rig, T0_S, strict=False)
    assert base.fault is None


@pytest.mark.parametrize("base_kind", ["real-on-emulator"])
def test_real_base_stamps_on_the_clock_it_is_given(rig: Rig, base_kind: str) -> None:
    """Only the real base: the simulated base has no clock of its own (it passes on the world's
    stamps, which are on the runner's clock because the world's time is that clock). Given a clock
    4e6 s away from the world's, the P2OS driver stamps on it, not on the world's time."""
    offset_s = 4.0e6

    def shifted() -> float:
        return rig.clock.now() + offset_s

    t_before = shifted()
    base = rig.open_base(base_kind, clock=shifted)
    readings = gather(base.poll, 5)
    t_after = shifted()
    assert len(readings) >= 5
    assert all(t_before <= o.stamp_s <= t_after for o in readings), (t_before, readings, t_after)


def test_forward_command_moves_the_odometric_pose_forward_by_v_t(base: BaseDriver, rig: Rig) -> None:
    """At 0.2 m/s (under the limit) the odometric pose advances 0.2 m per second of stamp time
    straight ahead (10 %), the reported speed is 0.2 m/s, and the robot truly moves that far."""
    v = 0.2
    start_truth = rig.truth()[0]
    readings = steady(drive(rig, base, v, 0.0, 2.5), v, 0.0)
    assert len(readings) >= 8, "never reached the commanded speed"
    first, last = readings[0], readings[-1]
    moved = first.pose.inverse().compose(last.pose)
    dt = last.stamp_s - first.stamp_s
    assert dt > 1.0
    assert moved.x_m == pytest.approx(v * dt, rel=0.1)
    assert abs(moved.y_m) < 0.01 and abs(moved.theta_rad) < 0.02
    assert all(abs(o.v_mps - v) < 0.02 for o in readings)
    truth = rig.truth()[0]
    assert start_truth.inverse().compose(truth).x_m > v * dt  # the ramp plus the steady part


def test_turn_command_turns_ccw_at_w(base: BaseDriver, rig: Rig) -> None:
    """w > 0 turns counter-clockwise: the odometric heading grows at w (10 %) in place, and the
    robot's true heading grows too."""
    w = 0.5
    start_truth = rig.truth()[0]
    readings = steady(drive(rig, base, 0.0, w, 2.0), 0.0, w)
    assert len(readings) >= 8, "never reached the commanded turn rate"
    first, last = readings[0], readings[-1]
    turned = wrap_angle(last.pose.theta_rad - first.pose.theta_rad)
    dt = last.stamp_s - first.stamp_s
    assert dt > 1.0
    assert turned == pytest.approx(w * dt, rel=0.1)
    assert first.pose.distance_to(last.pose) < 0.01
    assert wrap_angle(rig.truth()[0].theta_rad - start_truth.theta_rad) > w * dt


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["forward-left", "back-right"])
def test_commands_are_clamped_to_the_robot_limits(base: BaseDriver, rig: Rig, sign: float) -> None:
    """Asking for 5 m/s and 10 rad/s drives at the limits (0.3 m/s, 60 deg/s) with the asked
    signs: clamped, not refused, in the odometry and in truth."""
    readings = drive(rig, base, sign * 5.0, sign * 10.0, 2.0)
    assert readings
    assert max(abs(o.v_mps) for o in readings) <= LIMITS.max_v_mps + 0.005
    assert max(abs(o.w_radps) for o in readings) <= LIMITS.max_w_radps + 0.01
    last = readings[-1]
    assert last.v_mps == pytest.approx(sign * LIMITS.max_v_mps, abs=0.01)
    assert last.w_radps == pytest.approx(sign * LIMITS.max_w_radps, abs=0.02)
    _, v_true, w_true = rig.truth()
    assert v_true == pytest.approx(sign * LIMITS.max_v_mps, abs=1e-6)
    assert w_true == pytest.approx(sign * LIMITS.max_w_radps, abs=1e-6)


def test_stop_brings_the_robot_to_rest(base: BaseDriver, rig: Rig) -> None:
    """stop() commands zero at once (the world sees it) and the robot comes to rest."""
    drive(rig, base, 0.2, 0.3, 1.5)
    assert rig.truth()[1] > 0.1
    base.stop()
    assert wait_for(lambda: rig.world_command() == (0.0, 0.0))
    rig.sim_wait(1.0)
    _, v_true, w_true = rig.truth()
    assert v_true == 0.0 and w_true == 0.0
    latest = gather(base.poll, 3)[-1]
    assert latest.v_mps == pytest.approx(0.0, abs=1e-3) and latest.w_radps == pytest.approx(0.0, abs=1e-3)


def test_close_leaves_the_robot_commanded_to_zero_and_is_idempotent(base: BaseDriver, rig: Rig) -> None:
    """close() on a moving robot leaves the world commanded to v = w = 0; the robot comes to
    rest; a second close() is harmless."""
    drive(rig, base, 0.2, 0.3, 1.5)
    assert rig.truth()[1] > 0.1
    base.close()
    assert wait_for(lambda: rig.world_command() == (0.0, 0.0))
    rig.sim_wait(1.0)
    assert rig.truth()[1:] == (0.0, 0.0)
    base.close()
    assert rig.world_command() == (0.0, 0.0)


def test_commands_after_close_do_not_move_the_robot(
    base: BaseDriver, rig: Rig, base_kind: str, request: pytest.FixtureRequest
) -> None:
    """agent.ports: close() stops and *disables the motors*. A velocity command (or stop())
    after close neither raises nor moves the robot."""
    base.close()
    start = rig.truth()[0]
    rig.sim_wait(1.5, lambda: base.command_velocity(0.2, 0.3))
    base.stop()
    pose, v_true, _ = rig.truth()
    assert v_true == 0.0 and start.distance_to(pose) < 1e-6


@pytest.mark.parametrize("bad", [math.nan, math.inf], ids=["nan", "inf"])
def test_non_finite_command_does_not_drive(
    base: BaseDriver, rig: Rig, base_kind: str, request: pytest.FixtureRequest, bad: float
) -> None:
    """agent.ports: a driver fails safe. A non-finite speed (a NaN from a bad estimate) must not
    make the robot drive: the P2OS driver turns it into zero."""
    drive(rig, base, bad, 0.0, 1.5)
    assert abs(rig.truth()[1]) < 1e-6


# --------------------------------------------------------------------------------------------
# Lasers
# --------------------------------------------------------------------------------------------


def robot_frame_points(scan: LaserScan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bearings (rad) and x, y (m) of every beam's return in the robot frame."""
    m = scan.mount
    b = scan.bearings_rad + m.theta_rad
    x = m.x_m + scan.ranges_m * np.cos(b)
    y = m.y_m + scan.ranges_m * np.sin(b)
    return b, x, y


def test_scans_have_the_configured_beams_over_the_fov(laser: LaserDriver, rig: Rig) -> None:
    """181 beams from -90 to +90 deg (1 deg) in the robot frame, ranges in metres within
    [0, max_range_m], one flag per beam, no-return beams at max range; poll() never blocks,
    no fault while streaming."""
    assert isinstance(laser, LaserDriver)
    scans = gather(laser.poll, 2)
    assert scans
    assert laser.fault is None
    for scan in scans:
        b = scan.bearings_rad + scan.mount.theta_rad
        assert len(scan.ranges_m) == BEAMS
        assert b[0] == pytest.approx(-FOV_RAD / 2) and b[-1] == pytest.approx(FOV_RAD / 2)
        assert scan.angle_increment_rad == pytest.approx(FOV_RAD / (BEAMS - 1))
        r = np.asarray(scan.ranges_m)
        assert np.isfinite(r).all() and (r >= 0.0).all() and (r <= scan.max_range_m).all()
        assert scan.flags is not None and len(scan.flags) == BEAMS
        no_return = np.asarray(scan.flags) == BeamFlag.NO_RETURN
        assert (r[no_return] == scan.max_range_m).all()


def test_scan_stamps_on_the_injected_clock(laser: LaserDriver, rig: Rig) -> None:
    """Scans are stamped on the rig's clock (the world's time for the simulated laser), strictly
    increasing, fresh."""
    scans = gather(laser.poll, 4)
    assert len(scans) >= 4
    check_stamps([s.stamp_s for s in scans], rig, T0_S, strict=True)


def test_walls_read_at_their_known_distances(laser: LaserDriver, rig: Rig) -> None:
    """The slab 2 m ahead, the wall 1.95 m to the right (-90 deg) and 3.95 m to the left (+90 deg)
    read within a few cm in the robot frame; beams that pass the slab and reach nothing within
    range are flagged NO_RETURN."""
    scan = gather(laser.poll, 1)[-1]
    b, x, y = robot_frame_points(scan)
    deg = np.degrees(b)
    front = np.abs(deg) <= 5.0
    assert np.median(x[front]) == pytest.approx(FRONT_M, abs=WALL_TOL_M)
    assert (np.abs(x[front] - FRONT_M) < WALL_TOL_M + 0.02).all()
    right, left = np.argmin(np.abs(deg + 90.0)), np.argmin(np.abs(deg - 90.0))
    assert y[right] == pytest.approx(-RIGHT_M, abs=WALL_TOL_M)
    assert y[left] == pytest.approx(LEFT_M, abs=WALL_TOL_M)
    assert scan.flags is not None
    band = (deg >= NO_RETURN_DEG[0]) & (deg <= NO_RETURN_DEG[1])
    assert band.sum() >= 9
    assert (np.asarray(scan.flags)[band] == BeamFlag.NO_RETURN).all()
    hits = np.asarray(scan.flags)[front | (np.abs(deg) >= 35.0)]
    assert (hits == BeamFlag.OK).all()


def test_laser_close_stops_the_stream_and_is_idempotent(
    laser: LaserDriver, rig: Rig, laser_kind: str, request: pytest.FixtureRequest
) -> None:
    """agent.ports: close() stops streaming. After close no new scan is delivered; a second
    close() is harmless."""
    assert gather(laser.poll, 1)
    laser.close()
    laser.close()
    laser.poll()
    rig.sim_wait(0.6)
    assert laser.poll() == []


def test_scan_stamp_is_when_its_ranges_were_measured(laser: LaserDriver, rig: Rig) -> None:
    """Driving at 0.3 m/s towards the slab, each scan's front range is the slab's distance from
    where the robot truly was at the scan's stamp, within 5 cm (0.1 s of travel, noise, mount):
    what SLAM relies on when it pairs a scan with the odometry at its stamp."""
    v = LIMITS.max_v_mps
    scans: list[LaserScan] = []

    def step() -> None:
        rig.command(v, 0.0)
        scans.extend(laser.poll())

    rig.sim_wait(3.0, step)
    hist = np.array(rig.history)
    errors = []
    for scan in scans:
        t = scan.stamp_s
        if not hist[0, 0] <= t <= hist[-1, 0] or np.interp(t, hist[:, 0], hist[:, 2]) < v - 0.005:
            continue  # still accelerating: the range changes at another rate
        b, x, _ = robot_frame_points(scan)
        measured = float(np.median(x[np.abs(np.degrees(b)) <= 3.0]))
        errors.append(measured - (SLAB_X0_M - float(np.interp(t, hist[:, 0], hist[:, 1]))))
    assert len(errors) >= 5
    assert max(abs(e) for e in errors) < 0.05, errors


# --------------------------------------------------------------------------------------------
# The clock the multi-process simulation injects into the real drivers
# --------------------------------------------------------------------------------------------


def test_multiprocess_sim_clock_never_goes_back(monkeypatch: pytest.MonkeyPatch) -> None:
    """agent.ports.Clock: never goes back. The rig above uses a clock that cannot; this is the one
    the agent process of a multi-process simulation gives the P2OS and SICK drivers, with the
    world's frames 100 ms apart in simulated time and the second one 50 ms late."""
    from sim_agent.run import agent_process

    wall = [100.0]
    monkeypatch.setattr(time, "monotonic", lambda: wall[0])  # the module SimClock reads
    clock = agent_process.SimClock(1.0)
    clock.frame(1.0)
    wall[0] += 0.15  # the frame of t = 1.1 s arrives 0.15 s of wall time later
    before = clock.now()
    clock.frame(1.1)
    assert clock.now() >= before
