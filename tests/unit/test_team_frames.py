"""Unknown start poses: links between frames, state transformation, rendezvous, map warping."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.config import load_config
from agent.coordination import rendezvous as rdv
from agent.coordination import team_frames as tf
from agent.coordination.team_frames import Link, LinkSource, TeamFrames
from agent.core import fold
from agent.core.state import AgentState, build_context, initial_state
from agent.estimation import map_merge
from agent.estimation.tracking.tracks import Track, TrackStatus
from agent.protocol.messages import EvaderReport, FrameLink, MapUpdate, RobotState
from agent.types import Pose2, RobotId, Role, wrap_angle

P1, P2, P3 = (RobotId(Role.PURSUER, n) for n in (1, 2, 3))
T12 = Pose2(3.0, -2.0, math.radians(70.0))  # pursuer 2's frame into pursuer 1's


def _close(a: Pose2, b: Pose2, m: float = 1e-9, rad: float = 1e-9) -> bool:
    return math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) <= m and abs(wrap_angle(a.theta_rad - b.theta_rad)) <= rad


def test_a_sighting_is_transformed_between_frames() -> None:
    """An evader report made in pursuer 2's frame lands where the same sighting is in pursuer
    1's: observer, position, bearing, velocity and covariance all moved by the link."""
    obs2 = Pose2(1.0, 2.0, 0.3)
    ev2 = (4.0, 3.0)
    cov2 = (0.09, 0.0, 0.0, 0.01)  # long along x in frame 2
    r = EvaderReport(P2, 5.0, obs2, ev2, cov2, 0.1, 1.0, 8.0, None, 0.0, (0.4, 0.0), frame=P2)
    out = tf.transform_report(r, T12, P1)
    assert out.frame == P1
    assert _close(out.observer, T12.compose(obs2))
    ev1 = T12.compose(Pose2(*ev2, 0.0))
    assert out.position == pytest.approx((ev1.x_m, ev1.y_m))
    th = T12.theta_rad
    assert out.velocity_mps == pytest.approx((0.4 * math.cos(th), 0.4 * math.sin(th)))
    c = np.array(out.covariance).reshape(2, 2)
    major = np.linalg.eigh(c)[1][:, 1]  # the long axis turned by 70 degrees
    assert abs(abs(major @ [math.cos(th), math.sin(th)]) - 1.0) < 1e-9
    b = tf.transform_report(replace(r, position=None, bearing_rad=0.5), T12, P1)
    assert b.bearing_rad == pytest.approx(wrap_angle(0.5 + th))


def test_three_pursuers_compose_consistently() -> None:
    """Pursuer 1 holds a link to 2 and hears 2's link to 3: it composes 1<-3; it also takes 3's
    link to itself (inverted) when it has no other; the chain is consistent both ways."""
    t23 = Pose2(-1.0, 4.0, math.radians(-35.0))
    frames = TeamFrames(mine=P1)
    frames = tf.with_own(frames, P2, Link(T12, 0.9, LinkSource.MAP, 1.0))
    frames = tf.heard_link(frames, FrameLink(P2, 2.0, P3, t23.x_m, t23.y_m, t23.theta_rad, 0.8, "map"))
    frames, new = tf.resolve(frames, 3.0)
    assert new == [P2, P3]
    assert frames.links[P3].source is LinkSource.COMPOSED
    assert _close(frames.links[P3].transform, T12.compose(t23))
    # a point of frame 3 lands at the same place through 2 or directly
    p3 = Pose2(2.0, 1.0, 0.4)
    assert _close(frames.links[P3].transform.compose(p3), T12.compose(t23.compose(p3)))
    # from 3's side: hearing 1's link to 3 gives 3<-1 as its inverse
    f3 = tf.heard_link(
        TeamFrames(mine=P3), FrameLink(P1, 4.0, P3, *_xyz(frames.links[P3].transform), 0.8, "composed")
    )
    f3, _ = tf.resolve(f3, 4.0)
    assert _close(f3.links[P1].transform.compose(frames.links[P3].transform), Pose2(0.0, 0.0, 0.0))


