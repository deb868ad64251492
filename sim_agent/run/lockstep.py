"""Lock-step games: world and agents in one process, stepped together, no Zenoh.

Each cycle: the world advances 100 ms, sensors are handed to each robot's simulated drivers,
every agent runs one tick (in id order), and the messages they published are delivered for
the next cycle. Pursuers get the map :func:`agent.wiring.agent_map` gives them (the prior
map, or none: they start blank); the world and the evader know the building. Every agent's
clock is the world's time (:class:`WorldClock`) and no decision reads a wall clock, so the
same seed gives the same game bit for bit, as fast as the CPU allows.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import partial

import numpy as np

from agent.config import Config
from agent.maps.grid import OccupancyGrid
from agent.maps.loader import load_map
from agent.ports import Clock, Visualizer
from agent.runtime import AgentRunner
from agent.types import Pose2, RobotId, Role
from agent.wiring import Drivers, RunMode, agent_map, build_runner
from sim_agent.drivers.memory_bus import MemoryHub
from sim_agent.drivers.simulated import RobotIO, SimBase, SimCamera, SimLaser
from sim_agent.world import scenario
from sim_agent.world.referee import GameResult, Referee
from sim_agent.world.simulator import World


@dataclass(frozen=True, slots=True)
class Progress:
    """What a progress callback sees every simulated second."""

    sim_time_s: float
    phases: dict[RobotId, str]
    distances_m: dict[RobotId, float]
    explored: float | None = None  # exploration-only games: the explored fraction so far


def setup_world(config: Config, grid: OccupancyGrid) -> tuple[World, dict[RobotId, Pose2]]:
    """The world of a game: robots at their seeded start poses."""
    rng = np.random.default_rng(config.sim.seed)
    robots = scenario.game_team(config)
    starts = scenario.start_poses(grid, robots, rng, config.robot.radius_m, config.game.clearance_margin_m)
    placed = [(r, starts[r]) for r in robots]
    world = World(grid, placed, config.sim, config.robot, rng, config.game.marker_hues)
    return world, starts


class WorldClock:
    """:class:`agent.ports.Clock` on the world's simulated time: every agent's clock here."""

    def __init__(self, world: World) -> None:
        self.world = world

    def now(self) -> float:
        return self.world.time_s


def _sim_drivers(io: RobotIO, rid: RobotId, _clock: Clock) -> Drivers:
    """The simulated drivers of one robot (they pass on the world's stamps: no clock of their own)."""
    camera = SimCamera(io) if rid.role is Role.PURSUER else None
    return Drivers(SimBase(io), SimLaser(io), camera)


class LockstepGame:
    """A whole game in one process; ``run()`` plays it to the end."""

    def __init__(
        self,
        config: Config,
        localization: str = "truth",
        viz: Visualizer | None = None,
        world_viz: Callable[[World], None] | None = None,
    ) -> None:
        self.grid = load_map(config.game.map, config.sim.map_resolution_m)
        config = scenario.with_game_area(config, self.grid)
        self.config = config
        self.world, starts = setup_world(config, self.grid)
        self.hub = MemoryHub(config.game.game_id)
        self.referee = Referee(config, self.world, config.game.map, starts)
        self.world_viz = world_viz
        self.clock = WorldClock(self.world)
        self.ios: dict[RobotId, RobotIO] = {}
        self.runners: dict[RobotId, AgentRunner] = {}
        self.starts = starts
        team_seeds = [(p.x_m, p.y_m) for r, p in starts.items() if r.role is Role.PURSUER]
        for rid in sorted(self.world.robots):
            start = scenario.agent_start(config, rid, starts[rid])
            # in its own frame a pursuer knows only where it is itself
            seeds = [(start.x_m, start.y_m)] if scenario.own_frame(config, rid) else team_seeds
            io = RobotIO(
                send_velocity=partial(self.world.command, rid),
                send_pan=partial(self.world.set_camera_pan, rid),
            )
            self.ios[rid] = io
            given = agent_map(config, rid, self.grid)
            self.runners[rid] = build_runner(
                RunMode.LOCKSTEP,
                scenario.agent_config(config, rid),
                rid,
                given,
                start,
                localization=localization,
                open_drivers=partial(_sim_drivers, io, rid),
                open_bus=partial(self.hub.endpoint, rid),
                clock=self.clock,
                viz=viz,
                seeds=seeds,
            )

    def kill(self, rid: RobotId) -> None:
        """Remove a robot's agent mid-game (its process died)."""
        self.runners.pop(rid)
        self.hub.remove(rid)
        self.world.deactivate(rid)

    def cycle(self) -> None:
        w = self.world
        w.step()
        laser, camera = w.laser_due(), w.camera_due()
        for rid, io in self.ios.items():
            if rid not in self.runners:
                continue
            io.odometry.append(scenario.agent_odometry(self.config, rid, self.starts[rid], w.odometry(rid)))
            if laser:
                io.scans.append(w.scan(rid))
            if camera and rid.role is Role.PURSUER:
                seen = w.camera(rid)
                if seen is not None:
                    io.camera.append(seen)
        over = self.referee.check()
        if over is not None:  # time-out or explored: the world tells every agent
            self.hub.post(over.sender, over)
        for rid in sorted(self.runners):
            self.runners[rid].tick(self.clock.now())
        self.referee.observe(self.hub.flush())
        if self.world_viz is not None:
            self.world_viz(w)

    def run(self, progress: Callable[[Progress], None] | None = None) -> GameResult:
        """Play until someone announces the end (capture, explored or time-out)."""
        while self.referee.over is None:
            self.cycle()
            if progress is not None and self.world.steps % 10 == 0:
                ref, w = self.referee, self.world
                explored = ref.coverage.fraction() if ref.explore else None  # scored anyway
                progress(Progress(w.time_s, dict(ref.phases), w.evader_distances(), explored))
        # one more cycle so every agent hears the announcement and stops where it is
        self.cycle()
        return self.referee.result()
