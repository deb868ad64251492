"""The simulator's referee: watches the game, ends it on the time limit, writes the result.

Capture is announced by the robots themselves (the pursuer or evader that measures
d <= r_s); the referee records who announced it and checks it against ground truth
(``true_distance_m``). It announces a time-out as ``world/0``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import agent
from agent.config import Config
from agent.protocol.messages import GameOver, Message, RobotState
from agent.types import RobotId, Role
from sim_agent.world.simulator import World

REFEREE = RobotId(Role.WORLD, 0)


@dataclass(slots=True)
class GameResult:
    """One finished game; the fields of the ``--result-json`` file."""

    captured: bool
    capture_time_s: float | None
    captured_by: str | None
    announced_by: str | None
    reason: str
    sim_time_s: float
    true_distance_m: float | None
    robot_wall_collisions: int
    robot_robot_collisions: int
    robot_robot_contacts: list[dict[str, Any]]
    min_pursuer_separation_m: float | None
    path_length_m: dict[str, float]
    seed: int
    map: str
    pursuers: int
    version: str = agent.__version__
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    def write(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")


class Referee:
    """Decides when the game is over and summarises it."""

    def __init__(self, config: Config, world: World, map_name: str) -> None:
        self.config = config
        self.world = world
        self.map_name = map_name
        self.over: GameOver | None = None
        self.true_distance_m: float | None = None
        self.phases: dict[RobotId, str] = {}

    def observe(self, msgs: list[Message]) -> None:
        """Note robots' phases and the first game-over announcement."""
        for m in msgs:
            if isinstance(m, RobotState):
                self.phases[m.sender] = m.phase
            elif isinstance(m, GameOver) and self.over is None:
                self.over = m
                self.true_distance_m = self._true_distance(m.captured_by)

    def check_time(self) -> GameOver | None:
        """A time-out announcement once sim time reaches the limit (and nothing else ended it)."""
        if self.over is None and self.world.time_s >= self.config.game.max_time_s:
            self.over = GameOver(REFEREE, self.world.time_s, "timeout")
            return self.over
        return None

    def _true_distance(self, rid: RobotId | None) -> float | None:
        if rid is None or rid not in self.world.robots:
            return None
        return self.world.evader_distances().get(rid)

    def result(self) -> GameResult:
        w, over = self.world, self.over
        captured = over is not None and over.reason == "capture"
        sep = w.min_pursuer_separation_m
        return GameResult(
            captured=captured,
            capture_time_s=round(over.stamp_s, 3) if captured and over else None,
            captured_by=str(over.captured_by) if captured and over and over.captured_by else None,
            announced_by=str(over.sender) if over else None,
            reason=over.reason if over else "abort",
            sim_time_s=round(w.time_s, 3),
            true_distance_m=round(self.true_distance_m, 4) if self.true_distance_m is not None else None,
            robot_wall_collisions=sum(r.wall_collisions for r in w.robots.values()),
            robot_robot_collisions=w.robot_robot_collisions,
            robot_robot_contacts=[
                {"t_s": t, "robot": str(a), "other": str(b)} for t, a, b in w.contacts
            ],
            min_pursuer_separation_m=round(sep, 4) if sep != float("inf") else None,
            path_length_m={str(r.rid): round(r.path_length_m, 3) for r in w.robots.values()},
            seed=self.config.sim.seed,
            map=self.map_name,
            pursuers=sum(1 for r in w.robots if r.role is Role.PURSUER),
        )
