"""SLAM maps shared by the team: the map message codec, merging, and a lock-step game with
every robot localising by SLAM."""

from __future__ import annotations

import math
import zlib

import msgpack
import numpy as np
import pytest

from agent.config import load_config
from agent.core.fold import team_map
from agent.estimation import map_merge
from agent.estimation.occupancy import GridConfig, LogOddsGrid
from agent.protocol import messages as wire
from agent.protocol.messages import PROTOCOL_VERSION, MapUpdate, MessageError
from agent.types import RobotId, Role
from sim_agent.run.lockstep import LockstepGame

P1, P2 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2)


def grid(values: list[list[float]], ox: float, oy: float, res: float = 0.05) -> LogOddsGrid:
    a = np.array(values, dtype=np.float32)
    a.flags.writeable = False
    return LogOddsGrid(a, res, ox, oy)


def test_map_message_round_trip_quantises_to_a_sixteenth() -> None:
    """A grid goes out as a MapUpdate and comes back within 1/32 log-odds, in place."""
    rng = np.random.default_rng(0)
    g = grid(rng.uniform(-4.0, 4.0, (30, 50)).tolist(), -1.25, 3.5)
    msg = map_merge.to_update(g, P1, 12.0)
    back = wire.decode(wire.encode(msg, "g"), "g")
    assert isinstance(back, MapUpdate) and back == msg
    out = map_merge.from_update(back)
    assert (out.origin_x_m, out.origin_y_m, out.resolution_m) == (-1.25, 3.5, 0.05)
    assert np.abs(out.logodds - g.logodds).max() <= 1.0 / 32.0 + 1e-6


def _raw_map(**over: object) -> bytes:
    d: dict[str, object] = {"v": PROTOCOL_VERSION, "game": "g", "from": "pursuer/1", "t": 1.0, "type": "map",
                            "res": 0.05, "origin": [0.0, 0.0], "size": [4, 3],
                            "cells": zlib.compress(bytes(12))}
    d.update(over)
    return msgpack.packb(d, use_bin_type=True)  # type: ignore[no-any-return]


@pytest.mark.parametrize(
    ("over", "match"),
    [
        ({"size": [5, 3]}, "expected 15"),
        ({"size": [0, 3]}, "size"),
        ({"size": [1 << 13, 1 << 13]}, "size"),
        ({"cells": b"not zlib"}, "map cells"),
        ({"cells": zlib.compress(bytes(10**6))}, "expected 12"),
        ({"res": 0.0}, "resolution"),
        ({"origin": [0.0, math.inf]}, "finite"),
    ],
)
def test_malformed_maps_are_rejected_without_inflating(over: dict[str, object], match: str) -> None:
    """Wrong sizes, garbage, a compression bomb or bad placement raise MessageError."""
    with pytest.raises(MessageError, match=match):
        wire.decode(_raw_map(**over), "g")


def test_merge_sums_log_odds_on_one_lattice() -> None:
    """Two maps offset by whole cells merge into their union; overlapping cells add, and
    the sum is clamped to the mapper's limits."""
    a = grid([[1.0, 1.0], [1.0, 1.0]], 0.0, 0.0)
    b = grid([[3.5, -1.0], [2.0, 2.0]], 0.05, 0.05)
    m = map_merge.merge([a, b], GridConfig(l_min=-4.0, l_max=4.0))
    assert m.logodds.shape == (3, 3) and (m.origin_x_m, m.origin_y_m) == (0.0, 0.0)
    assert m.logodds.tolist() == [[1.0, 1.0, 0.0], [1.0, 4.0, -1.0], [0.0, 2.0, 2.0]]


def test_merge_refuses_different_resolutions() -> None:
    with pytest.raises(ValueError, match="resolution"):
        map_merge.merge([grid([[0.0]], 0.0, 0.0), grid([[0.0]], 0.0, 0.0, res=0.1)])


