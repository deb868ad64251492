"""The agent's state between ticks, what a tick takes in and what it gives out.

Everything here is frozen: a stage of the step returns a new state made with
:func:`dataclasses.replace`, never mutating the one it was given (the arrays inside are
read-only), so "replace, never mutate" is enforced by the types, not a convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from agent.config import Config, Localization
from agent.coordination.policies import Decision
from agent.coordination.several import Assignment
from agent.coordination.team_frames import Candidate, TeamFrames
from agent.core import mapping
from agent.core.mapping import KnownMap, MapConfig
from agent.core.perceive import MarkerPerception, Perception
from agent.estimation import belief as bel
from agent.estimation.belief import Belief, Frame
from agent.estimation.evader import EvaderEstimate
from agent.estimation.localization import SlamLocalizer, start_localizer
from agent.estimation.occupancy import GridConfig, LogOddsGrid, empty_grid
from agent.estimation.perception.markers import for_hue
from agent.estimation.tracking.moving import DEFAULT_MOVING, MovingConfig
from agent.estimation.tracking.tracks import TrackerConfig, Tracks
from agent.maps.grid import OccupancyGrid
from agent.navigation.move import NavConfig, Navigator, NavState, Surroundings
from agent.protocol.messages import GameOver, MapUpdate, Message, RobotState
from agent.types import (
    CameraFrame,
    DetectionSet,
    LaserScan,
    LogLevel,
    Odometry,
    Phase,
    Point,
    Pose2,
    RobotId,
    Role,
)
from agent.viz.events import VizItem


@dataclass(frozen=True, slots=True)
class TeamTiming:
    """How often the team decides and shares, and when a peer counts as gone (s)."""

    # a peer not heard from for this long is lost (the heartbeat: states come every tick, 0.1 s;
    # 1.5 s rides out a lossy link's TCP retransmissions and notices a frozen agent within 2 s)
    peer_stale_s: float = 1.5
    decide_s: float = 1.0  # team decisions while tracking, on multiples of this time
    search_decide_s: float = 2.0  # ... and while searching (the belief moves slowly then)
    velocity_fresh_s: float = 1.0  # the evader velocity estimate is used this long after a detection
    map_period_s: float = 2.0  # a pursuer shares its SLAM map this often
    capture_fresh_s: float = 0.5  # capture is judged on a detection or pose at most this old
    waypoint_reached_m: float = 1.0  # the random evader picks a new destination this near its goal


@dataclass(frozen=True, slots=True)
class VizTiming:
    """How often the heavier viz items are drawn (ticks): they are for people, not the loop.
    With ``drawn`` False (no visualizer attached) nothing is drawn: the team map's merge and
    the belief image cost the loop time for no one."""

    drawn: bool = True
    belief_ticks: int = 10  # the belief image (a few thousand cells)
    role_ticks: int = 5  # role labels and the team's targets
    map_ticks: int = 20  # the SLAM team map (a merge of every teammate's map)
    track_ticks: int = 2  # the tracks (a few points): every laser scan


@dataclass(frozen=True, slots=True)
class AgentContext:
    """What does not change during a game: config, the map given (None: a blank map, built
    while searching) and the structure the agent starts planning on (``known``)."""

    me: RobotId
    config: Config
    grid: OccupancyGrid | None
    known: KnownMap
    start_pose: Pose2
    localization: Localization = Localization.TRUTH
    seed: int = 0
    nav: NavConfig = field(default_factory=NavConfig)
    team: TeamTiming = field(default_factory=TeamTiming)
    viz: VizTiming = field(default_factory=VizTiming)
    perception: Perception = field(default_factory=MarkerPerception)
    maps: MapConfig = field(default_factory=MapConfig)
    seeds: tuple[Point, ...] = ()
    tracking: TrackerConfig = field(default_factory=TrackerConfig)
    moving: MovingConfig = DEFAULT_MOVING
    tracking_fresh_s: float = 0.45  # a report carries the evader track detected this recently (2 scans)
    moving_mask_mps: float = 0.15  # a tracked body this fast is kept out of the map (walking, not furniture)

    @property
    def blank(self) -> bool:
        """Whether this agent maps the building as it goes (no map was given)."""
        return self.grid is None


def build_context(
    me: RobotId,
    config: Config,
    grid: OccupancyGrid | None,
    start_pose: Pose2,
    localization: str = "truth",
    seed: int = 0,
    seeds: list[Point] | None = None,
) -> AgentContext:
    """The agent's context: the structure of the map it was given (planning graph and belief
    cells, ~0.1 s), or of a blank map round the team's start poses ``seeds``."""
    try:
        loc = Localization(localization)
    except ValueError:
        choices = ", ".join(x.value for x in Localization)
        raise ValueError(f"localization must be one of {choices}, got {localization!r}") from None
    points = seeds or [(start_pose.x_m, start_pose.y_m)]
    known = mapping.given(grid, config, points) if grid is not None else mapping.blank(config, points)
    g = config.game
    hues = g.marker_hues[: g.evaders] if g.evaders > 1 else ()  # one evader: the default marker
    markers = tuple(for_hue(h, g.marker_hue_band) for h in hues)
    perception = MarkerPerception(max_range_m=config.camera.max_range_m, markers=markers)
    return AgentContext(
        me, config, grid, known, start_pose, loc, seed, perception=perception, seeds=tuple(points)
    )


