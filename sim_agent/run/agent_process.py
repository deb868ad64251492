"""One agent with simulated drivers, attached over Zenoh to a running world process.

``pe-agent --sim --role pursuer --id 1``: the same core, runner and Zenoh bus as on a robot;
only the drivers differ (:func:`agent.wiring.build_runner` puts it together). A pursuer gets
the map :func:`agent.wiring.agent_map` gives it (the prior map, or none: it starts blank), the
evader the world's building. The world's sensor frames are the clock: the runner ticks once
per frame at the frame's simulated time, so a slow host slows the game instead of breaking it;
drivers that stamp readings themselves (the P2OS and SICK drivers on the world's emulators)
stamp on :class:`SimClock`, the agent's clock.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import sys
import threading
import time
from functools import partial
from pathlib import Path

import zenoh

from agent.config import Config
from agent.drivers.p2os import MobileSimLaser, P2osBase
from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver
from agent.maps.loader import load_map
from agent.ports import BaseDriver, Clock, LaserDriver, Visualizer
from agent.protocol import keys
from agent.runtime import AgentRunner, save_team_map
from agent.transport.zenoh_bus import ZenohBus
from agent.types import RobotId, Role
from agent.wiring import Drivers, RunMode, agent_map, build_runner
from sim_agent.drivers.sensor_frames import FrameError, SensorFrame, decode_frame, encode_command
from sim_agent.drivers.simulated import RobotIO, SimBase, SimCamera, SimLaser
from sim_agent.world import scenario

log = logging.getLogger(__name__)

FRAME_QUEUE = 64
FIRST_FRAME_TIMEOUT_S = 120.0
WAIT_REPORT_S = 3.0  # while no world answers, say so this often
FRAME_GAP_TIMEOUT_S = 10.0
TICKS_AFTER_GAME_OVER = 1


def run_sim_agent(
    config: Config,
    me: RobotId,
    session: zenoh.Session,
    stop: threading.Event,
    localization: str = "truth",
    viz: Visualizer | None = None,
    save_map: Path | None = None,
    report_wait: bool = True,
) -> int:
    """Run until the game is over (0), the world goes silent (1), no world answers in
    FIRST_FRAME_TIMEOUT_S (2) or ``stop`` is set (0); then write the SLAM team map to
    ``save_map``, if given. While no world answers, say so every WAIT_REPORT_S (``report_wait``)."""
    game = config.game.game_id
    frames: queue.Queue[SensorFrame] = queue.Queue(maxsize=FRAME_QUEUE)
    bad = 0

    def on_frame(sample: zenoh.Sample) -> None:
        nonlocal bad
        try:
            f = decode_frame(sample.payload.to_bytes())
        except FrameError:
            bad += 1
            return
        try:
            frames.put_nowait(f)
        except queue.Full:  # the runner fell behind: drop the oldest, keep the newest
            with contextlib.suppress(queue.Empty):
                frames.get_nowait()
            frames.put_nowait(f)

    cmd_pub = session.declare_publisher(keys.sim_topic(game, me, "cmd"), express=True)
    sub = session.declare_subscriber(keys.sim_topic(game, me, "sensors"), on_frame)
    io = RobotIO(
        send_velocity=lambda v, w: cmd_pub.put(encode_command(v, w)),
        send_pan=lambda p: cmd_pub.put(encode_command(pan_rad=p)),
    )
    bus = ZenohBus(session, game, me)
    world_grid = load_map(config.game.map, config.sim.map_resolution_m)
    config = scenario.with_game_area(config, world_grid)
    grid = agent_map(config, me, world_grid)
    world_config = config  # the game as the world plays it (the referee's frame)
    config = scenario.agent_config(config, me)
    runner: AgentRunner | None = None
    clock = SimClock(config.sim.speed)
    after = 0
    last_frame = time.monotonic()
    reported = last_frame
    try:
        while not stop.is_set():
            try:
                f = frames.get(timeout=0.5)
            except queue.Empty:
                now = time.monotonic()
                if runner is None and now - last_frame > FIRST_FRAME_TIMEOUT_S:
                    print(f"pe-agent: error: {me}: no world answered in {FIRST_FRAME_TIMEOUT_S:.0f} s "
                          f"(game {game}); is 'pe-agent --sim --world-only' running with this --game, "
                          "and reachable on -e/--connect?", file=sys.stderr)
                    return 2
                if runner is None and report_wait and now - reported >= WAIT_REPORT_S:
                    reported = now
                    print(f"{me}: waiting for the world of game {game} ({now - last_frame:.0f} s): "
                          f"{_peers(session)}", file=sys.stderr, flush=True)
                if runner is not None and now - last_frame > FRAME_GAP_TIMEOUT_S:
                    log.error("%s: no sensor frames from the world for %.0f s; giving up", me,
                              FRAME_GAP_TIMEOUT_S)
                    return 1
                continue
            last_frame = time.monotonic()
            clock.frame(f.time_s)
            if runner is None:
                runner = build_runner(
                    RunMode.SIM_PROCESS,
                    config,
                    me,
                    grid,
                    scenario.agent_start(world_config, me, f.start),
                    localization=localization,
                    open_drivers=partial(_open_drivers, config, me, f.ports, io, localization == "truth"),
                    open_bus=lambda: bus,  # joined at the start: the world waits for every token
                    clock=clock,
                    viz=viz,
                )
                log.info(
                    "%s: first frame at t=%.1f s, playing (%s, %s)",
                    me,
                    f.time_s,
                    type(runner.base).__name__,
                    type(runner.laser).__name__,
                )
            io.odometry.append(scenario.agent_odometry(world_config, me, f.start, f.odometry))
            if f.scan is not None:
                io.scans.append(f.scan)
            if f.camera is not None:
                io.camera.append(f.camera)
            runner.tick(f.time_s)
            if runner.state.game_over is not None:
                after += 1
                if after >= TICKS_AFTER_GAME_OVER:
                    return 0
        return 0
    finally:
        if runner is not None:
            log.info("%s: %d ticks, bus invalid=%d", me, runner.step_times.count, bus.invalid)
            runner.close()
            if save_map is not None:
                save_team_map(runner.state, save_map)
        else:
            bus.close()
        sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped


def _peers(session: zenoh.Session) -> str:
    """What the session is connected to, for the waiting message."""
    try:
        n = len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))
    except Exception:
        return "no sensor frames yet"
    if n == 0:
        return "no sensor frames yet, and no Zenoh peer connected (check -e/--connect)"
    return f"no sensor frames yet; connected to {n} Zenoh peer(s), none of them serving it yet"


class SimClock:
    """Simulated time now (s), from the last sensor frame's world time and the wall time
    since, at the game's speed: an agent process's :class:`agent.ports.Clock`, the one its
    drivers that stamp data themselves stamp on."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self._sim_s = 0.0
        self._wall_s = time.monotonic()
        self._last_s = 0.0

    def frame(self, sim_s: float) -> None:
        self._sim_s, self._wall_s = sim_s, time.monotonic()

    def now(self) -> float:
        """Never less than a time already handed out (a late frame does not turn it back)."""
        t = max(self._last_s, self._sim_s + (time.monotonic() - self._wall_s) * self.speed)
        self._last_s = t
        return t


