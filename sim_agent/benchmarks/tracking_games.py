"""Per-game tracking scores of :mod:`sim_agent.benchmarks.bench_tracking` (benchmarks only).

:class:`GameRecorder` reads the world's truth and every pursuer's state after each lock-step
cycle (100 ms) and keeps what the scores need; the scores themselves are small pure functions
on plain sequences, so they can be checked on hand-made inputs. Definitions (``R`` = the
laser's range, 8 m; distances centre to centre; "wall line of sight" is
:meth:`World.line_of_sight`, the segment crossing no occupied cell):

* **OSPA** (c = 1 m, p = 1, :func:`tracking_metrics.ospa`): on every laser cycle, per pursuer,
  the pursuer's confirmed tracks against the true bodies (people and the evader, not robots
  of its own team, which it masks) its laser could see: centre within ``R`` and inside its
  180° forward field of view, wall line of sight, and the segment crossing no other body's
  disc (people and robots occlude: a body hidden behind another is not counted as seen, so a
  track kept through the occlusion costs up to c). Averaged over laser cycles and pursuers.
* **Evader ID switches** (per pursuer, summed): over the cycles, the times ``tracks.evader_id``
  goes from one id straight to a different id; **ID regains**: the times it goes from None to
  an id after it has held one before (the first acquisition is neither).
* **In-range share**: the cycles where the evader is within ``R`` and wall line of sight of at
  least one pursuer (in range; no field of view or people) and the team's estimate is within
  0.5 m of the truth, over the in-range cycles. The team's estimate is the freshest pursuer
  estimate (largest ``stamp_s``) predicted to now, ``detected_at + velocity * (now -
  detected_s)``, when ``now - detected_s <= 2 s``; otherwise there is none (a miss).
* **False tracks** (per pursuer, by tid): confirmed tracks never within 1 m of any true body
  (a person, the evader, any robot) on any cycle they were confirmed; per minute of game per
  pursuer.
* **Re-acquisition after occlusion** (per pursuer): the evader within ``R`` of the pursuer but
  hidden from it (no wall line of sight, or a person's disc crossing the segment; no field of
  view) for more than 2 s in a row, then visible again (a stretch in which it leaves ``R``
  does not count). The time runs from the first visible cycle to the first cycle on which the
  pursuer's own estimate (``state.evader`` with itself as observer, stamped within 0.5 s) is
  within 0.5 m of the truth; an episode not closed within 20 s is censored at 20 s (it counts
  as 20 s in the median, a lower bound), one the game's end cuts short is left out of the
  median and counted apart. While an episode is open no other starts.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from scipy.spatial.distance import cdist

from agent.core.state import AgentState
from agent.types import Point, RobotId, Role
from sim_agent.benchmarks.tracking_metrics import ospa

OSPA_C_M = 1.0  # the cut-off: a track more than 1 m off is as bad as none
OSPA_P = 1.0
NEAR_M = 0.5  # "within 0.5 m of truth" (in-range share, re-acquisition)
PREDICT_S = 2.0  # the team's estimate is predicted this long after its last detection, then none
OWN_FRESH_S = 0.5  # the pursuer's own estimate counts when stamped this recently
FALSE_TRACK_M = 1.0  # a confirmed track never this near a true body is a false track
HIDDEN_S = 2.0  # occlusions longer than this start a re-acquisition episode
REACQ_LIMIT_S = 20.0  # re-acquisition episodes are censored here
_EPS = 1e-9  # sim times are rounded to 1e-9 s


class _Estimate(Protocol):
    """What the team's estimate needs of :class:`agent.estimation.evader.EvaderEstimate`."""

    @property
    def stamp_s(self) -> float: ...
    @property
    def detected_s(self) -> float: ...
    @property
    def detected_at(self) -> Point | None: ...
    @property
    def velocity(self) -> Point: ...


@dataclass(frozen=True, slots=True)
class Body:
    """A true body of the world: centre (m), radius (m) and what it is ("person/3", "evader/0")."""

    key: str
    x_m: float
    y_m: float
    radius_m: float


