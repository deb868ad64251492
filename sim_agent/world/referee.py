"""The simulator's referee: watches the game, ends it, writes the result.

Capture is announced by the robots themselves (the pursuer or evader that measures
d <= r_s); the referee checks each announcement against ground truth: it ends the game only
when the true distance between the pursuer named and the evader is within r_s +
:data:`CAPTURE_TOLERANCE_M` at the announcement (``true_distance_m``). Any other announcement
is recorded in ``false_captures`` and the game goes on (robots that believed it have
stopped; the others play on). Only the referee ends a game otherwise: it announces, as
``world/0``, a time-out and, in an exploration-only game (``game.evader_policy = none``: no
evader), the end of exploration once the team's map covers ``game.explore_target`` of the
building (reason ``explored``).

It also scores the team's map against the world's true map (:mod:`sim_agent.world.coverage`):
the explored fraction at the end and when sim time first reaches each of :data:`MARKS_S`.

With people in the world (``sim.people``) it counts the robot-person contacts: every one, and
the ones the robot is to blame for (it was moving toward the person), which are listed.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import agent
from agent.config import Config
from agent.estimation import map_merge
from agent.protocol.messages import FrameLink, GameOver, MapUpdate, Message, RobotState
from agent.types import Pose2, RobotId, Role, wrap_angle
from sim_agent.world.coverage import CoverageScorer, free_area
from sim_agent.world.scenario import exploration_only
from sim_agent.world.simulator import World

REFEREE = RobotId(Role.WORLD, 0)
MARKS_S = (30.0, 60.0, 120.0, 300.0)  # sim times of the explored_fraction_at snapshots (issue 12)
EXPLORED = "explored"  # GameOver reason: an exploration-only game reached game.explore_target
# The announcer judges positions up to one 100 ms step old (the pursuers' published poses,
# the last camera frame): at 0.5 + 0.4 m/s a pursuer and the evader close 0.09 m in a step.
# Ten honest lock-step games (seeds 0-9) ended at most 0.066 m beyond r_s.
CAPTURE_TOLERANCE_M = 0.1
MAX_FALSE_CAPTURES_LISTED = 100  # a flood of forged claims is counted, not listed without end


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
    prior_map: str | None = None
    """The map the pursuers were given (``game.prior_map``), None: they started blank."""
    explored_fraction: float = 0.0
    """Share of the world's reachable free area the team's map marks free, at the end."""
    explored_fraction_at: dict[str, float | None] = field(default_factory=dict)
    """The same when sim time first reached 30, 60, 120, 300 s (keys "30"...; None: not reached)."""
    explore_time_s: float | None = None
    """Exploration-only game: sim time the explored fraction reached the target (None: never)."""
    people: int = 0
    """Walkers in the world (``sim.people``)."""
    robot_person_contacts: int = 0
    """Robot-person contacts the robot is to blame for (it moved toward the person), once per touch."""
    robot_person_contacts_all: int = 0
    """Every robot-person contact, whoever walked into whom (not in the robot collision counts)."""
    robot_person_blamed: list[dict[str, Any]] = field(default_factory=list)
    """The blamed contacts: {"t_s", "robot", "person"} (person id)."""
    detector: str = "camera"
    """How the pursuers saw the evader (``sim.detector``): rendered images or the world's model."""
    tracking: bool = True
    """Whether the evader estimate was the JPDAF track (``game.tracking``) or the latest sighting."""
    evader_sensing: str = "laser"
    """What the evader played against: its own laser's tracks, or the team's shared states
    ("team", and always for the smart evader's worst case)."""
    unknown_starts: bool = False
    """Whether the pursuers started without knowing each other's start poses."""
    merge_time_s: dict[str, float | None] = field(default_factory=dict)
    """Unknown starts, per pursuer: when it first linked its last teammate's frame (None: not all)."""
    merge_error_m: dict[str, float | None] = field(default_factory=dict)
    """Unknown starts, per pursuer: the worst position error of its last announced links against
    the true relative start poses (None: no link)."""
    merge_error_deg: dict[str, float | None] = field(default_factory=dict)
    """The same, heading error in degrees."""
    false_captures: list[dict[str, Any]] = field(default_factory=list)
    """Capture announcements the truth did not support: {"t_s", "by" (the pursuer named),
    "announced_by", "true_distance_m" (None: no such pursuer)}; the game went on after each.
    At most :data:`MAX_FALSE_CAPTURES_LISTED` (``extra["false_captures_total"]`` counts all)."""
    evaders: list[dict[str, Any]] = field(default_factory=list)
    """Per evader (``game.evaders``): {"id", "captured", "capture_time_s", "captured_by"}; the
    fields above mean all evaders (``captured`` only when all were, ``capture_time_s`` and
    ``captured_by`` the last capture's)."""
    version: str = agent.__version__
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2, sort_keys=True)

    def write(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json() + "\n")


