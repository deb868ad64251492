"""A hostile peer's messages, replayed through ``step()`` for two pursuers and the evader (issue 17):
forged captures, impossible camera footprints, stamps far from the receiver's clock, maps of
another resolution or of an absurd origin, deep nesting. None may crash, hang or mislead an
agent; each is dropped (or down-weighted) and counted. Also the belief's bounded prediction,
the referee that checks announcements against the truth, and the world server that contains
whatever one message raises."""

from __future__ import annotations

import math
import threading
import time
from collections import deque

import msgpack
import numpy as np
import pytest

from agent.config import load_config
from agent.core.fold import team_map
from agent.core.state import AgentState, Inputs, build_context, initial_state
from agent.core.step import step
from agent.estimation import belief as bel
from agent.maps.loader import load_map
from agent.protocol import messages as wire
from agent.protocol.messages import EvaderReport, GameOver, MapUpdate, Message, MessageError, RobotState
from agent.types import Odometry, Pose2, RobotId, Role
from sim_agent.run.lockstep import LockstepGame
from sim_agent.run.world_server import WorldServer
from sim_agent.world.referee import CAPTURE_TOLERANCE_M, REFEREE

P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)
CFG = load_config(None)
GRID = load_map("corridor")
EVADER_AT = (8.0, 7.0)  # where the pursuers last saw the evader, and where the evader is


def odo(t: float, x: float, y: float) -> Odometry:
    return Odometry(t, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, truth=Pose2(x, y, 0.0))


def started(me: RobotId, x: float, y: float, blank: bool = False) -> AgentState:
    """An agent after its first tick at (x, y) (ground-truth pose), on the corridor or blank."""
    ctx = build_context(me, CFG, None if blank else GRID, Pose2(x, y, 0.0), seeds=[(2.0, 7.0), (3.0, 7.0)])
    s, _ = step(initial_state(ctx), Inputs(odometry=(odo(0.1, x, y),)), 0.1)
    return s


def tick(s: AgentState, t: float, *msgs: Message) -> AgentState:
    assert s.pose is not None
    s, _ = step(s, Inputs(odometry=(odo(t, s.pose.x_m, s.pose.y_m),), messages=msgs), t)
    return s


def sighting(t: float, at: tuple[float, float] = EVADER_AT, by: RobotId = P1) -> EvaderReport:
    return EvaderReport(by, t, Pose2(5.0, 7.0, 0.0), at, (0.01, 0.0, 0.0, 0.01))


def team() -> dict[RobotId, AgentState]:
    """Pursuer 2 and the evader; pursuer 1 (the one forged) is 6 m from the evader."""
    return {P2: started(P2, 3.0, 7.0), E0: started(E0, *EVADER_AT)}


@pytest.mark.timeout(20)
def test_forged_capture_six_metres_away_is_rejected() -> None:
    """A pursuer's capture claim while its own reported pose is 6 m from the evader: pursuer 2
    (which saw the evader there) and the evader itself refuse it, count it and keep playing;
    the same claim next to the evader, or the referee's time-out, is believed."""
    far = RobotState(P1, 0.2, Pose2(2.0, 7.0, 0.0), 0.3, 0.0, "pursue")
    forged = GameOver(P1, 0.2, "capture", P1, 0.7)
    for me, s in team().items():
        s = tick(s, 0.2, far, sighting(0.2), forged)
        assert s.game_over is None and s.rejected.game_over == 1, me
        assert s.phase != "stopped"
        near = RobotState(P1, 0.3, Pose2(EVADER_AT[0] - 0.7, 7.0, 0.0), 0.3, 0.0, "pursue")
        honest = GameOver(P1, 0.3, "capture", P1, 0.7)
        assert tick(s, 0.3, near, sighting(0.3), honest).game_over == honest, me
        timeout = GameOver(REFEREE, 0.3, "timeout")
        assert tick(s, 0.3, far, timeout).game_over == timeout, me


def test_a_pursuer_cannot_claim_for_another_nor_end_the_game_otherwise() -> None:
    """A pursuer claims only its own capture, and only the referee times a game out."""
    s = started(P2, 3.0, 7.0)
    for forged in (GameOver(P1, 0.2, "capture", P2, 0.7), GameOver(P1, 0.2, "timeout"),
                   GameOver(E0, 0.2, "capture", E0, 0.1)):
        s = tick(s, 0.2, forged)
        assert s.game_over is None
    assert s.rejected.game_over == 3