def world_bodies(world: Any) -> list[Body]:
    """Every person and every active robot of a :class:`sim_agent.world.simulator.World`."""
    out = [Body(f"person/{q.pid}", q.x_m, q.y_m, q.radius_m) for q in world.people]
    out += [Body(str(r.rid), r.pose.x_m, r.pose.y_m, r.radius_m) for r in world.robots.values() if r.active]
    return out


def segment_blocked(a: Point, b: Point, discs: Sequence[Body]) -> bool:
    """True when some disc crosses the segment a-b (nearest point of the segment inside it)."""
    if not discs:
        return False
    c = np.array([(d.x_m, d.y_m) for d in discs], dtype=np.float64)
    r = np.array([d.radius_m for d in discs], dtype=np.float64)
    ax, ay = a
    e = np.array([b[0] - ax, b[1] - ay])
    n2 = float(e @ e)
    rel = c - np.array([ax, ay])
    t = np.zeros(len(c)) if n2 == 0.0 else np.clip(rel @ e / n2, 0.0, 1.0)
    gap = np.hypot(rel[:, 0] - t * e[0], rel[:, 1] - t * e[1])
    return bool((gap < r).any())


def laser_visible(
    x_m: float,
    y_m: float,
    theta_rad: float,
    targets: Sequence[Body],
    occluders: Sequence[Body],
    wall_los: Any,
    range_m: float = 8.0,
    fov_rad: float = math.pi,
) -> list[Body]:
    """The targets a laser at (x, y) facing ``theta_rad`` could see: centre within ``range_m``
    and ``fov_rad``, ``wall_los(a, b)`` true, and no other occluder's disc across the segment."""
    out: list[Body] = []
    for t in targets:
        dx, dy = t.x_m - x_m, t.y_m - y_m
        if math.hypot(dx, dy) > range_m:
            continue
        bearing = math.atan2(dy, dx) - theta_rad
        if abs(math.atan2(math.sin(bearing), math.cos(bearing))) > fov_rad / 2.0:
            continue
        if not wall_los((x_m, y_m), (t.x_m, t.y_m)):
            continue
        if segment_blocked((x_m, y_m), (t.x_m, t.y_m), [o for o in occluders if o.key != t.key]):
            continue
        out.append(t)
    return out


def id_changes(ids: Iterable[int | None]) -> tuple[int, int]:
    """(switches, regains) of a series of evader track ids: id -> a different id, and None ->
    an id after one has been held (the first acquisition is neither)."""
    switches = regains = 0
    prev: int | None = None
    held = False
    for tid in ids:
        if tid is not None:
            if prev is not None and tid != prev:
                switches += 1
            elif prev is None and held:
                regains += 1
            held = True
        prev = tid
    return switches, regains


def team_estimate(estimates: Iterable[_Estimate], now_s: float, predict_s: float = PREDICT_S) -> Point | None:
    """The freshest estimate (largest ``stamp_s``; the first of equals) predicted to ``now_s``,
    or None when there is none or its last detection is older than ``predict_s``."""
    best: _Estimate | None = None
    for e in estimates:
        if math.isfinite(e.stamp_s) and (best is None or e.stamp_s > best.stamp_s):
            best = e
    if best is None or best.detected_at is None or now_s - best.detected_s > predict_s + _EPS:
        return None
    dt = now_s - best.detected_s
    return best.detected_at[0] + best.velocity[0] * dt, best.detected_at[1] + best.velocity[1] * dt


def in_range_counts(
    in_range: Sequence[bool], error_m: Sequence[float | None], near_m: float = NEAR_M
) -> tuple[int, int]:
    """(in-range samples, those with an estimate within ``near_m``); an error of None is a miss."""
    n = ok = 0
    for inr, err in zip(in_range, error_m, strict=True):
        if inr:
            n += 1
            ok += int(err is not None and err <= near_m)
    return n, ok


