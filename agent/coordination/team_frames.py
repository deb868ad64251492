"""Map merging and state transformation (Fig. 1 of the paper): whose frame is whose.

With known start poses every robot speaks in the team frame and nothing here changes a
message. With unknown starts (``game.unknown_starts``) each pursuer's SLAM frame starts at its
own start pose and says so (``frame`` = its id on every pose, report and map it sends). A
teammate's message is used only once this pursuer holds a transform from that teammate's
frame into its own (a :class:`Link`); until then its latest map and state are *held*, for
map registration and rendezvous, and used for nothing else. Once linked, every pose, path,
sighting and map from that teammate is transformed on receipt (:func:`place`), and the game
goes on as with known starts.

Links come from three places: this pursuer's own evidence (map registration,
:mod:`agent.core.merge`, or rendezvous), a teammate's link to this pursuer (its inverse), and
composition (A-B and B-C give A-C). Own evidence wins; the others only fill gaps, and a
composed link that disagrees with a direct one is counted, not used.

Transforms are :class:`agent.types.Pose2`: ``T`` maps a point of the peer's frame into this
robot's as ``T.compose(p)`` (p_me = R(theta) p_peer + (x, y)).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum

import numpy as np

from agent.protocol.messages import EvaderReport, FrameLink, MapUpdate, Message, RobotState
from agent.types import Pose2, RobotId, wrap_angle


class LinkSource(StrEnum):
    """How a link was found (the wire's ``FrameLink.source``)."""

    MAP = "map"  # registration of the two robots' maps
    RENDEZVOUS = "rendezvous"  # this robot's laser saw the teammate where it said it was
    HEARD = "heard"  # the teammate's own link to this robot, inverted (sent as "composed")
    COMPOSED = "composed"  # through a third robot's link


@dataclass(frozen=True, slots=True)
class Link:
    """An accepted transform from ``peer``'s frame into this robot's (see the module doc)."""

    transform: Pose2
    score: float
    source: LinkSource
    accepted_s: float
    inliers: int = 0  # rendezvous: the sightings it rests on (a refit must rest on more)


@dataclass(frozen=True, slots=True)
class Candidate:
    """Registrations of one teammate's map that agreed so far (the latest's transform)."""

    transform: Pose2
    score: float
    count: int
    map_stamp_s: float  # the stamp of the teammate's map it was found on


@dataclass(frozen=True, slots=True)
class FramesConfig:
    """When links are believed and how often they are re-announced."""

    agree_m: float = 0.2  # two estimates of one link this close agree (the 0.2 m ...)
    agree_rad: float = math.radians(3.0)  # ... and 3 degrees
    announce_s: float = 5.0  # own links are re-sent this often (late joiners, lost messages)


@dataclass(frozen=True, slots=True)
class TeamFrames:
    """This robot's view of the team's frames (frozen; replaced, never mutated).

    ``mine`` is the frame this robot speaks in (None: the team frame of known starts).
    ``own`` are links from this robot's own evidence, ``links`` every link in use (own,
    heard and composed); ``heard`` the teammates' latest links, by (sender, peer);
    ``held_maps`` / ``held_states`` the latest map and state of each teammate not linked yet;
    ``sightings`` rendezvous pairs per teammate (:mod:`agent.coordination.rendezvous`);
    ``conflicts`` composed or heard links that disagreed with an own one.
    """

    mine: RobotId | None = None
    own: dict[RobotId, Link] = field(default_factory=dict)
    links: dict[RobotId, Link] = field(default_factory=dict)
    heard: dict[tuple[RobotId, RobotId], FrameLink] = field(default_factory=dict)
    held_maps: dict[RobotId, MapUpdate] = field(default_factory=dict)
    held_states: dict[RobotId, RobotState] = field(default_factory=dict)
    sightings: dict[RobotId, tuple[tuple[float, float, float, float, float], ...]] = field(
        default_factory=dict
    )
    announced_s: float = -math.inf
    conflicts: int = 0

    @property
    def known(self) -> bool:
        """Known start poses: everyone in the team frame."""
        return self.mine is None


def agree(a: Pose2, b: Pose2, cfg: FramesConfig) -> bool:
    """Whether two transforms are the same within ``cfg``'s tolerances."""
    return (
        math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) <= cfg.agree_m
        and abs(wrap_angle(a.theta_rad - b.theta_rad)) <= cfg.agree_rad
    )


def transform_to(frames: TeamFrames, frame: RobotId | None) -> Pose2 | None:
    """The transform from ``frame`` (a message's) into this robot's, or None if unknown."""
    if frame == frames.mine:
        return Pose2(0.0, 0.0, 0.0)
    if frame is None:  # the team frame, heard by a robot in its own frame: no link to it
        return None
    link = frames.links.get(frame)
    return link.transform if link is not None else None


def _rotate_cov(
    c: tuple[float, float, float, float] | None, th: float
) -> tuple[float, float, float, float] | None:
    if c is None:
        return None
    r = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    m = r @ np.array(c, dtype=np.float64).reshape(2, 2) @ r.T
    m = (m + m.T) / 2.0  # exactly symmetric, as the codec checks
    return (float(m[0, 0]), float(m[0, 1]), float(m[1, 0]), float(m[1, 1]))


def _point(t: Pose2, p: tuple[float, float] | None) -> tuple[float, float] | None:
    if p is None:
        return None
    q = t.compose(Pose2(p[0], p[1], 0.0))
    return (q.x_m, q.y_m)


