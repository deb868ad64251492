"""Maps as deltas (issue 13): the tiled copy-on-write grid, the tile stream with its sequence
numbers, gap repair, and the team map kept up to date tile by tile."""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimation import map_merge, map_tiles
from agent.estimation.map_tiles import Share, TeamMaps
from agent.estimation.occupancy import (
    GridConfig,
    LogOddsGrid,
    TiledGrid,
    empty_grid,
    empty_tiles,
    integrate_scan,
    integrate_tiles,
    to_occupancy_grid,
)
from agent.protocol import messages as wire
from agent.protocol.messages import MapRequest, MapTiles
from agent.types import Pose2, RobotId, Role
from tests.worlds import ROOM, raycast

CFG = GridConfig()
P1, P2, P3 = (RobotId(Role.PURSUER, i) for i in (1, 2, 3))
T = CFG.tile_cells


def wire_trip(msg: wire.Message) -> wire.Message:
    return wire.decode(wire.encode(msg, "g"), "g")


def cells(g: LogOddsGrid) -> dict[tuple[int, int], float]:
    """Non-zero cells by team-lattice index."""
    c0, r0 = round(g.origin_x_m / g.resolution_m), round(g.origin_y_m / g.resolution_m)
    rows, cols = np.nonzero(g.logodds)
    return {(int(c) + c0, int(r) + r0): float(g.logodds[r, c]) for r, c in zip(rows, cols, strict=True)}


def test_tiled_integration_is_the_dense_one_and_copies_only_touched_tiles() -> None:
    """Scans from a few poses give the same cells tiled as dense; a scan leaves the tiles it
    did not reach as the very same arrays (no whole-grid copy)."""
    dense = empty_grid(CFG, Pose2(0.0, 0.0, 0.0))
    tiled = empty_tiles(CFG, Pose2(0.0, 0.0, 0.0))
    poses = [(0.0, 0.0, 0.0), (1.0, 0.5, 1.2), (3.5, 2.0, 2.8), (-2.0, 3.0, -1.0)]
    for x, y, th in poses:
        scan = raycast(ROOM, (x, y, th), beams=181, max_range=8.0)
        dense = integrate_scan(dense, scan, Pose2(x, y, th), CFG)
        before = tiled
        tiled = integrate_tiles(tiled, scan, Pose2(x, y, th), CFG)
        kept = [k for k in before.tiles if tiled.tiles[k] is before.tiles[k]]
        assert len(kept) < len(before.tiles) or not before.tiles
        for a in tiled.tiles.values():
            assert not a.flags.writeable
    assert cells(tiled.dense()) == cells(dense)
    # a scan seen only to the right (facing +x from the right wall's side) keeps the left tiles
    scan = raycast(ROOM, (4.5, 0.0, 0.0), beams=181, max_range=0.4)
    after = integrate_tiles(tiled, scan, Pose2(4.5, 0.0, 0.0), CFG)
    left = [k for k in tiled.tiles if (k[0] + 1) * T * CFG.resolution_m < 3.0]
    assert left and all(after.tiles[k] is tiled.tiles[k] for k in left)
    assert any(after.tiles.get(k) is not tiled.tiles.get(k) for k in after.tiles)


def random_step(grid: TiledGrid, rng: np.random.Generator) -> TiledGrid:
    """A few random tiles changed (copy-on-write), sometimes far off, so the extent grows."""
    tiles = dict(grid.tiles)
    base = (int(rng.integers(-3, 4)), int(rng.integers(-3, 4)))
    for _ in range(int(rng.integers(1, 5))):
        k = (base[0] + int(rng.integers(-2, 3)), base[1] + int(rng.integers(-2, 3)))
        old = tiles.get(k, np.zeros((T, T), np.float32))
        new = old.copy()
        r, c = rng.integers(0, T, 2)
        new[r : r + 8, c : c + 8] += rng.choice([CFG.l_free, CFG.l_hit])
        new = np.clip(new, CFG.l_min, CFG.l_max)
        new.flags.writeable = False
        tiles[k] = new
    c0 = min([grid.bounds[0], *(k[0] * T for k in tiles)])
    r0 = min([grid.bounds[1], *(k[1] * T for k in tiles)])
    c1 = max([grid.bounds[2], *((k[0] + 1) * T for k in tiles)])
    r1 = max([grid.bounds[3], *((k[1] + 1) * T for k in tiles)])
    return TiledGrid(tiles, grid.resolution_m, T, (c0, r0, c1, r1))