@dataclass(frozen=True, slots=True)
class Peers:
    """The team as this robot heard it: latest state and when it arrived, per peer; the
    peers heard from recently (``fresh``, refreshed every tick, id order); the ones lost."""

    states: dict[RobotId, RobotState] = field(default_factory=dict)
    seen_s: dict[RobotId, float] = field(default_factory=dict)
    fresh: tuple[RobotState, ...] = ()
    lost: frozenset[RobotId] = frozenset()


@dataclass(frozen=True, slots=True)
class RejectCounts:
    """Peer messages this agent dropped or discounted, by kind (:func:`agent.core.fold.fold_messages`)."""

    invalid: int = 0  # failed the codec's plausibility check (a message that was not decoded here)
    future: int = 0  # stamped too far ahead of this agent's clock
    stale: int = 0  # stamped too far behind it
    map_resolution: int = 0  # a map on another lattice than the team grid's
    map_extent: int = 0  # a map that would grow the team map beyond its bound
    game_over: int = 0  # an end of game the evidence here does not support
    outlier: int = 0  # an evader report many sigmas off this agent's fresh estimate (down-weighted)

    def add(self, kind: str) -> RejectCounts:
        """One more of ``kind`` (a field name)."""
        return replace(self, **{kind: getattr(self, kind) + 1})


@dataclass(frozen=True, slots=True)
class Hunt:
    """One more evader's part of a pursuer's state (several evaders: evader/1, /2, ...; evader/0's
    are :class:`AgentState`'s own ``evader``, ``belief``, ``pending`` and ``tracks``, so a game
    with one evader is what it always was). Its own tracker, fed the laser and only this
    evader's marker, keeps the evader track the marker confirms (:mod:`agent.core.evaders`)."""

    evader: EvaderEstimate = field(default_factory=EvaderEstimate)
    belief: Belief | None = None
    pending: tuple[Frame, ...] = ()
    tracks: Tracks = field(default_factory=Tracks)