def _vector(t: Pose2, v: tuple[float, float] | None) -> tuple[float, float] | None:
    if v is None:
        return None
    c, s = math.cos(t.theta_rad), math.sin(t.theta_rad)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1])


def transform_state(m: RobotState, t: Pose2, frame: RobotId | None) -> RobotState:
    """A teammate's state in this robot's frame (``frame``)."""
    return replace(m, pose=t.compose(m.pose), target=_point(t, m.target), frame=frame)


def transform_report(m: EvaderReport, t: Pose2, frame: RobotId | None) -> EvaderReport:
    """A teammate's evader report in this robot's frame: observer, position, covariance,
    bearing and velocity."""
    return replace(
        m,
        observer=t.compose(m.observer),
        position=_point(t, m.position),
        covariance=_rotate_cov(m.covariance, t.theta_rad),
        bearing_rad=wrap_angle(m.bearing_rad + t.theta_rad) if m.bearing_rad is not None else None,
        velocity_mps=_vector(t, m.velocity_mps),
        frame=frame,
    )


def identity_place(frames: TeamFrames, m: Message) -> Message | None:
    """``m`` if it needs no transform (its frame is this robot's, or it has none), else None."""
    if isinstance(m, (RobotState, EvaderReport, MapUpdate)):
        return m if m.frame == frames.mine else None
    return m


def hold(frames: TeamFrames, m: Message) -> TeamFrames:
    """``frames`` holding an unplaceable teammate map or state for later (registration and
    rendezvous); reports from an unlinked frame are dropped: they say nothing placeable."""
    if frames.known:  # in the team frame a message in another frame is of no use
        return frames
    if isinstance(m, MapUpdate) and m.frame is not None:
        return replace(frames, held_maps={**frames.held_maps, m.sender: m})
    if isinstance(m, RobotState) and m.frame is not None:
        return replace(frames, held_states={**frames.held_states, m.sender: m})
    return frames


def heard_link(frames: TeamFrames, m: FrameLink, cfg: FramesConfig = FramesConfig()) -> TeamFrames:
    """A teammate's link, kept (the latest per sender and peer); one to this robot that
    disagrees with this robot's own link the other way is counted in ``conflicts``."""
    conflicts = frames.conflicts
    own = frames.own.get(m.sender)
    if m.peer == frames.mine and own is not None and not agree(own.transform, _link_pose(m).inverse(), cfg):
        conflicts += 1
    return replace(frames, heard={**frames.heard, (m.sender, m.peer): m}, conflicts=conflicts)


def with_own(frames: TeamFrames, peer: RobotId, link: Link) -> TeamFrames:
    """``frames`` with an own link to ``peer`` (replacing any earlier one)."""
    return replace(frames, own={**frames.own, peer: link})


def _link_pose(m: FrameLink) -> Pose2:
    return Pose2(m.x_m, m.y_m, m.theta_rad)


def resolve(
    frames: TeamFrames, now: float, cfg: FramesConfig = FramesConfig()
) -> tuple[TeamFrames, list[RobotId]]:
    """Every link in use: own ones, then teammates' links to this robot (inverted), then
    compositions through linked robots, repeated until nothing new (chains of any length).
    Returns the new frames and the peers linked for the first time."""
    if frames.known:
        return frames, []
    me = frames.mine
    links = dict(frames.own)
    # a teammate's link to me: T_me<-s is the inverse of T_s<-me
    for (s, p), m in sorted(frames.heard.items()):
        if p == me and s != me and s not in links:
            links[s] = Link(_link_pose(m).inverse(), m.score, LinkSource.HEARD, now)
    grew = True
    while grew:  # compose T_me<-c = T_me<-s . T_s<-c through every linked s
        grew = False
        for (s, c), m in sorted(frames.heard.items()):
            if c == me or s == me or c in links or s not in links:
                continue
            t = links[s].transform.compose(_link_pose(m))
            links[c] = Link(t, min(links[s].score, m.score), LinkSource.COMPOSED, now)
            grew = True
    old = frames.links
    kept = {r: (old[r] if r in old and old[r].transform == v.transform else v) for r, v in links.items()}
    new = sorted(r for r in kept if r not in old)
    return replace(frames, links=kept), new


def announcements(
    frames: TeamFrames, me: RobotId, now: float, cfg: FramesConfig = FramesConfig()
) -> tuple[TeamFrames, list[FrameLink]]:
    """This robot's links in use as messages, every ``announce_s`` (and at once when one is
    new): its own evidence as "map" or "rendezvous", the rest as "composed", so every
    teammate (and the simulator's referee) knows which frames this robot has placed."""
    if frames.known or not frames.links:
        return frames, []
    fresh = any(link.accepted_s > frames.announced_s for link in frames.links.values())
    if not fresh and now - frames.announced_s < cfg.announce_s:
        return frames, []
    msgs = [
        FrameLink(
            me,
            now,
            peer,
            link.transform.x_m,
            link.transform.y_m,
            link.transform.theta_rad,
            min(1.0, max(0.0, link.score)),
            link.source.value if link.source in (LinkSource.MAP, LinkSource.RENDEZVOUS) else "composed",
        )
        for peer, link in sorted(frames.links.items())
    ]
    return replace(frames, announced_s=now), msgs


def tag(m: Message, frame: RobotId | None) -> Message:
    """An outgoing pose, report or map marked with the frame it is in."""
    if isinstance(m, (RobotState, EvaderReport, MapUpdate)) and m.frame != frame:
        return replace(m, frame=frame)
    return m