def _xyz(p: Pose2) -> tuple[float, float, float]:
    return (p.x_m, p.y_m, p.theta_rad)


def test_a_heard_link_that_disagrees_is_counted_not_used() -> None:
    frames = tf.with_own(TeamFrames(mine=P1), P2, Link(T12, 0.9, LinkSource.MAP, 1.0))
    wrong = T12.inverse()
    frames = tf.heard_link(frames, FrameLink(P2, 2.0, P1, wrong.x_m + 1.0, wrong.y_m, wrong.theta_rad, 0.9))
    frames, _ = tf.resolve(frames, 3.0)
    assert frames.conflicts == 1
    assert frames.links[P2].transform == T12  # own evidence wins


def _track(tid: int, x: float, y: float, stamp: float) -> Track:
    return Track(tid, (x, y, 0.0, 0.0), tuple(np.eye(4).ravel() * 0.01), stamp, TrackStatus.CONFIRMED)


def _walk(n: int, rng: np.random.Generator, people: int) -> tuple[rdv.Evidence, list[Pose2]]:
    """Pursuer 2 driving an arc in its own frame, seen by pursuer 1's tracker (with 0.05 m
    noise) among ``people`` walkers, 5 scans a second."""
    ev: rdv.Evidence = {}
    path = []
    for k in range(n):
        t = 0.2 * k
        own = Pose2(0.1 * k, 0.5 * math.sin(0.1 * k), 0.0)  # in frame 2
        path.append(own)
        st = RobotState(P2, t, own, 0.0, 0.0, "search", frame=P2)
        seen = T12.compose(own)
        tracks = [_track(1, seen.x_m + rng.normal(0, 0.05), seen.y_m + rng.normal(0, 0.05), t)]
        for j in range(people):
            tracks.append(_track(10 + j, *(rng.uniform(-5, 5, 2) + np.array([seen.x_m, seen.y_m])), t))
        ev = rdv.observe(ev, {P2: st}, tuple(tracks), Pose2(seen.x_m - 2.0, seen.y_m, 0.0), t)
    return ev, path


def test_rendezvous_gives_the_transform_in_a_two_robot_scene() -> None:
    """Seen for 8 s among three walkers, pursuer 2's frame is found within 5 cm and 1 degree."""
    ev, _ = _walk(40, np.random.default_rng(3), people=3)
    found = rdv.links(ev)
    assert [f.peer for f in found] == [P2]
    assert _close(found[0].transform, T12, m=0.05, rad=math.radians(1.0))


def test_rendezvous_needs_a_path_long_enough_and_a_body_that_fits() -> None:
    """A teammate seen for only a second, or only walkers (no track follows it), gives no link."""
    short, _ = _walk(5, np.random.default_rng(1), people=2)
    assert rdv.links(short) == []
    ev, _ = _walk(40, np.random.default_rng(2), people=3)
    assert [f.peer for f in rdv.links(ev)] == [P2]
    # drop the pairs of the teammate's own track: only walkers are left
    only_people = {P2: tuple(p for p in ev[P2] if not _on_teammate(p))}
    assert len(only_people[P2]) >= 40
    assert rdv.links(only_people) == []


def _on_teammate(p: rdv.Pair) -> bool:
    seen = T12.compose(Pose2(p[3], p[4], 0.0))
    return math.hypot(p[1] - seen.x_m, p[2] - seen.y_m) < 0.3


