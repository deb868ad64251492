"""The runner: the only place where the agent core meets effects.

Each tick it drains the drivers and the bus (whose callbacks only enqueue into bounded
queues), calls the pure :func:`agent.core.step.step`, and dispatches the outputs: velocity to
the base, camera pan to the camera, messages to the bus, items to the visualizer. The same
``AgentRunner.tick`` is called by the wall-clock loop on a robot, by the sim-frame loop in
multi-process simulation and by the lock-step simulator; :mod:`agent.wiring` builds the runner
for each of them. The runner keeps running statistics of the core's step time, bounded however
long a robot runs.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from agent.core.fold import team_map
from agent.core.state import AgentState, Inputs, Outputs
from agent.core.step import step
from agent.estimation.occupancy import to_occupancy_grid
from agent.maps.ros import save_ros_map
from agent.ports import BaseDriver, Bus, CameraDriver, Clock, LaserDriver, Visualizer
from agent.types import CameraFrame, DetectionSet, LogLevel, RobotId
from agent.viz import game_events
from agent.viz.events import GameEvent, VizItem, event

log = logging.getLogger(__name__)


def save_team_map(state: AgentState, yaml_path: Path) -> Path | None:
    """Write the agent's team map (its own merged with its teammates') as a ROS map
    (``.yaml`` + ``.pgm``) into an existing folder (the CLI checks it before the game);
    None when the agent ran without SLAM."""
    merged = team_map(state)
    if merged is None:
        return None
    me = state.ctx.me
    out = save_ros_map(to_occupancy_grid(merged, name=f"{me.role.value}{me.number}"), yaml_path)
    log.warning("%s: team map written to %s", me, out)
    return out


def map_path_for(path: Path, me: RobotId, several: bool) -> Path:
    """Where one robot writes ``--save-map PATH``: PATH itself for a single agent, else
    ``PATH-stem.pursuerN.yaml`` so the robots of one game do not overwrite each other."""
    if not several:
        return path.with_suffix(".yaml")
    return path.with_name(f"{path.stem}.{me.role.value}{me.number}.yaml")


class NullViz:
    """Visualization off."""

    def log(self, tick: int, now: float, items: tuple[VizItem, ...]) -> None:
        return None

    def close(self) -> None:
        return None


STEP_WINDOW = 4096
"""Step times kept for percentiles: the last 4096 ticks (6.8 min at 10 Hz; all of a 300-s game)."""


class StepTimes:
    """Running statistics of the core's step time (s): count, mean and max over every tick,
    percentiles over the last ``window`` ticks (``recent_s``). Fixed size, however long it runs."""

    __slots__ = ("count", "max_s", "recent_s", "total_s")

    def __init__(self, window: int = STEP_WINDOW) -> None:
        self.count = 0
        self.total_s = 0.0
        self.max_s = 0.0
        self.recent_s: deque[float] = deque(maxlen=window)

    def add(self, step_s: float) -> None:
        self.count += 1
        self.total_s += step_s
        self.max_s = max(self.max_s, step_s)
        self.recent_s.append(step_s)

    @property
    def mean_s(self) -> float:
        return self.total_s / self.count if self.count else 0.0

    def percentile_s(self, q: float) -> float:
        """The ``q``-th percentile (0..100) of the recent step times (0 before the first tick)."""
        return float(np.percentile(np.asarray(self.recent_s), q)) if self.recent_s else 0.0


class AgentRunner:
    """Holds one agent's state, its adapters and its clock; ``tick(now)`` runs one control cycle.

    ``now`` is a time on ``clock``, the clock the agent's drivers stamp their readings on (the
    robot loop reads it; the simulations tick at the world time they were handed, which is what
    their clock reads). Build runners with :func:`agent.wiring.build_runner`.
    """

    def __init__(
        self,
        state: AgentState,
        base: BaseDriver,
        laser: LaserDriver | None,
        camera: CameraDriver | None,
        bus: Bus,
        viz: Visualizer | None = None,
        *,
        clock: Clock,
    ) -> None:
        self.state = state
        self.base, self.laser, self.camera, self.bus = base, laser, camera, bus
        self.viz: Visualizer = viz or NullViz()
        self.clock = clock
        self.step_times = StepTimes()
        self.last_outputs: Outputs | None = None
        self._faults: tuple[str, ...] = ()  # the driver faults last logged (logged on change only)
        self._camera_shown_s = -1e9  # when the viewer last got a camera image

    def tick(self, now: float) -> Outputs:
        inbox = self.bus.drain()
        faults = tuple(
            f"{name}: {d.fault}"
            for name, d in (("base", self.base), ("laser", self.laser), ("camera", self.camera))
            if d is not None and d.fault
        )
        seen = self.camera.poll() if self.camera else []
        inputs = Inputs(
            odometry=tuple(self.base.poll()),
            scans=tuple(self.laser.poll()) if self.laser else (),
            frames=tuple(f for f in seen if isinstance(f, CameraFrame)),
            detections=tuple(d for d in seen if isinstance(d, DetectionSet)),
            messages=tuple(inbox.messages),
            peers_lost=tuple(inbox.lost),
            faults=faults,
        )
        t0 = time.perf_counter()
        before = self.state
        self.state, out = step(self.state, inputs, now)
        self.step_times.add(time.perf_counter() - t0)
        self.base.command_velocity(*out.command)
        if self.camera is not None:
            self.camera.point(out.camera_pan_rad, 0.0, 0.0)
        for m in out.publish:
            self.bus.publish(m)
        fault_items = self._log(out, faults)
        try:
            if not isinstance(self.viz, NullViz):
                self.viz.log(self.state.tick, now, out.viz + fault_items + self._shown(before, inputs, now))
        except Exception:  # visualization must never break the control loop
            log.exception("visualizer failed; continuing")
        self.last_outputs = out
        return out

    def _log(self, out: Outputs, faults: tuple[str, ...]) -> tuple[VizItem, ...]:
        """The core's log lines, with its per-tick driver-fault lines collapsed into one line per
        change of the fault set (a laser initialising is one line, not one a tick)."""
        me = self.state.ctx.me
        for level, text in out.log:
            if text.startswith("driver fault: "):
                continue
            level_no = logging.WARNING if level is LogLevel.WARN else logging.INFO
            log.log(level_no, "%s: %s", me, text)
        if faults == self._faults:
            return ()
        gone = [f for f in self._faults if f not in faults]
        self._faults = faults
        text = "driver fault: " + "; ".join(faults) if faults else "driver faults cleared: " + "; ".join(gone)
        log.log(logging.WARNING if faults else logging.INFO, "%s: %s", me, text)
        return (event(GameEvent.FAULT, str(me), text, "WARN" if faults else "INFO"),)

    def _shown(self, before: AgentState, inputs: Inputs, now: float) -> tuple[VizItem, ...]:
        """What the viewer gets beyond the core's items: the events of this tick's change of
        state, and a downscaled camera image a few times a second."""
        shown: tuple[VizItem, ...] = game_events.transitions(before, self.state)
        if inputs.frames and now - self._camera_shown_s >= game_events.CAMERA_PERIOD_S:
            self._camera_shown_s = now
            me = self.state.ctx.me
            path = f"cameras/{me.role.value}{me.number}/image"
            shown += (game_events.camera_image(path, inputs.frames[-1].image),)
        return shown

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
    """Tick at a fixed period on the runner's clock until ``stop`` is set (robot mode; the
    clock must run at wall speed, as :class:`agent.clock.MonotonicClock` does)."""
    clock = runner.clock
    t0 = clock.now()
    k = 0
    while not stop.is_set():
        runner.tick(clock.now())
        k += 1
        delay = t0 + k * period_s - clock.now()
        if delay < 0:
            k = int((clock.now() - t0) / period_s) + 1  # overran: skip, don't burst
            continue
        stop.wait(delay)