def _open_drivers(
    config: Config, me: RobotId, ports: dict[str, str], io: RobotIO, truth: bool, clock: Clock
) -> Drivers:
    """This robot's drivers on ``clock``: base and laser as :func:`_drivers` picks them, and
    the simulated camera of a pursuer."""
    base, laser = _drivers(config, ports, io, truth, clock)
    return Drivers(base, laser, SimCamera(io) if me.role is Role.PURSUER else None)


def _drivers(
    config: Config, ports: dict[str, str], io: RobotIO, truth: bool, clock: Clock
) -> tuple[BaseDriver, LaserDriver]:
    """The simulated drivers, or the real P2OS / SICK drivers on the world's emulators."""
    base: BaseDriver = SimBase(io)
    laser: LaserDriver = SimLaser(io)
    # every driver stamps on the world's clock, as the simulated ones do: SLAM looks up the
    # odometry at each scan's stamp, so scans and odometry must share one clock
    if "base" in ports:
        p2os = P2osBase.open(
            ports["base"],
            clock=clock.now,
            sim_truth=truth,
            max_v_mps=config.robot.max_v_mps,
            max_w_radps=config.robot.max_w_radps,
        )
        base = p2os
        if ports.get("laser") == "mobilesim":
            laser = MobileSimLaser(p2os.connection)
    if ports.get("laser", "").startswith("socket://"):
        laser = SickLmsDriver(SickLmsConfig(port=ports["laser"], resolution_deg=1.0), clock=clock.now)
    return base, laser