def scratch(own: TiledGrid, peers: dict[RobotId, TiledGrid]) -> LogOddsGrid:
    """The old way: the own map merged with every teammate's whole quantised map."""
    return map_merge.merge(
        [own.dense(), *(map_merge.from_update(map_merge.to_update(g.dense(), r, 0.0))
                        for r, g in sorted(peers.items()))], CFG)


def same_map(a: LogOddsGrid, b: LogOddsGrid) -> None:
    ca, cb = cells(a), cells(b)
    assert ca.keys() == cb.keys()
    assert np.allclose([ca[k] for k in ca], [cb[k] for k in ca], atol=1e-5)
    (oa, ob) = (to_occupancy_grid(a), to_occupancy_grid(b))
    assert oa.data.shape == ob.data.shape
    assert (oa.origin_x_m, oa.origin_y_m) == pytest.approx((ob.origin_x_m, ob.origin_y_m))
    assert np.array_equal(oa.data, ob.data)


def test_incremental_team_map_equals_the_whole_map_merge_after_many_random_deltas() -> None:
    """Two teammates publish deltas of randomly changing maps; pursuer 1 folds them as they
    arrive (through the codec) while its own map changes too: its team map equals, cell for
    cell, the from-scratch merge of its map and the teammates' quantised maps, all along."""
    rng = np.random.default_rng(7)
    start = empty_tiles(CFG, Pose2(0.0, 0.0, 0.0))
    own = start
    peers = {P2: start, P3: start}
    shares = {P2: Share(), P3: Share()}
    team = TeamMaps()
    for step in range(60):
        now = 0.5 * (step + 1)
        own = random_step(own, rng) if rng.random() < 0.5 else own
        for r in (P2, P3):
            if rng.random() < 0.7:
                peers[r] = random_step(peers[r], rng)
            shares[r], msg = map_tiles.delta(shares[r], peers[r], r, now, idle_s=2.0, tile_s=0.0)
            if msg is not None:
                got = wire_trip(msg)
                assert isinstance(got, MapTiles)
                team = team.apply(got)
        if step % 6 == 0:
            same_map(team.grid(own, CFG), scratch(own, peers))
    same_map(team.grid(own, CFG), scratch(own, peers))
    assert not any(lay.gap for lay in team.layers.values())
    assert {r: lay.seq for r, lay in team.layers.items()} == {r: s.seq for r, s in shares.items()}


def test_a_lost_delta_shows_as_a_gap_and_the_reply_repairs_it() -> None:
    """Delta 3 is lost: delta 4 leaves a gap, the core asks for what changed after 2, the
    teammate's stream answers, and the layer is whole again (with delta 4 still in)."""
    rng = np.random.default_rng(3)
    grid = empty_tiles(CFG, Pose2(0.0, 0.0, 0.0))
    share, stream, team = Share(), None, TeamMaps()
    for step in range(1, 7):
        grid = random_step(grid, rng)
        share, msg = map_tiles.delta(share, grid, P2, float(step), idle_s=2.0, tile_s=0.0)
        assert msg is not None and msg.seq == step
        stream, _ = map_tiles.absorb(stream, msg)  # the teammate's bus keeps its own stream
        if step != 3:
            team = team.apply(msg)
        if step == 4:
            assert team.layers[P2].gap and team.layers[P2].seq == 2
            team, asks = map_tiles.gaps(team, P1, 4.0, repair_s=1.0)
            assert asks == [MapRequest(P1, 4.0, P2, 2, share.epoch_s)]
            assert map_tiles.gaps(team, P1, 4.5, repair_s=1.0)[1] == []  # asked already
            reply = map_tiles.serve(stream, asks[0], P2, 4.0)
            assert reply is not None and reply.base == 2 and reply.seq == 4
    assert reply is not None
    team = team.apply(reply)  # arrives after deltas 5 and 6: must not undo them
    lay = team.layers[P2]
    assert not lay.gap and lay.seq == 6
    same_map(team.grid(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), CFG),
             scratch(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), {P2: grid}))


