"""The composition root: one agent put together, the same way in every run mode.

Robot mode (:mod:`agent.robot`), an agent process of the multi-process simulation
(``sim_agent.run.agent_process``) and the lock-step simulator (``sim_agent.run.lockstep``)
differ only in what they plug in here: the drivers, the bus, the visualizer and the clock.
:func:`build_runner` builds the agent's context and initial state, has the mode's drivers
opened on the agent's clock and hands that same clock to the runner, so the drivers' stamps
and the runner's ``now`` cannot be on different clocks.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum

from agent.clock import MonotonicClock
from agent.config import Config
from agent.core.state import build_context, initial_state
from agent.maps.grid import OccupancyGrid
from agent.maps.loader import load_map
from agent.ports import BaseDriver, Bus, CameraDriver, Clock, LaserDriver, Visualizer
from agent.runtime import AgentRunner
from agent.types import Point, Pose2, RobotId, Role

log = logging.getLogger(__name__)


class RunMode(StrEnum):
    """How an agent runs: what drives it and whose clock it ticks on."""

    ROBOT = "robot"
    """Real hardware (or MobileSim) over Zenoh, on the host's monotonic clock."""
    SIM_PROCESS = "sim-process"
    """One agent process attached to a world process over Zenoh, on the world's clock."""
    LOCKSTEP = "lockstep"
    """World and agents in one process, stepped together, on the world's clock."""


@dataclass(frozen=True, slots=True)
class Drivers:
    """The devices a mode plugs in: a base, and a laser and a camera if it has them."""

    base: BaseDriver
    laser: LaserDriver | None = None
    camera: CameraDriver | None = None

    def close(self) -> None:
        """Close every driver (camera, laser, base), whatever fails on the way."""
        for d in (self.camera, self.laser, self.base):
            if d is None:
                continue
            try:
                d.close()
            except Exception:
                log.exception("error while closing a driver")


def agent_map(config: Config, me: RobotId, world: OccupancyGrid | None = None) -> OccupancyGrid | None:
    """The map an agent is given before the game (None: it starts blank and maps).

    Pursuers get ``game.prior_map`` when one is configured, else nothing: the paper's scenario,
    every pursuer "at a different position with a blank map". The evader knows its own building
    (the paper's evader does): the world's map in simulation (``world``), the prior on a robot.
    Raises :class:`agent.maps.aria.MapFormatError` (or ValueError) for a bad prior map.
    """
    if config.game.prior_map is not None:
        return load_map(config.game.prior_map, config.sim.map_resolution_m)
    if me.role is Role.EVADER:
        return world
    return None


OpenDrivers = Callable[[Clock], Drivers]
"""A mode's drivers, opened on the clock they are given (the agent's): every driver that stamps
readings must take its time from it. If opening fails half-way, it closes what it opened."""


def default_clock(mode: RunMode) -> Clock:
    """The clock of a mode that brings none: robots run on the host's monotonic clock; the
    simulations have no default (they must pass the world's)."""
    if mode is RunMode.ROBOT:
        return MonotonicClock()
    raise ValueError(f"{mode} runs on the world's clock: pass it as clock=")


def build_runner(
    mode: RunMode,
    config: Config,
    me: RobotId,
    grid: OccupancyGrid | None,
    start: Pose2,
    *,
    localization: str,
    open_drivers: OpenDrivers,
    open_bus: Callable[[], Bus],
    clock: Clock | None = None,
    viz: Visualizer | None = None,
    seeds: list[Point] | None = None,
) -> AgentRunner:
    """One agent, ready to tick: context and initial state of ``me`` starting at ``start`` on
    ``grid`` (the map it was given, :func:`agent_map`; None: a blank map it builds), the
    drivers ``open_drivers`` makes on ``clock`` (the mode's default when None), the bus of
    ``open_bus`` and the visualizer; the runner ticks on the same ``clock``.

    ``seeds`` are the points the planning graph is grown from (default: the start position).
    Order: context first (pure), then the drivers, then the bus, so a robot joins the team
    (its liveliness token) only once its devices are up; the drivers are closed again if the
    bus or the runner cannot be made. The visualizer stays the caller's to close until the
    runner exists (then the runner closes it, the drivers and the bus).
    """
    clock = clock if clock is not None else default_clock(mode)
    ctx = build_context(me, config, grid, start, localization, config.sim.seed, seeds=seeds)
    if viz is None:  # no one watches: draw nothing (the team map's merge alone is ~10 % of a step)
        ctx = replace(ctx, viz=replace(ctx.viz, drawn=False))
    state = initial_state(ctx)
    drivers = open_drivers(clock)
    try:
        bus = open_bus()
        runner = AgentRunner(state, drivers.base, drivers.laser, drivers.camera, bus, viz, clock=clock)
    except BaseException:
        drivers.close()
        raise
    log.info(
        "%s: %s agent, base %s, laser %s, camera %s",
        me,
        mode.value,
        type(drivers.base).__name__,
        type(drivers.laser).__name__ if drivers.laser is not None else "none",
        type(drivers.camera).__name__ if drivers.camera is not None else "none",
    )
    return runner