def test_a_map_warped_into_another_frame_and_back_keeps_its_walls() -> None:
    q = np.zeros((60, 80), dtype=np.int8)
    q[10, 5:70] = 64  # a wall
    q[15:50, 30] = 64
    m = MapUpdate(P2, 1.0, 0.05, -1.0, 2.0, q, frame=P2)
    there = map_merge.transformed(m, T12, P1)
    assert there.frame == P1
    assert round(there.origin_x_m / 0.05, 6).is_integer() and round(there.origin_y_m / 0.05, 6).is_integer()
    back = map_merge.transformed(there, T12.inverse(), P2)
    walls = map_merge.from_update(back).logodds > 1.0
    ox, oy = round((m.origin_x_m - back.origin_x_m) / 0.05), round((m.origin_y_m - back.origin_y_m) / 0.05)
    orig = np.zeros_like(walls)
    orig[oy : oy + 60, ox : ox + 80] = q > 0
    inter = np.logical_and(walls, orig).sum()
    assert inter >= 0.8 * orig.sum()  # bilinear twice blurs a wall by a cell, no more


def _pursuer(me: RobotId) -> AgentState:
    config = load_config(None, game={"unknown_starts": True})
    return initial_state(build_context(me, config, None, Pose2(0.0, 0.0, 0.0)))


def test_an_unlinked_teammate_is_held_and_placed_once_linked() -> None:
    """Unknown starts: pursuer 2's state is not a peer of pursuer 1 until a link exists; with
    2's link to 1 heard, the next state arrives in 1's frame."""
    s = _pursuer(P1)
    assert s.frames.mine == P1
    pose2 = Pose2(1.0, 0.5, 0.2)
    st = RobotState(P2, 1.0, pose2, 0.3, 0.0, "search", (2.0, 0.0), frame=P2)
    s, _ = fold.fold_messages(s, (st,), 1.0, [])
    assert P2 not in s.peers.states and P2 in s.frames.held_states
    t21 = T12.inverse()
    link = FrameLink(P2, 1.5, P1, t21.x_m, t21.y_m, t21.theta_rad, 0.9, "rendezvous")
    s, _ = fold.fold_messages(s, (link,), 1.5, [])
    s = replace(s, frames=tf.resolve(s.frames, 1.5)[0])
    s, _ = fold.fold_messages(s, (replace(st, stamp_s=2.0),), 2.0, [])
    assert _close(s.peers.states[P2].pose, T12.compose(pose2), m=1e-9, rad=1e-9)
    assert s.peers.states[P2].target == pytest.approx(_xy(T12.compose(Pose2(2.0, 0.0, 0.0))))


def _xy(p: Pose2) -> tuple[float, float]:
    return (p.x_m, p.y_m)


def test_known_starts_change_nothing() -> None:
    """With known starts messages pass untouched and nothing is held."""
    config = load_config(None)
    s = initial_state(build_context(P1, config, None, Pose2(0.0, 0.0, 0.0)))
    assert s.frames.known
    st = RobotState(P2, 1.0, Pose2(1.0, 0.5, 0.2), 0.3, 0.0, "search")
    s, _ = fold.fold_messages(s, (st,), 1.0, [])
    assert s.peers.states[P2] == st and not s.frames.held_states
    assert tf.tag(st, None) is st


def test_a_pursuer_going_round_a_tracked_body_still_publishes_a_valid_state() -> None:
    """Avoiding a walker (a tracked object, not a robot) must not make the robot's own state
    one the protocol refuses: its teammates would drop every state and lose it (heartbeat)."""
    from agent.core.step import _own_state
    from agent.navigation.limit_cycle import Avoidance
    from agent.protocol.messages import check_plausible

    s = _pursuer(P1)
    s = replace(s, pose=Pose2(1.0, 1.0, 0.0))
    walker = RobotId(Role.OBJECT, 7)
    s = replace(s, nav=replace(s.nav, avoidance=Avoidance(walker, (2.0, 1.0), 1, 0.5, 0.0)))
    st = _own_state(s, 3.0)
    assert st.avoiding is None
    assert check_plausible(st) is st
    s = replace(s, nav=replace(s.nav, avoidance=Avoidance(P2, (2.0, 1.0), 1, 0.5, 0.0)))
    assert _own_state(s, 3.0).avoiding == P2  # a robot is still named (the dynamic role rule)