def _mark_key(t_s: float) -> str:
    return f"{t_s:g}"


class Referee:
    """Decides when the game is over and summarises it."""

    def __init__(
        self, config: Config, world: World, map_name: str, starts: dict[RobotId, Pose2] | None = None
    ) -> None:
        self.config = config
        self.starts = starts or {}  # true start poses: own-frame maps and links are judged on them
        self.links: dict[tuple[RobotId, RobotId], FrameLink] = {}
        self.linked_s: dict[tuple[RobotId, RobotId], float] = {}
        self.world = world
        self.map_name = map_name
        self.over: GameOver | None = None
        self.true_distance_m: float | None = None
        self.false_captures: list[dict[str, Any]] = []
        self.false_total = 0
        self.ignored = 0  # robots' announcements of a time-out, abort or exploration: the referee's to make
        self.phases: dict[RobotId, str] = {}
        self.explore = exploration_only(config)
        starts = [(r.pose.x_m, r.pose.y_m) for r in world.robots.values()]
        truth = free_area(world.grid, starts, config.robot.radius_m, world.clearance)
        self.coverage = CoverageScorer(truth)
        self.fraction_at: dict[str, float | None] = {_mark_key(t): None for t in MARKS_S}
        self.explore_time_s: float | None = None
        self.evaders = sorted(r for r in world.robots if r.role is Role.EVADER)
        self.captures: dict[RobotId, GameOver] = {}  # the true capture of each evader captured

    def observe(self, msgs: list[Message]) -> None:
        """Note robots' phases, the pursuers' maps and the first true capture announced
        (:meth:`_judge`)."""
        for m in msgs:
            if isinstance(m, RobotState):
                self.phases[m.sender] = m.phase
            elif isinstance(m, MapUpdate):
                if m.sender.role is Role.PURSUER:
                    if m.frame is not None and m.frame in self.starts:  # its own frame: into the world's
                        m = map_merge.transformed(m, self.starts[m.frame], None)
                    if m.frame is None:
                        self.coverage.update(m)
            elif isinstance(m, FrameLink):
                key = (m.sender, m.peer)
                self.links[key] = m
                self.linked_s.setdefault(key, round(m.stamp_s, 3))
            elif isinstance(m, GameOver) and self.over is None:
                self._judge(m)

    def _judge(self, m: GameOver) -> None:
        """A robot's game-over announcement against the truth now. A capture counts when the
        pursuer it names is truly within r_s + :data:`CAPTURE_TOLERANCE_M` of the evader;
        otherwise it is a false capture and the game goes on. The referee's own
        announcements are made in :meth:`check` (one from ``world/*`` here is an echo or a
        forgery), and robots do not end games for other reasons."""
        if m.sender.role is Role.WORLD:
            return
        if m.reason != "capture":
            self.ignored += 1
            return
        evader = RobotId(Role.EVADER, m.evader)
        if evader in self.captures:
            return  # that evader's capture is known (a teammate's or the evader's own echo)
        d = self._true_distance(m.captured_by, evader)
        if d is not None and d <= self.config.game.capture_radius_m + CAPTURE_TOLERANCE_M:
            self.captures[evader] = m
            if len(self.captures) == len(self.evaders):  # the last one: the game is over
                self.over, self.true_distance_m = m, d
            else:  # it leaves the game; the others play on
                self.world.leave(evader)
            return
        self.false_total += 1
        if len(self.false_captures) < MAX_FALSE_CAPTURES_LISTED:
            self.false_captures.append({
                "t_s": round(self.world.time_s, 3),
                "by": str(m.captured_by) if m.captured_by is not None else None,
                "announced_by": str(m.sender),
                "true_distance_m": round(d, 4) if d is not None else None,
            })

    def check(self) -> GameOver | None:
        """The world's own announcement after a world step, if any: exploration reached
        ``game.explore_target`` (exploration-only games) or the time limit; also takes the
        explored-fraction snapshots due at this sim time. Call once per cycle."""
        t = self.world.time_s
        for mark in MARKS_S:
            key = _mark_key(mark)
            if t >= mark and self.fraction_at[key] is None and self.over is None:
                self.fraction_at[key] = round(self.coverage.fraction(), 4)
        if self.over is not None:
            return None
        if self.explore and self.coverage.fraction() >= self.config.game.explore_target:
            self.explore_time_s = round(t, 3)
            self.over = GameOver(REFEREE, t, EXPLORED)
            return self.over
        if t >= self.config.game.max_time_s:
            self.over = GameOver(REFEREE, t, "timeout")
            return self.over
        return None

    def _true_distance(self, rid: RobotId | None, evader: RobotId) -> float | None:
        """The true distance (m) from pursuer ``rid`` to ``evader`` (None: no such robots)."""
        if rid is None or rid.role is not Role.PURSUER or evader not in self.evaders:
            return None
        return self.world.evader_distance(rid, evader)

    def result(self) -> GameResult:
        w, over, g = self.world, self.over, self.config.game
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
            prior_map=self.config.game.prior_map,
            explored_fraction=round(self.coverage.fraction(), 4),
            explored_fraction_at=dict(self.fraction_at),
            explore_time_s=self.explore_time_s,
            people=len(w.people),
            robot_person_contacts=len(w.crowd.blamed),
            robot_person_contacts_all=w.crowd.contacts_all,
            robot_person_blamed=[{"t_s": t, "robot": str(r), "person": p} for t, r, p in w.crowd.blamed],
            detector=self.config.sim.detector,
            tracking=self.config.game.tracking,
            evader_sensing="team" if g.evader_policy == "smart" else g.evader_sensing,
            unknown_starts=g.unknown_starts,
            **self._merge_fields(),
            false_captures=list(self.false_captures),
            evaders=[self._evader_entry(e) for e in self.evaders],
            extra=self._extra(),
        )

    def _evader_entry(self, e: RobotId) -> dict[str, Any]:
        """One evader's line of the result: whether, when and by whom it was captured."""
        m = self.captures.get(e)
        return {
            "id": str(e),
            "captured": m is not None,
            "capture_time_s": round(m.stamp_s, 3) if m is not None else None,
            "captured_by": str(m.captured_by) if m is not None and m.captured_by is not None else None,
        }

    def _merge_fields(self) -> dict[str, dict[str, float | None]]:
        """Per pursuer, when it linked its last teammate and the error of its links (unknown
        starts; empty otherwise)."""
        if not self.config.game.unknown_starts:
            return {"merge_time_s": {}, "merge_error_m": {}, "merge_error_deg": {}}
        pursuers = sorted(r for r in self.world.robots if r.role is Role.PURSUER)
        time_s: dict[str, float | None] = {}
        err_m: dict[str, float | None] = {}
        err_deg: dict[str, float | None] = {}
        for me in pursuers:
            mates = [r for r in pursuers if r != me]
            times = [self.linked_s.get((me, r)) for r in mates]
            time_s[str(me)] = max(t for t in times if t is not None) if times and None not in times else None
            worst_m: float | None = None
            worst_deg: float | None = None
            for r in mates:
                link = self.links.get((me, r))
                if link is None or me not in self.starts or r not in self.starts:
                    continue
                true = self.starts[me].inverse().compose(self.starts[r])
                dm = math.hypot(link.x_m - true.x_m, link.y_m - true.y_m)
                dd = abs(math.degrees(wrap_angle(link.theta_rad - true.theta_rad)))
                worst_m = dm if worst_m is None else max(worst_m, dm)
                worst_deg = dd if worst_deg is None else max(worst_deg, dd)
            err_m[str(me)] = round(worst_m, 4) if worst_m is not None else None
            err_deg[str(me)] = round(worst_deg, 3) if worst_deg is not None else None
        return {"merge_time_s": time_s, "merge_error_m": err_m, "merge_error_deg": err_deg}

    def _extra(self) -> dict[str, Any]:
        """Counts the result reports only when they happened (honest games: none)."""
        extra: dict[str, Any] = {}
        if self.false_total > len(self.false_captures):
            extra["false_captures_total"] = self.false_total
        if self.ignored:
            extra["ignored_announcements"] = self.ignored
        return extra