@dataclass(frozen=True, slots=True)
class AgentState:
    """Everything the agent remembers between ticks (frozen; see the module docstring).

    ``belief`` is the team's evader belief (pursuers only) and ``evader`` the team's estimate
    of the evader state (eq. 3), both folded from the same camera frames; ``pending`` this
    pursuer's own frames, folded on the next tick together with the teammates'; ``decision``
    the last team decision of the pursuit policy (made at ``decided_s``, its targets last
    moved with the belief of ``decision_stamp_s``); ``goal_s`` when the evader chose its
    goal; ``nav`` the navigation state; ``around`` what the laser said of the way ahead;
    ``scan`` the latest laser scan (the perception stage pairs camera frames with it);
    ``published`` the state this robot last told the team (what its teammates decide from);
    ``localizer`` the SLAM filter and map (``--localization slam``), ``peer_maps`` the latest
    map each teammate shared and ``map_sent_s`` when this robot last shared its own;
    ``tracks`` the JPDAF tracks of the moving bodies this robot's sensors see (the evader's
    among them, once the marker confirms it); ``rejected`` the peer messages dropped or
    discounted as implausible, by kind; ``frames`` whose frame is whose (known starts: all
    the team's; unknown starts: links to the teammates found so far, their held maps and
    states), ``merge_candidates`` registrations waiting for confirmation and
    ``merge_tried_s`` when each teammate's map was last registered (:mod:`agent.core.merge`).
    Several evaders (``game.evaders``): ``hunts`` the estimate, belief and tracks of evader/1
    on (evader/0's are the fields above), ``captured`` the evaders announced captured (they have
    left the game) and ``assignment`` which pursuer hunts which evader
    (:mod:`agent.coordination.several`).
    """

    ctx: AgentContext
    tick: int = 0
    pose: Pose2 | None = None
    v_mps: float = 0.0
    w_radps: float = 0.0
    phase: Phase = Phase.SEARCH
    peers: Peers = field(default_factory=Peers)
    evader: EvaderEstimate = field(default_factory=EvaderEstimate)
    belief: Belief | None = None
    pending: tuple[Frame, ...] = ()
    decision: Decision | None = None
    decided_s: float = -math.inf
    decision_stamp_s: float = -math.inf
    goal_s: float = -math.inf
    nav: NavState = field(default_factory=NavState)
    around: Surroundings = field(default_factory=Surroundings)
    scan: LaserScan | None = None
    game_over: GameOver | None = None
    camera_pan_rad: float = 0.0
    published: RobotState | None = None
    localizer: SlamLocalizer | None = None
    peer_maps: dict[RobotId, MapUpdate] = field(default_factory=dict)
    map_sent_s: float = -math.inf
    known: KnownMap | None = None
    mapper: LogOddsGrid | None = None
    mapped_scans: int = 0
    tracks: Tracks = field(default_factory=Tracks)
    rejected: RejectCounts = field(default_factory=RejectCounts)
    frames: TeamFrames = field(default_factory=TeamFrames)
    merge_candidates: dict[RobotId, Candidate] = field(default_factory=dict)
    merge_tried_s: dict[RobotId, float] = field(default_factory=dict)
    hunts: tuple[Hunt, ...] = ()
    captured: frozenset[int] = frozenset()
    captured_s: dict[int, float] = field(default_factory=dict)  # when each capture was announced
    seen_after: dict[int, int] = field(default_factory=dict)  # sightings of a captured evader since
    assignment: Assignment | None = None

    @property
    def world(self) -> KnownMap:
        """The map structure the agent plans and searches on now."""
        return self.known if self.known is not None else self.ctx.known

    @property
    def navigator(self) -> Navigator:
        return Navigator(self.ctx.me, self.world.planner, self.ctx.config.robot, self.ctx.nav)

    @property
    def own_map(self) -> LogOddsGrid | None:
        """This pursuer's own occupancy map: the SLAM filter's, or the scans at its pose."""
        return self.localizer.grid if self.localizer is not None else self.mapper


def initial_state(ctx: AgentContext) -> AgentState:
    """A fresh agent; pursuers start from the uniform belief (nothing known)."""
    pursuer = ctx.me.role is Role.PURSUER
    slam = ctx.localization is Localization.SLAM
    loc = start_localizer(ctx.start_pose) if slam else None
    own_frame = pursuer and ctx.config.game.unknown_starts
    more = ctx.config.game.evaders - 1 if pursuer else 0
    return AgentState(
        hunts=tuple(Hunt(belief=bel.uniform(ctx.known.cells)) for _ in range(more)),
        ctx=ctx,
        belief=bel.uniform(ctx.known.cells) if pursuer else None,
        localizer=loc,
        known=ctx.known,
        mapper=empty_start_map(ctx.start_pose) if pursuer and not slam else None,
        frames=TeamFrames(mine=ctx.me if own_frame else None),
    )


def empty_start_map(start: Pose2) -> LogOddsGrid:
    """An empty map round the start, on the team's lattice (as the SLAM filter's own)."""
    cfg = GridConfig()
    res = cfg.resolution_m
    return empty_grid(cfg, Pose2(round(start.x_m / res) * res, round(start.y_m / res) * res, 0.0))


@dataclass(frozen=True, slots=True)
class Inputs:
    """What arrived since the last tick, oldest first within each kind.

    ``frames`` are camera images for the perception stage; ``detections`` detection sets made
    elsewhere (the simulator's detector model, a camera that detects on board).
    """

    odometry: tuple[Odometry, ...] = ()
    scans: tuple[LaserScan, ...] = ()
    frames: tuple[CameraFrame, ...] = ()
    detections: tuple[DetectionSet, ...] = ()
    messages: tuple[Message, ...] = ()
    peers_lost: tuple[RobotId, ...] = ()
    faults: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class Outputs:
    """What the runner must do after this tick."""

    command: tuple[float, float]
    publish: tuple[Message, ...] = ()
    camera_pan_rad: float = 0.0
    viz: tuple[VizItem, ...] = ()
    log: tuple[tuple[LogLevel, str], ...] = ()
