"""Maps as deltas over Zenoh (issue 13): three buses on loopback (tcp on 127.0.0.1, multicast
scouting off). A pursuer that restarts (new session, blank state) gets the whole team map from
its teammates' queryables within 2 s; a dropped delta is repaired from the sequence gap."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable

import numpy as np
import pytest
import zenoh

from agent.estimation import map_merge, map_tiles
from agent.estimation.map_tiles import Share, TeamMaps
from agent.estimation.occupancy import GridConfig, LogOddsGrid, TiledGrid, empty_tiles
from agent.protocol.messages import MapTiles, RobotState
from agent.transport.session import make_zenoh_config
from agent.transport.zenoh_bus import ZenohBus
from agent.types import Pose2, RobotId, Role

pytestmark = pytest.mark.timeout(60)

CFG = GridConfig()
T = CFG.tile_cells
P1, P2, P3 = (RobotId(Role.PURSUER, i) for i in (1, 2, 3))
GAME = "mq"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def bus(me: RobotId, ep: str, listen: bool = False) -> ZenohBus:
    conf = (make_zenoh_config(listen=[ep], no_multicast_scouting=True) if listen
            else make_zenoh_config(connect=[ep], no_multicast_scouting=True))
    return ZenohBus(zenoh.open(conf), GAME, me)


def mapped(rng: np.random.Generator, n: int = 40) -> TiledGrid:
    """A map with ``n`` random tiles round the origin."""
    tiles = {}
    for _ in range(n):
        k = (int(rng.integers(-6, 6)), int(rng.integers(-6, 6)))
        a = rng.choice([0.0, CFG.l_free * 3, CFG.l_hit * 2], size=(T, T)).astype(np.float32)
        a.flags.writeable = False
        tiles[k] = a
    return TiledGrid(tiles, CFG.resolution_m, T, (-6 * T, -6 * T, 6 * T, 6 * T))


def changed(grid: TiledGrid, rng: np.random.Generator) -> TiledGrid:
    tiles = dict(grid.tiles)
    k = (int(rng.integers(-6, 6)), int(rng.integers(-6, 6)))
    a = np.full((T, T), CFG.l_hit, np.float32)
    a.flags.writeable = False
    tiles[k] = a
    return TiledGrid(tiles, grid.resolution_m, T, grid.bounds)


def whole(peers: dict[RobotId, TiledGrid]) -> LogOddsGrid:
    """The old whole-map merge of the teammates' quantised maps (with an empty own map)."""
    own = empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)).dense()
    return map_merge.merge([own, *(map_merge.from_update(map_merge.to_update(g.dense(), r, 0.0))
                                  for r, g in sorted(peers.items()))], CFG)


def equal(team: TeamMaps, peers: dict[RobotId, TiledGrid]) -> bool:
    got = team.grid(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), CFG)
    want = whole(peers)
    return got.logodds.shape == want.logodds.shape and bool(np.allclose(got.logodds, want.logodds, atol=1e-5))


def pump(on_tick: Callable[[float], bool], timeout_s: float) -> bool:
    """Call ``on_tick`` (which drains the buses: peers answer queries in drain) every 50 ms
    until it returns True or the time is up."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if on_tick(time.monotonic()):
            return True
        time.sleep(0.05)
    return False


def test_a_restarted_pursuer_gets_the_whole_team_map_within_two_seconds() -> None:
    rng = np.random.default_rng(0)
    ep = free_endpoint()
    p2, p3 = bus(P2, ep, listen=True), bus(P3, ep)
    maps = {P2: mapped(rng), P3: mapped(rng)}
    shares = {P2: Share(), P3: Share()}
    peers = {P2: p2, P3: p3}
    p1 = None
    try:
        for r in (P2, P3):  # their maps so far, published before pursuer 1 (re)starts
            shares[r], msg = map_tiles.delta(shares[r], maps[r], r, 1.0, idle_s=2.0, tile_s=0.0)
            assert msg is not None
            peers[r].publish(msg)
        t0 = time.monotonic()
        p1 = bus(P1, ep)  # the restarted pursuer: new session, blank state
        state = {"team": TeamMaps(), "heard": set()}

        def tick(now: float) -> bool:
            for r, b in peers.items():
                b.drain()  # answers the queries waiting for it
                b.publish(RobotState(r, now, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, "search"))
            assert p1 is not None
            team: TeamMaps = state["team"]  # type: ignore[assignment]
            for m in p1.drain().messages:
                if isinstance(m, RobotState):
                    state["heard"].add(m.sender)  # type: ignore[union-attr]
                elif isinstance(m, MapTiles):
                    team = team.apply(m)
            team, asks = map_tiles.gaps(team, P1, now, 1.0, state["heard"])  # type: ignore[arg-type]
            for a in asks:
                p1.publish(a)
            state["team"] = team
            return set(team.layers) == {P2, P3} and not any(lay.gap for lay in team.layers.values())

        assert pump(tick, timeout_s=10.0)
        elapsed = time.monotonic() - t0
        assert equal(state["team"], maps)  # type: ignore[arg-type]
        print(f"team map after {elapsed:.2f} s")
        assert elapsed < 2.0, f"the team map took {elapsed:.2f} s"
        assert p2.sent_bytes["map_full"] > 0 and p3.sent_bytes["map_full"] > 0
        assert p1.sent_bytes["map_request"] > 0
    finally:
        for b in (p2, p3, p1):
            if b is not None:
                b.close()


class _DropOnce:
    """Stands in for a Zenoh publisher and loses the next put (a delta lost on the link)."""

    def __init__(self, inner: zenoh.Publisher) -> None:
        self.inner, self.drop = inner, True

    def put(self, payload: bytes) -> None:
        if self.drop:
            self.drop = False
            return
        self.inner.put(payload)


def test_a_dropped_delta_is_repaired_from_the_sequence_gap() -> None:
    rng = np.random.default_rng(1)
    ep = free_endpoint()
    p1, p2 = bus(P1, ep, listen=True), bus(P2, ep)
    try:
        grid, share = mapped(rng, 10), Share()
        team = {"team": TeamMaps()}
        sent: list[int] = []

        def receive(now: float) -> None:
            p2.drain()
            t = team["team"]
            for m in p1.drain().messages:
                if isinstance(m, MapTiles):
                    t = t.apply(m)
            t, asks = map_tiles.gaps(t, P1, now, 1.0, {P2})  # as if heard from (its states)
            for a in asks:
                p1.publish(a)
            team["team"] = t

        def publish(now: float) -> None:
            nonlocal grid, share
            grid = changed(grid, rng)
            share, msg = map_tiles.delta(share, grid, P2, now, idle_s=2.0, tile_s=0.0)
            assert msg is not None
            sent.append(msg.seq)
            p2.publish(msg)

        publish(0.0)
        assert pump(lambda now: (receive(now), P2 in team["team"].layers)[1], timeout_s=10.0)
        assert team["team"].layers[P2].seq == 1
        p2._pubs["map"] = _DropOnce(p2._pubs["map"])  # type: ignore[assignment]
        publish(1.0)  # lost
        publish(2.0)
        final = {P2: grid}

        def repaired(now: float) -> bool:
            receive(now)
            lay = team["team"].layers[P2]
            return lay.seq == sent[-1] and not lay.gap

        assert pump(repaired, timeout_s=10.0)
        assert sent == [1, 2, 3]
        assert equal(team["team"], final)
        assert p2.sent_bytes["map_full"] > 0
    finally:
        p1.close()
        p2.close()
