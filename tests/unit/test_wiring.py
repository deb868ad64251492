"""The composition root, the Zenoh flags, the clocks and the runner's bounded step times."""

from __future__ import annotations

import time

import pytest

from agent.cli import build_parser
from agent.clock import MonotonicClock
from agent.config import load_config
from agent.maps.loader import load_map
from agent.ports import Clock, Inbox
from agent.protocol.messages import Message
from agent.runtime import StepTimes
from agent.transport.session import ZenohFlags
from agent.types import Odometry, Pose2, RobotId, Role
from agent.wiring import Drivers, RunMode, build_runner, default_clock
from sim_agent.drivers.simulated import RobotIO, SimBase, SimLaser

P1 = RobotId(Role.PURSUER, 1)


class FixedClock:
    def __init__(self, t_s: float) -> None:
        self.t_s = t_s

    def now(self) -> float:
        return self.t_s


class NoBus:
    def __init__(self) -> None:
        self.closed = False

    def publish(self, msg: Message) -> None:
        pass

    def drain(self) -> Inbox:
        return Inbox()

    def close(self) -> None:
        self.closed = True


def _io() -> RobotIO:
    return RobotIO(send_velocity=lambda v, w: None, send_pan=lambda p: None)


def test_drivers_are_opened_on_the_runners_clock() -> None:
    """build_runner hands its one clock to the mode's drivers and keeps it for the runner."""
    seen: list[Clock] = []
    io = _io()

    def open_drivers(clock: Clock) -> Drivers:
        seen.append(clock)
        return Drivers(SimBase(io), SimLaser(io))

    clock = FixedClock(12.5)
    grid = load_map("corridor")
    runner = build_runner(
        RunMode.SIM_PROCESS,
        load_config(None),
        P1,
        grid,
        Pose2(1.0, 1.0, 0.0),
        localization="truth",
        open_drivers=open_drivers,
        open_bus=NoBus,
        clock=clock,
    )
    assert seen == [clock] and runner.clock is clock
    assert runner.camera is None and runner.state.ctx.me == P1


def test_drivers_are_closed_when_the_bus_cannot_be_opened() -> None:
    closed: list[str] = []

    class Base(SimBase):
        def close(self) -> None:
            closed.append("base")

    def no_bus() -> NoBus:
        raise RuntimeError("no network")

    with pytest.raises(RuntimeError, match="no network"):
        build_runner(
            RunMode.LOCKSTEP,
            load_config(None),
            P1,
            load_map("corridor"),
            Pose2(1.0, 1.0, 0.0),
            localization="truth",
            open_drivers=lambda clock: Drivers(Base(_io())),
            open_bus=no_bus,
            clock=FixedClock(0.0),
        )
    assert closed == ["base"]


def test_only_robots_have_a_default_clock() -> None:
    clock = default_clock(RunMode.ROBOT)
    assert isinstance(clock, MonotonicClock) and isinstance(clock, Clock)
    # it advances as the monotonic clock (the drivers' timers), on the team's origin
    assert abs((clock.now() - time.monotonic()) - (time.time() - time.monotonic())) < 1.0
    for mode in (RunMode.SIM_PROCESS, RunMode.LOCKSTEP):
        with pytest.raises(ValueError, match="world's clock"):
            default_clock(mode)


def test_step_times_stay_bounded() -> None:
    st = StepTimes(window=4)
    assert st.mean_s == 0.0 and st.percentile_s(99) == 0.0
    for k in range(1, 11):
        st.add(k * 1e-3)
    assert st.count == 10 and st.max_s == pytest.approx(0.010)
    assert st.mean_s == pytest.approx(0.0055)
    assert list(st.recent_s) == pytest.approx([0.007, 0.008, 0.009, 0.010])
    assert st.percentile_s(50) == pytest.approx(0.0085)


def test_zenoh_flags_from_the_command_line_over_the_config_table() -> None:
    args = build_parser().parse_args(
        ["--role", "pursuer", "--id", "1", "-m", "client", "-e", "tcp/10.0.0.11:7447", "-e",
         "tcp/10.0.0.12:7447", "-l", "tcp/0.0.0.0:7448", "--no-multicast-scouting",
         "--cfg", "transport/link/tx/lease:3000"]
    )
    flags = ZenohFlags.from_args(args)
    assert flags == ZenohFlags(
        mode="client",
        connect=("tcp/10.0.0.11:7447", "tcp/10.0.0.12:7447"),
        listen=("tcp/0.0.0.0:7448",),
        no_multicast_scouting=True,
        cfg=("transport/link/tx/lease:3000",),
    )
    conf = flags.config({"transport/link/tx/lease": 2000, "mode": "peer"})
    assert conf.get_json("mode") == '"client"'  # flags over the [zenoh] table
    assert conf.get_json("connect/endpoints") == '["tcp/10.0.0.11:7447","tcp/10.0.0.12:7447"]'
    assert conf.get_json("listen/endpoints") == '["tcp/0.0.0.0:7448"]'
    assert conf.get_json("scouting/multicast/enabled") == "false"
    assert conf.get_json("transport/link/tx/lease") == "3000"  # --cfg last
    with pytest.raises(ValueError, match="KEY:VALUE"):
        ZenohFlags(cfg=("no-colon",)).config()


class Recorder:
    def __init__(self) -> None:
        self.items: list[object] = []

    def log(self, tick: int, now: float, items: tuple[object, ...]) -> None:
        self.items.extend(items)

    def close(self) -> None:
        pass


@pytest.mark.parametrize("watched", [False, True])
def test_nothing_is_drawn_unless_a_visualizer_is_attached(watched: bool) -> None:
    """Without a viewer the core makes no viz items (the team-map merge is not paid for)."""
    io = _io()
    rec = Recorder()
    runner = build_runner(
        RunMode.LOCKSTEP,
        load_config(None),
        P1,
        load_map("corridor"),
        Pose2(1.0, 1.0, 0.0),
        localization="truth",
        open_drivers=lambda clock: Drivers(SimBase(io), SimLaser(io)),
        open_bus=NoBus,
        clock=FixedClock(0.0),
        viz=rec if watched else None,
    )
    io.odometry.append(Odometry(0.0, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, Pose2(1.0, 1.0, 0.0)))
    out = runner.tick(0.0)
    assert runner.state.pose is not None
    assert runner.state.ctx.viz.drawn is watched
    assert bool(out.viz) is watched
    assert bool(rec.items) is watched


def test_the_robot_clock_is_monotonic_on_the_teams_time_origin() -> None:
    """Two robots' stamps must be comparable: the robot clock counts from the Unix epoch (not
    the host's boot, as time.monotonic does) and still never goes back."""
    import time

    clock = MonotonicClock()
    a = clock.now()
    assert abs(a - time.time()) < 1.0
    assert abs(a - time.monotonic()) > 1e6  # not seconds since boot
    assert clock.now() >= a and MonotonicClock().now() >= a  # one origin for every instance