def false_track_count(min_distance_m: Mapping[int, float], near_m: float = FALSE_TRACK_M) -> int:
    """The tracks (tid -> nearest approach to any true body while confirmed, m) that never came
    within ``near_m``."""
    return sum(1 for d in min_distance_m.values() if d > near_m)


@dataclass(frozen=True, slots=True)
class Episode:
    """One re-acquisition episode: when the evader became visible again (s), how long until the
    pursuer's own estimate held it (s; None when censored), and why not: "limit" (20 s) or
    "end" (the game ended first); "" when it was re-acquired."""

    visible_s: float
    time_s: float | None
    censored: str = ""


def reacquisitions(
    times_s: Sequence[float],
    in_range: Sequence[bool],
    visible: Sequence[bool],
    found: Sequence[bool],
    hidden_s: float = HIDDEN_S,
    limit_s: float = REACQ_LIMIT_S,
) -> list[Episode]:
    """Re-acquisition episodes of one pursuer from per-cycle samples: the evader within range,
    visible (in range and unobstructed), and held by the pursuer's own estimate (``found``)."""
    out: list[Episode] = []
    hidden_since: float | None = None
    pending: float | None = None
    for t, inr, vis, ok in zip(times_s, in_range, visible, found, strict=True):
        if vis:
            if pending is None and hidden_since is not None and t - hidden_since > hidden_s + _EPS:
                pending = t
            hidden_since = None
        elif inr:
            hidden_since = t if hidden_since is None else hidden_since
        else:
            hidden_since = None  # it left the range: not an occlusion
        if pending is not None:
            if ok:
                out.append(Episode(pending, round(t - pending, 6)))
                pending = None
            elif t - pending >= limit_s - _EPS:
                out.append(Episode(pending, None, "limit"))
                pending = None
    if pending is not None:
        out.append(Episode(pending, None, "end"))
    return out


def reacq_times(episodes: Iterable[Episode], limit_s: float = REACQ_LIMIT_S) -> list[float]:
    """The times that enter the median: re-acquired ones, and ``limit_s`` for those censored
    at the limit (episodes cut by the game's end are left out)."""
    return [e.time_s if e.time_s is not None else limit_s for e in episodes if e.censored != "end"]


def percentile_ms(samples: Sequence[float], q: float) -> float:
    """The q-th percentile of CPU times (s) in ms, NaN without samples."""
    return float(np.percentile(np.asarray(samples) * 1e3, q)) if len(samples) else math.nan


@dataclass(slots=True)
class _PursuerLog:
    """One pursuer's per-cycle series (the recorder's own buffers, appended in place)."""

    evader_ids: list[int | None] = field(default_factory=list)
    in_range: list[bool] = field(default_factory=list)
    visible: list[bool] = field(default_factory=list)
    found: list[bool] = field(default_factory=list)
    ospa: list[float] = field(default_factory=list)
    nearest_m: dict[int, float] = field(default_factory=dict)  # confirmed tid -> nearest true body