@pytest.mark.slow  # a whole game: over 5 s
def test_slam_game_captures_and_the_team_map_covers_both_pursuers() -> None:
    """Every robot localises by SLAM (no ground truth): the game still ends in capture with
    no collision, poses stay within 0.25 m of the truth, and each pursuer's team map holds
    its teammate's map (walls near both start poses)."""
    cfg = load_config(None, sim={"seed": 1}, game={"max_time_s": 200.0})
    g = LockstepGame(cfg, localization="slam")
    worst = 0.0
    while g.referee.over is None:
        g.cycle()
        for rid, runner in g.runners.items():
            p, t = runner.state.pose, g.world.robots[rid].pose
            if p is not None:
                worst = max(worst, math.hypot(p.x_m - t.x_m, p.y_m - t.y_m))
    g.cycle()
    r = g.referee.result()
    assert r.captured and r.robot_robot_collisions == 0 and r.robot_wall_collisions == 0
    assert worst < 0.25
    p1 = g.runners[P1].state
    assert set(p1.peer_maps) == {P2}
    merged = team_map(p1)
    assert merged is not None
    for rid in (P1, P2):
        # the robot itself drove through its start: that cell is free in the merged map
        t = g.world.robots[rid].pose
        s = g.runners[rid].state.ctx.start_pose
        col = int((s.x_m - merged.origin_x_m) / merged.resolution_m)
        row = int((s.y_m - merged.origin_y_m) / merged.resolution_m)
        assert merged.logodds[row, col] < 0.0, (rid, t)
    # what pursuer 2 mapped and pursuer 1 never saw is known in pursuer 1's team map
    own = g.runners[P1].state.localizer.grid  # type: ignore[union-attr]
    theirs = map_merge.from_update(p1.peer_maps[P2])
    rows, cols = np.nonzero(np.abs(theirs.logodds) > 0.3)
    x = theirs.origin_x_m + (cols + 0.5) * theirs.resolution_m
    y = theirs.origin_y_m + (rows + 0.5) * theirs.resolution_m

    def at(gr: LogOddsGrid) -> np.ndarray:
        c = np.floor((x - gr.origin_x_m) / gr.resolution_m).astype(int)
        r = np.floor((y - gr.origin_y_m) / gr.resolution_m).astype(int)
        inside = (r >= 0) & (c >= 0) & (r < gr.logodds.shape[0]) & (c < gr.logodds.shape[1])
        out = np.zeros(len(x), dtype=np.float32)
        out[inside] = gr.logodds[r[inside], c[inside]]
        return out

    only_theirs = at(own) == 0.0
    assert only_theirs.sum() > 100
    assert (at(merged)[only_theirs] != 0.0).mean() > 0.99


@pytest.mark.timeout(60)
def test_maps_travel_between_two_zenoh_buses_on_loopback() -> None:
    """A MapUpdate published on one bus arrives intact on another (tcp on 127.0.0.1,
    multicast scouting off)."""
    import socket
    import time

    import zenoh

    from agent.transport.session import make_zenoh_config
    from agent.transport.zenoh_bus import ZenohBus

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    a = ZenohBus(zenoh.open(make_zenoh_config(listen=[ep], no_multicast_scouting=True)), "m1", P1)
    b = ZenohBus(zenoh.open(make_zenoh_config(connect=[ep], no_multicast_scouting=True)), "m1", P2)
    try:
        rng = np.random.default_rng(1)
        msg = map_merge.to_update(grid(rng.uniform(-4, 4, (400, 600)).round().tolist(), 0.0, 0.0), P2, 4.0)
        got: list[MapUpdate] = []
        deadline = time.monotonic() + 20.0
        while not got and time.monotonic() < deadline:
            b.publish(msg)
            time.sleep(0.2)
            got = [m for m in a.drain().messages if isinstance(m, MapUpdate)]
        assert got and got[0] == msg
    finally:
        a.close()
        b.close()