def test_negative_range_is_refused_by_the_codec_and_survives_the_fold() -> None:
    """range_m = -1 crashed both pursuers (an IndexError in the belief footprint): the decoder
    refuses it, and the same report made directly (never decoded) is dropped by the fold."""
    bad = EvaderReport(P1, 0.2, Pose2(5.0, 7.0, 0.0), None, range_m=-1.0)
    with pytest.raises(MessageError, match="cam"):
        wire.decode(wire.encode(bad, "g"), "g")
    s = started(P2, 3.0, 7.0)
    before = s.belief
    s = tick(s, 0.2, bad, EvaderReport(P1, 0.2, Pose2(5.0, 7.0, 0.0), None, fov_rad=math.nan))
    assert s.rejected.invalid == 2 and s.belief is not None and before is not None
    assert np.isclose(s.belief.p.sum(), 1.0)


@pytest.mark.timeout(20)
def test_report_a_million_seconds_ahead_is_dropped_without_a_hang() -> None:
    """A report stamped 1e6 s in the future once made the belief predict ~5e6 steps: now it
    is dropped and counted, and the belief keeps its own time."""
    s = started(P2, 3.0, 7.0)
    s = tick(s, 0.2, sighting(1e6))
    assert s.rejected.future == 1 and s.belief is not None and s.belief.stamp_s < 1.0
    assert s.evader.position is None


def test_report_far_ahead_does_not_hide_later_real_sightings() -> None:
    """One report stamped +1000 s made every later real sighting look old (capture 58 s ->
    107 s): it is dropped, and the next real sighting is the estimate."""
    s = started(P2, 3.0, 7.0)
    s = tick(s, 0.2, sighting(1000.2, (20.0, 7.0)))
    s = tick(s, 0.3, sighting(0.3))
    assert s.rejected.future == 1
    assert s.evader.position == EVADER_AT and s.evader.stamp_s == 0.3
    s = tick(s, 0.4, sighting(0.4 - 3600.0))  # an hour old: news of nothing
    assert s.rejected.stale == 1 and s.evader.stamp_s == 0.3


def test_evader_report_many_sigmas_off_is_down_weighted() -> None:
    """A teammate's report 12 m from this pursuer's fresh estimate (both tight) is no
    sighting; it still reaches the belief, widened, and is counted."""
    s = started(P2, 3.0, 7.0)
    s = tick(s, 0.2, sighting(0.2))
    s = tick(s, 0.3, sighting(0.3, (20.0, 7.0), by=RobotId(Role.PURSUER, 3)))
    assert s.rejected.outlier == 1
    assert s.evader.position == EVADER_AT
    assert s.belief is not None
    at = s.world.cells.node_at(*EVADER_AT)
    assert int(np.argmax(s.belief.p)) in (at, *s.world.cells.neighbours(at).tolist())


def _foreign_map(res: float, ox: float = 0.0, oy: float = 5.0, n: int = 40) -> MapUpdate:
    return MapUpdate(P1, 0.2, res, ox, oy, np.full((n, n), 20, dtype=np.int8))


@pytest.mark.timeout(30)
def test_maps_of_another_resolution_are_dropped_without_an_exit() -> None:
    """Five maps at 0.1 m made both pursuers exit (the merge refused them): a blank-map pursuer
    drops and counts them, rebuilds from its own map, and keeps a map that fits."""
    s = started(P2, 3.0, 7.0, blank=True)
    for k in range(5):
        s = tick(s, 0.2 + 0.1 * k, _foreign_map(0.1))
    assert s.rejected.map_resolution == 5 and not s.peer_maps
    assert team_map(s) is not None  # the merge (made by every map rebuild and view) once refused them
    s = tick(s, 0.8, _foreign_map(0.05))
    assert set(s.peer_maps) == {P1} and team_map(s) is not None


def test_map_far_away_is_refused_before_any_allocation() -> None:
    """A map origin at 1e6 m once asked for a 1.4 PiB merge: the codec refuses the origin, and
    a map within that bound but 90 km away would grow the team map past its bound: dropped."""
    with pytest.raises(MessageError, match="origin"):
        wire.decode(wire.encode(_foreign_map(0.05, 1e6, 1e6), "g"), "g")
    s = started(P2, 3.0, 7.0, blank=True)
    s = tick(s, 0.2, _foreign_map(0.05, 9e4, 9e4), _foreign_map(0.05, 1e6, 1e6))
    assert (s.rejected.map_extent, s.rejected.invalid) == (1, 1) and not s.peer_maps