class GameRecorder:
    """Accumulates one game's scores cycle by cycle.

    Mutable on purpose: it is the benchmark's observer of a running game (lists appended each
    cycle, a few thousand per game), not agent state.
    """

    def __init__(self, pursuers: Sequence[RobotId], tracking: bool, range_m: float = 8.0,
                 fov_rad: float = math.pi) -> None:
        self.pursuers = list(pursuers)
        self.tracking = tracking
        self.range_m, self.fov_rad = range_m, fov_rad
        self.logs = {p: _PursuerLog() for p in self.pursuers}
        self.times_s: list[float] = []
        self.team_in_range: list[bool] = []
        self.team_error_m: list[float | None] = []

    def observe(self, world: Any, states: Mapping[RobotId, AgentState], laser_cycle: bool) -> None:
        """Score the cycle that just ran (``world`` at the time the agents ticked)."""
        now = float(world.time_s)
        evader = next((r for r in world.robots.values() if r.rid.role is Role.EVADER), None)
        if evader is None:
            return
        ev: Point = (evader.pose.x_m, evader.pose.y_m)
        bodies = world_bodies(world)
        people = [b for b in bodies if b.key.startswith("person/")]
        targets = [*people, *(b for b in bodies if b.key == str(evader.rid))]
        self.times_s.append(now)
        any_in_range = False
        for p in self.pursuers:
            log, state, r = self.logs[p], states[p], world.robots[p]
            me: Point = (r.pose.x_m, r.pose.y_m)
            d = math.dist(me, ev)
            inr = d <= self.range_m
            wall = inr and world.line_of_sight(me, ev)
            any_in_range |= wall
            log.in_range.append(inr)
            log.visible.append(wall and not segment_blocked(me, ev, people))
            own = state.evader
            log.found.append(
                own.position is not None and own.observer == p and now - own.stamp_s <= OWN_FRESH_S + _EPS
                and math.dist(own.position, ev) <= NEAR_M
            )
            log.evader_ids.append(state.tracks.evader_id)
            if not self.tracking:
                continue
            confirmed = state.tracks.confirmed
            if confirmed and bodies:
                near = cdist([t.position for t in confirmed], [(b.x_m, b.y_m) for b in bodies]).min(axis=1)
                for t, dist_m in zip(confirmed, near, strict=True):
                    log.nearest_m[t.tid] = min(log.nearest_m.get(t.tid, math.inf), float(dist_m))
            if laser_cycle:
                seen = laser_visible(me[0], me[1], r.pose.theta_rad, targets,
                                     [b for b in bodies if b.key != str(p)], world.line_of_sight,
                                     self.range_m, self.fov_rad)
                log.ospa.append(ospa([t.position for t in confirmed], [(b.x_m, b.y_m) for b in seen],
                                     OSPA_C_M, OSPA_P))
        self.team_in_range.append(any_in_range)
        est = team_estimate([states[p].evader for p in self.pursuers], now)
        self.team_error_m.append(None if est is None else math.dist(est, ev))

    def scores(self, sim_time_s: float) -> dict[str, Any]:
        """The game's tracking fields of a benchmark row (NaN where the tracker is off), and
        ``_reacq`` (the episodes, for pooling)."""
        logs = list(self.logs.values())
        n_in, n_ok = in_range_counts(self.team_in_range, self.team_error_m)
        episodes = [
            e for lg in logs for e in reacquisitions(self.times_s, lg.in_range, lg.visible, lg.found)
        ]
        times = reacq_times(episodes)
        minutes = sim_time_s / 60.0 * len(logs)
        changes = [id_changes(lg.evader_ids) for lg in logs]
        ospas = [v for lg in logs for v in lg.ospa]
        false = sum(false_track_count(lg.nearest_m) for lg in logs)
        nan = math.nan
        return {
            "ospa_m": round(float(np.mean(ospas)), 4) if ospas else nan,
            "ospa_samples": len(ospas),
            "evader_id_switches": sum(c[0] for c in changes) if self.tracking else nan,
            "evader_id_regains": sum(c[1] for c in changes) if self.tracking else nan,
            "pursuer_min": round(minutes, 4),
            "in_range_cycles": n_in,
            "in_range_near": n_ok,
            "in_range_share": round(n_ok / n_in, 4) if n_in else nan,
            "confirmed_tracks": sum(len(lg.nearest_m) for lg in logs) if self.tracking else nan,
            "false_tracks": false if self.tracking else nan,
            "false_tracks_per_min": round(false / minutes, 3) if self.tracking and minutes > 0 else nan,
            "reacq_episodes": len(episodes),
            "reacq_censored": sum(1 for e in episodes if e.censored == "limit"),
            "reacq_cut": sum(1 for e in episodes if e.censored == "end"),
            "reacq_median_s": round(float(np.median(times)), 2) if times else nan,
            "reacq_times_s": ";".join(
                f"{e.time_s:g}" if e.time_s is not None else f">{REACQ_LIMIT_S:g}" if e.censored == "limit"
                else "cut" for e in episodes
            ),
            "_reacq": episodes,
        }