def test_a_heartbeat_reveals_a_lost_last_delta_and_a_late_joiner_gets_the_whole_map() -> None:
    rng = np.random.default_rng(5)
    grid = random_step(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), rng)
    share, m1 = map_tiles.delta(Share(), grid, P2, 1.0, idle_s=2.0, tile_s=0.0)
    assert m1 is not None
    grid = random_step(grid, rng)
    share, m2 = map_tiles.delta(share, grid, P2, 1.5, idle_s=2.0, tile_s=0.0)  # lost
    assert m2 is not None
    assert map_tiles.delta(share, grid, P2, 2.0, idle_s=2.0, tile_s=0.0)[1] is None  # not idle yet
    share, beat = map_tiles.delta(share, grid, P2, 3.5, idle_s=2.0, tile_s=0.0)
    assert beat is not None and len(beat.keys) == 0 and beat.seq == beat.base == 2
    team = TeamMaps().apply(m1).apply(beat)
    assert team.layers[P2].gap
    # a robot that joins now hears only the heartbeat, asks for everything, gets it whole
    late = TeamMaps().apply(beat)
    stream = map_tiles.absorb(map_tiles.absorb(None, m1)[0], m2)[0]
    late, asks = map_tiles.gaps(late, P3, 3.6, repair_s=1.0)
    assert [a.since for a in asks] == [0]
    full = map_tiles.serve(stream, MapRequest(P3, 3.6, None), P2, 3.6)
    assert full is not None and full.base == 0
    late = late.apply(wire_trip(full))  # type: ignore[arg-type]
    assert not late.layers[P2].gap
    same_map(late.grid(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), CFG),
             scratch(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), {P2: grid}))


def test_a_restarted_teammate_replaces_its_old_map_and_stale_news_is_ignored() -> None:
    rng = np.random.default_rng(9)
    old = random_step(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), rng)
    _, m_old = map_tiles.delta(Share(), old, P2, 1.0, idle_s=2.0, tile_s=0.0)
    new = random_step(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), np.random.default_rng(10))
    _, m_new = map_tiles.delta(Share(), new, P2, 50.0, idle_s=2.0, tile_s=0.0)
    assert m_old is not None and m_new is not None and m_new.epoch_s > m_old.epoch_s
    team = TeamMaps().apply(m_old).apply(m_new).apply(m_old)
    empty = empty_tiles(CFG, Pose2(0.0, 0.0, 0.0))
    same_map(team.grid(empty, CFG), scratch(empty, {P2: new}))


def test_tile_messages_round_trip_and_reject_malformed_input() -> None:
    rng = np.random.default_rng(1)
    grid = random_step(empty_tiles(CFG, Pose2(0.0, 0.0, 0.0)), rng)
    _, msg = map_tiles.delta(Share(), grid, P2, 1.0, idle_s=2.0, tile_s=0.0)
    assert msg is not None
    assert wire_trip(msg) == msg
    req = MapRequest(P1, 2.0, None)
    assert wire_trip(req) == req
    assert wire_trip(MapRequest(P1, 2.0, P2, 7, 1.0)) == MapRequest(P1, 2.0, P2, 7, 1.0)


def test_new_tiles_go_at_once_and_a_tile_sent_before_at_most_every_tile_s() -> None:
    """A tile never sent goes at the next look; a changed tile sent before waits until
    ``tile_s`` after its last send; then the sender's record is the grid's own again."""
    base = np.zeros((T, T), np.float32)
    base[:4, :4] = -1.2
    base.flags.writeable = False
    grid = TiledGrid({(0, 0): base}, CFG.resolution_m, T, (0, 0, 2 * T, T))
    share, first = map_tiles.delta(Share(), grid, P2, 0.0, idle_s=10.0, tile_s=2.0)
    assert first is not None and first.keys.tolist() == [[0, 0]]
    more = base.copy()
    more[:4, :4] = -1.6
    more.flags.writeable = False
    grid = TiledGrid({(0, 0): more, (1, 0): base}, CFG.resolution_m, T, grid.bounds)
    share, now = map_tiles.delta(share, grid, P2, 0.5, idle_s=10.0, tile_s=2.0)
    assert now is not None and now.keys.tolist() == [[1, 0]]
    share, later = map_tiles.delta(share, grid, P2, 1.0, idle_s=10.0, tile_s=2.0)
    assert later is None
    share, due = map_tiles.delta(share, grid, P2, 2.0, idle_s=10.0, tile_s=2.0)
    assert due is not None and due.keys.tolist() == [[0, 0]] and due.seq == 3
    assert share.sent is grid.tiles  # every tile up to date again