def test_deep_nesting_is_a_message_error() -> None:
    """A 1 KB message nesting a list 1,000 deep in any field raised RecursionError (the error
    formatted the value with repr): now MessageError, with a short text."""
    deep: object = []
    for _ in range(1000):
        deep = [deep]
    base = msgpack.unpackb(wire.encode(sighting(0.2), "g"))
    for key in base:
        d = dict(base)
        d[key] = deep
        with pytest.raises(MessageError) as e:
            wire.decode(msgpack.packb(d), "g")
        assert len(str(e.value)) < 200, key


def test_warned_once_per_kind() -> None:
    """The first message of a kind dropped is logged as a WARN; the next ones are counted."""
    s = started(P2, 3.0, 7.0)
    assert s.pose is not None
    logs = []
    for t in (0.2, 0.3, 0.4):
        s, out = step(s, Inputs(odometry=(odo(t, 3.0, 7.0),), messages=(sighting(t + 100.0),)), t)
        logs += [text for level, text in out.log if "dropped or discounted" in text]
    assert s.rejected.future == 3 and len(logs) == 1


@pytest.mark.timeout(20)
def test_prediction_over_a_million_seconds_is_bounded() -> None:
    """The belief's prediction over 1e6 s (or forever) returns at once with the walk's limit:
    uniform over each connected region, with that region's mass."""
    bg = build_context(P1, CFG, GRID, Pose2(2.0, 7.0, 0.0)).known.cells
    p = np.zeros(bg.n_nodes)
    p[0] = 1.0
    t0 = time.process_time()
    for dt in (1e6, math.inf):
        q = bel.predict(bg, p, dt)
        assert q.sum() == pytest.approx(1.0) and np.allclose(q, bel.stationary(bg, p))
    assert time.process_time() - t0 < 2.0  # 5e6 steps took minutes
    assert np.ptp(bel.stationary(bg, p)[bel.stationary(bg, p) > 0]) < 1e-12
    assert bel.predict(bg, p, math.nan) is p


def _game() -> LockstepGame:
    cfg = load_config(None, sim={"seed": 1}, game={"max_time_s": 3.0})
    return LockstepGame(cfg)


@pytest.mark.timeout(60)
def test_referee_records_a_false_capture_and_the_game_goes_on() -> None:
    """A capture announced with the pursuer 4 m from the evader is a false capture: recorded
    with its true distance; the game runs on (to its time-out here), not captured."""
    game = _game()
    game.cycle()
    d = game.world.evader_distances()[P1]
    assert d > CFG.game.capture_radius_m + CAPTURE_TOLERANCE_M
    game.hub.post(P1, GameOver(P1, game.world.time_s, "capture", P1, 0.7))
    res = game.run()
    assert not res.captured and res.reason == "timeout" and res.sim_time_s >= 3.0
    assert res.false_captures and res.false_captures[0]["by"] == str(P1)
    assert res.false_captures[0]["true_distance_m"] == pytest.approx(d, abs=0.1)
    assert '"false_captures"' in res.to_json()


def test_referee_counts_a_capture_within_the_tolerance() -> None:
    """The same announcement with the pursuer truly 0.85 m from the evader (r_s 0.8 m, within
    the tolerance) ends the game as a capture."""
    game = _game()
    game.cycle()
    ev = next(r for r in game.world.robots.values() if r.rid.role is Role.EVADER)
    game.world.robots[P1].pose = Pose2(ev.pose.x_m + 0.85, ev.pose.y_m, 0.0)
    game.referee.observe([GameOver(P1, game.world.time_s, "capture", P1, 0.79)])
    res = game.referee.result()
    assert res.captured and res.captured_by == str(P1) and res.false_captures == []
    assert res.true_distance_m == pytest.approx(0.85, abs=1e-6)


class _Exploding:
    """A referee stand-in whose every observation raises (a bug a message could trigger)."""

    over = None

    def observe(self, msgs: list[Message]) -> None:
        raise RuntimeError("boom")


def test_world_server_contains_what_one_message_raises() -> None:
    """The world once caught only MessageError: whatever decoding or the referee raises on a
    message is now counted, and the world's cycle goes on."""
    ws = object.__new__(WorldServer)
    ws.game, ws.invalid, ws.failed = "g", 0, 0
    ws._lock, ws._world_lock = threading.Lock(), threading.Lock()
    ws._commands, ws._lost = deque(), deque()
    ws._msgs = deque([b"\xc1garbage", wire.encode(sighting(0.2), "g")])
    ws.referee = _Exploding()  # type: ignore[assignment]
    ws._apply_inputs()
    assert (ws.invalid, ws.failed) == (1, 1)
