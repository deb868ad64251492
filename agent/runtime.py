"""The runner: the only place where the agent core meets effects.

Each tick it drains the drivers and the bus (whose callbacks only enqueue into bounded
queues), calls the pure :func:`agent.core.step.step`, and dispatches the outputs: velocity to
the base, camera pan to the camera, messages to the bus, items to the visualizer. The same
``AgentRunner.tick`` is called by the wall-clock loop on a robot, by the sim-frame loop in
multi-process simulation and by the lock-step simulator.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from agent.core.step import AgentState, Inputs, Outputs, step, team_map
from agent.estimation.occupancy import to_occupancy_grid
from agent.maps.ros import save_ros_map
from agent.ports import BaseDriver, CameraDriver, LaserDriver
from agent.protocol.messages import Message
from agent.types import RobotId
from agent.viz.events import VizItem

log = logging.getLogger(__name__)


def save_team_map(state: AgentState, yaml_path: Path) -> Path | None:
    """Write the agent's SLAM team map (its own merged with its teammates') as a ROS map
    (``.yaml`` + ``.pgm``); None when the agent ran without SLAM."""
    merged = team_map(state)
    if merged is None:
        return None
    yaml_path.parent.mkdir(parents=True, exist_ok=True)
    me = state.ctx.me
    out = save_ros_map(to_occupancy_grid(merged, name=f"{me.role.value}{me.number}"), yaml_path)
    log.warning("%s: SLAM team map written to %s", me, out)
    return out


def map_path_for(path: Path, me: RobotId, several: bool) -> Path:
    """Where one robot writes ``--save-map PATH``: PATH itself for a single agent, else
    ``PATH-stem.pursuerN.yaml`` so the robots of one game do not overwrite each other."""
    if not several:
        return path.with_suffix(".yaml")
    return path.with_name(f"{path.stem}.{me.role.value}{me.number}.yaml")


@dataclass(slots=True)
class Inbox:
    """What a bus delivered since the last drain."""

    messages: list[Message] = field(default_factory=list)
    lost: list[RobotId] = field(default_factory=list)


class Bus(Protocol):
    """Team communication as the runner sees it (Zenoh on robots, in-memory in lock-step)."""

    def publish(self, msg: Message) -> None: ...

    def drain(self) -> Inbox: ...

    def close(self) -> None: ...


class Visualizer(Protocol):
    """Where visual items go; must never block or raise into the loop."""

    def log(self, tick: int, now: float, items: tuple[VizItem, ...]) -> None: ...

    def close(self) -> None: ...


class NullViz:
    """Visualization off."""

    def log(self, tick: int, now: float, items: tuple[VizItem, ...]) -> None:
        return None

    def close(self) -> None:
        return None


class AgentRunner:
    """Holds one agent's state and its adapters; ``tick(now)`` runs one control cycle."""

    def __init__(
        self,
        state: AgentState,
        base: BaseDriver,
        laser: LaserDriver | None,
        camera: CameraDriver | None,
        bus: Bus,
        viz: Visualizer | None = None,
    ) -> None:
        self.state = state
        self.base, self.laser, self.camera, self.bus = base, laser, camera, bus
        self.viz: Visualizer = viz or NullViz()
        self.step_times_s: list[float] = []
        self.last_outputs: Outputs | None = None

    def tick(self, now: float) -> Outputs:
        inbox = self.bus.drain()
        faults = tuple(
            f"{name}: {d.fault}"
            for name, d in (("base", self.base), ("laser", self.laser), ("camera", self.camera))
            if d is not None and d.fault
        )
        inputs = Inputs(
            odometry=tuple(self.base.poll()),
            scans=tuple(self.laser.poll()) if self.laser else (),
            detections=tuple(self.camera.poll()) if self.camera else (),
            messages=tuple(inbox.messages),
            peers_lost=tuple(inbox.lost),
            faults=faults,
        )
        t0 = time.perf_counter()
        self.state, out = step(self.state, inputs, now)
        self.step_times_s.append(time.perf_counter() - t0)
        self.base.command_velocity(*out.command)
        if self.camera is not None:
            self.camera.point(out.camera_pan_rad, 0.0, 0.0)
        for m in out.publish:
            self.bus.publish(m)
        for level, text in out.log:
            log.log(logging.WARNING if level == "WARN" else logging.INFO, "%s: %s", self.state.ctx.me, text)
        try:
            self.viz.log(self.state.tick, now, out.viz)
        except Exception:  # visualization must never break the control loop
            log.exception("visualizer failed; continuing")
        self.last_outputs = out
        return out

    def close(self) -> None:
        """Stop the robot and release everything, whatever fails on the way."""
        for closer in (self.base.stop, self.base.close, *(d.close for d in (self.laser, self.camera) if d)):
            try:
                closer()
            except Exception:
                log.exception("error while closing a driver")
        for c in (self.bus.close, self.viz.close):
            try:
                c()
            except Exception:
                log.exception("error while closing")


def run_realtime(runner: AgentRunner, period_s: float, stop: threading.Event) -> None:
    """Tick at a fixed period on the monotonic clock until ``stop`` is set (robot mode)."""
    t0 = time.monotonic()
    k = 0
    while not stop.is_set():
        now = time.monotonic() - t0
        runner.tick(now)
        k += 1
        delay = t0 + k * period_s - time.monotonic()
        if delay < 0:
            k = int((time.monotonic() - t0) / period_s) + 1  # overran: skip, don't burst
            continue
        stop.wait(delay)
