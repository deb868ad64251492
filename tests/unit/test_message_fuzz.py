"""Fuzzing the team message decoder and the fold (issue 17).

* ``decode`` on random bytes and on random msgpack structures (the message's own keys with
  values of every type: huge ints, NaN and infinities, bytes for strings, deep lists, maps
  with non-string keys) raises :class:`MessageError` and nothing else, and never through the
  decoder's safety net (:data:`agent.protocol.messages.UNEXPECTED`): the validator itself
  knows every case.
* Any message the decoder accepts, built from the dataclasses' fields with extreme values,
  can be folded by any agent (a pursuer on the prior map, one on a blank map, the evader)
  through ``step()`` in bounded time (a deadline per example) without an exception.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from agent.config import load_config
from agent.core.state import AgentState, Inputs, build_context, initial_state
from agent.core.step import step
from agent.maps.loader import load_map
from agent.protocol import messages as wire
from agent.protocol.messages import (
    PROTOCOL_VERSION,
    EvaderReport,
    GameOver,
    MapUpdate,
    Message,
    MessageError,
    RobotState,
)
from agent.types import Odometry, Pose2, RobotId, Role

GAME = "g1"
NOW_S = 10.0  # the receivers' clock when the fuzzed messages arrive


def _decode_cleanly(payload: bytes) -> Message | None:
    """The decoded message, or None on a MessageError the validator raised itself."""
    try:
        return wire.decode(payload, GAME)
    except MessageError as e:
        assert not str(e).startswith(wire.UNEXPECTED), str(e)
        return None


# ------------------------------------------------------------------ the decoder on garbage


@settings(max_examples=2000, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_raise_only_message_error(data: bytes) -> None:
    _decode_cleanly(data)


LEAVES = st.one_of(
    st.none(), st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e308, -1e308, 5e-324, -0.0]),
    st.text(max_size=12), st.binary(max_size=12),
    st.sampled_from(["pursuer/1", "evader/0", "world/0", "object/3", "pursuer/99999999999", "team", "capture",
                     "pursue", "state", "evader", "map", "game_over", b"pursuer/1", b"state"]),
)
VALUES = st.recursive(
    LEAVES,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5),
        st.dictionaries(st.one_of(st.text(max_size=6), st.integers(-3, 3)), inner, max_size=4),
    ),
    max_leaves=10,
)
KEYS = ["v", "game", "from", "t", "type", "pose", "vel", "phase", "target", "avoiding", "frame", "observer",
        "pos", "cov", "cam", "bearing", "reason", "by", "dist", "res", "origin", "size", "cells"]
HEAD = {"v": PROTOCOL_VERSION, "game": GAME, "from": "pursuer/1", "t": 1.0}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(["state", "evader", "map", "game_over"]),
    st.dictionaries(st.sampled_from(KEYS), VALUES, max_size=12),
    st.booleans(),
)
@pytest.mark.slow  # a few seconds: the fast tier stays under two minutes
def test_random_structures_raise_only_message_error(kind: str, body: dict[str, Any], headed: bool) -> None:
    """A map of the message's keys holding anything; with ``headed`` a valid head first, so
    the body's validation is reached."""
    d = {**HEAD, "type": kind, **body} if headed else body
    _decode_cleanly(msgpack.packb(d, use_bin_type=True))


_ODD = [None, True, False, 0, -1, 2**63 - 1, -(2**63), 2**64 - 1, 0.0, -0.0, math.nan, math.inf, -math.inf,
        1e308, 5e-324, "", "pursuer/1", "evader/0", "world/0", "object/1", "pursuer/-1", "team", "capture",
        "state", "evader", "map", "game_over", "pursue", b"", b"pursuer/1", b"\x78\x9c"]


def _random_value(rng: np.random.Generator, depth: int) -> object:
    """A random msgpack value: odd leaves, lists and maps (string or int keys), nested."""
    k = int(rng.integers(0, 10))
    if depth > 0 and k == 0:
        return [_random_value(rng, depth - 1) for _ in range(int(rng.integers(0, 5)))]
    if depth > 0 and k == 1:
        return {(str(int(rng.integers(0, 3))) if rng.random() < 0.5 else int(rng.integers(-2, 3))):
                _random_value(rng, depth - 1) for _ in range(int(rng.integers(0, 4)))}
    if k == 2:
        return [float(x) for x in rng.normal(0.0, 10.0 ** rng.integers(0, 6), int(rng.integers(0, 5)))]
    if k == 3:
        return float(rng.normal(0.0, 10.0 ** rng.integers(0, 12)))
    return _ODD[int(rng.integers(0, len(_ODD)))]


def test_thousands_of_random_structures_raise_only_message_error() -> None:
    """5,000 seeded random messages: the schema's keys (a valid head most of the time) with
    random values nested up to four deep."""
    rng = np.random.default_rng(17)
    for _ in range(5000):
        keys = rng.choice(KEYS, size=int(rng.integers(0, 10)), replace=False)
        body = {str(k): _random_value(rng, 4) for k in keys}
        kind = str(rng.choice(["state", "evader", "map", "game_over"]))
        d = {**HEAD, "type": kind, **body} if rng.random() < 0.8 else body
        _decode_cleanly(msgpack.packb(d, use_bin_type=True))


def _deep(n: int) -> object:
    v: object = []
    for _ in range(n):
        v = [v]
    return v


SAMPLES: list[Message] = [
    RobotState(RobotId(Role.PURSUER, 1), 1.0, Pose2(1.0, 2.0, 0.5), 0.3, 0.1, "pursue", (3.0, 4.0)),
    EvaderReport(RobotId(Role.PURSUER, 1), 1.0, Pose2(1.0, 1.0, 0.0), (4.0, 5.0), (0.1, 0.0, 0.0, 0.2)),
    GameOver(RobotId(Role.EVADER, 0), 1.0, "capture", RobotId(Role.PURSUER, 1), 0.7),
    MapUpdate(RobotId(Role.PURSUER, 1), 1.0, 0.05, 0.0, 0.0, np.zeros((3, 4), dtype=np.int8)),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_deep_nesting_in_every_field_is_a_message_error(msg: Message) -> None:
    """Every field of every message type replaced by a list nested 1,000 deep (a dict too)."""
    base = msgpack.unpackb(wire.encode(msg, GAME))
    for key in base:
        for deep in (_deep(1000), {"a": _deep(1000)}):
            with pytest.raises(MessageError) as e:
                wire.decode(msgpack.packb({**base, key: deep}), GAME)
            assert len(str(e.value)) < 200 and not str(e.value).startswith(wire.UNEXPECTED)


P1, AT0 = RobotId(Role.PURSUER, 1), Pose2(0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    ("msg", "match"),
    [
        (EvaderReport(RobotId(Role.PURSUER, 1), 1.0, Pose2(0, 0, 0), None, range_m=-1.0), "cam"),
        (EvaderReport(RobotId(Role.PURSUER, 1), 1.0, Pose2(0, 0, 0), None, range_m=1e3), "cam"),
        (EvaderReport(RobotId(Role.PURSUER, 1), 1.0, Pose2(0, 0, 0), None, fov_rad=0.0), "cam"),
        (EvaderReport(RobotId(Role.PURSUER, 1), 1.0, Pose2(0, 0, 0), None, fov_rad=7.0), "cam"),
        (EvaderReport(P1, 1.0, AT0, (1.0, 1.0), (1.0, 0.5, -0.5, 1.0)), "symmetric"),
        (EvaderReport(P1, 1.0, AT0, (1.0, 1.0), (1.0, 2.0, 2.0, 1.0)), "semi-definite"),
        (EvaderReport(P1, 1.0, AT0, (1.0, 1.0), (1e5, 0.0, 0.0, 1.0)), "cov"),
        (EvaderReport(P1, 1.0, AT0, (1.0, 1.0), velocity_mps=(30.0, 0.0)), "vel"),
        (EvaderReport(RobotId(Role.PURSUER, 1), 1.0, Pose2(0, 0, 0), (2e5, 1.0)), "pos"),
        (RobotState(RobotId(Role.PURSUER, 1), 1.0, Pose2(1e6, 0, 0), 0.0, 0.0, "idle"), "pose"),
        (RobotState(RobotId(Role.PURSUER, 1), 1.0, Pose2(0, 0, 1e300), 0.0, 0.0, "idle"), "pose"),
        (RobotState(RobotId(Role.PURSUER, 1), 1.0, Pose2(0, 0, 0), 25.0, 0.0, "idle"), "vel"),
        (RobotState(RobotId(Role.PURSUER, 5000), 1.0, Pose2(0, 0, 0), 0.0, 0.0, "idle"), "from"),
        (GameOver(RobotId(Role.PURSUER, 1), 1.0, "capture", RobotId(Role.PURSUER, 1), -0.5), "dist"),
        (MapUpdate(RobotId(Role.PURSUER, 1), 1.0, 0.05, 2e5, 0.0, np.zeros((2, 2), np.int8)), "origin"),
        (MapUpdate(RobotId(Role.PURSUER, 1), 1.0, 2.0, 0.0, 0.0, np.zeros((2, 2), np.int8)), "resolution"),
    ],
)
def test_values_no_robot_can_send_are_refused(msg: Message, match: str) -> None:
    """Well-typed messages whose values no robot can send: the decoder refuses them, and
    :func:`check_plausible` (the fold's check for messages it did not decode) too."""
    with pytest.raises(MessageError, match=match):
        wire.decode(wire.encode(msg, GAME), GAME)
    with pytest.raises(MessageError):
        wire.check_plausible(msg)


def test_error_messages_are_bounded() -> None:
    """A 1 MB string, a huge int and bytes in an error message are shown short."""
    base = msgpack.unpackb(wire.encode(SAMPLES[0], GAME))
    for value in ("x" * 1_000_000, 2**64 - 1, b"\x00" * 1_000_000, [1.5] * 100_000):
        with pytest.raises(MessageError) as e:
            wire.decode(msgpack.packb({**base, "phase": value}), GAME)
        assert len(str(e.value)) < 200


# ------------------------------------------------------------------ the fold of accepted messages

CFG = load_config(None)
GRID = load_map("corridor")
P2, E0 = RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)


def _odo(t: float, x: float, y: float) -> Odometry:
    return Odometry(t, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, truth=Pose2(x, y, 0.0))


def _started(me: RobotId, x: float, y: float, blank: bool) -> AgentState:
    ctx = build_context(me, CFG, None if blank else GRID, Pose2(x, y, 0.0), seeds=[(2.0, 7.0), (3.0, 7.0)])
    s, _ = step(initial_state(ctx), Inputs(odometry=(_odo(1.0, x, y),)), 1.0)
    return s


# frozen states: every example starts from the same ones (a blank map rebuilds at NOW_S)
AGENTS = {"pursuer": _started(P2, 3.0, 7.0, False), "blank pursuer": _started(P2, 3.0, 7.0, True),
          "evader": _started(E0, 8.0, 7.0, False)}

EXTREME = st.sampled_from([0.0, -0.0, 1e-300, -1e-300, 5e-324, 1e5, -1e5, 99999.9, 1e300, -1e300, 1e-9])
WILD = st.one_of(st.floats(allow_nan=True, allow_infinity=True), EXTREME)


def mostly(sane: st.SearchStrategy[Any], wild: st.SearchStrategy[Any] = WILD) -> st.SearchStrategy[Any]:
    """``sane`` nine times in ten, else ``wild``: a message of a dozen fields is then often
    accepted whole, and then often with an extreme value the bounds let through."""
    return st.integers(0, 9).flatmap(lambda i: wild if i == 0 else sane)


FLOATS = mostly(st.floats(-30.0, 30.0))
NEAR = mostly(st.floats(-5.0, 20.0))  # round the corridor, or anywhere
ANGLES = mostly(st.floats(-7.0, 7.0))
ROBOTS = st.builds(RobotId, st.sampled_from([Role.PURSUER, Role.EVADER, Role.WORLD]),
                   mostly(st.integers(0, 3), st.integers(0, 2**40)))
STAMPS = mostly(st.floats(NOW_S - 70.0, NOW_S + 10.0))
POINTS = st.tuples(NEAR, NEAR)
POSES = st.builds(Pose2, NEAR, NEAR, ANGLES)


@st.composite
def _covariances(draw: st.DrawFn) -> tuple[float, float, float, float]:
    a, b = draw(mostly(st.floats(0.0, 1e4))), draw(mostly(st.floats(0.0, 1e4)))
    c = draw(mostly(st.floats(-1.0, 1.0)))
    off = c * math.sqrt(abs(a * b)) if math.isfinite(c) and abs(c) <= 1.0 else c
    return (a, off, off, b)


@st.composite
def _maps(draw: st.DrawFn) -> MapUpdate:
    # at most 5 m a side: a map that walls in the whole of a receiver's own map crashes a map
    # rebuild (test_a_map_walling_in_the_robot_is_survived below), which is not the codec's to refuse
    h, w = draw(st.integers(1, 100)), draw(st.integers(1, 100))
    fill = draw(st.sampled_from(["zeros", "full", "random"]))
    if fill == "random":
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        cells = rng.integers(-128, 128, (h, w), dtype=np.int8)
    else:
        cells = np.full((h, w), 0 if fill == "zeros" else draw(st.integers(-128, 127)), dtype=np.int8)
    res = draw(st.sampled_from([0.05, 0.05, 0.1, 0.005, 1.0, 0.0500000001]))
    return MapUpdate(draw(ROBOTS), draw(STAMPS), res, draw(NEAR), draw(NEAR), cells)


MESSAGES = st.one_of(
    st.builds(RobotState, ROBOTS, STAMPS, POSES, FLOATS, FLOATS,
              st.sampled_from(["search", "pursue", "flee", "hide", "idle", "stopped", "wander"]),
              st.one_of(st.none(), POINTS), st.one_of(st.none(), ROBOTS)),
    st.builds(EvaderReport, ROBOTS, STAMPS, POSES, st.one_of(st.none(), POINTS),
              st.one_of(st.none(), _covariances()), ANGLES, mostly(st.floats(0.01, 2 * math.pi)),
              mostly(st.floats(0.5, 100.0)), st.one_of(st.none(), ANGLES),
              mostly(st.floats(0.0, 1.0)), st.one_of(st.none(), st.tuples(FLOATS, FLOATS))),
    st.builds(GameOver, ROBOTS, STAMPS, st.sampled_from(["capture", "timeout", "abort", "explored"]),
              st.one_of(st.none(), ROBOTS), st.one_of(st.none(), FLOATS)),
    _maps(),
)


@pytest.mark.slow  # a few seconds: the fast tier stays under two minutes
@settings(max_examples=300, deadline=2000, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(MESSAGES, min_size=1, max_size=4), st.sampled_from(sorted(AGENTS)))
def test_any_accepted_message_folds_without_an_exception(msgs: list[Message], who: str) -> None:
    """Messages through the encoder and decoder; whatever is accepted, folded in one tick."""
    accepted = [m for m in (_decode_cleanly(wire.encode(m, GAME)) for m in msgs) if m is not None]
    assume(accepted)
    s = AGENTS[who]
    assert s.pose is not None
    s, out = step(s, Inputs(odometry=(_odo(NOW_S, s.pose.x_m, s.pose.y_m),), messages=tuple(accepted)), NOW_S)
    assert s.tick == AGENTS[who].tick + 1 and all(math.isfinite(c) for c in out.command)
    if s.belief is not None:
        assert np.isclose(s.belief.p.sum(), 1.0)


def test_a_map_walling_in_the_robot_is_survived() -> None:
    """A teammate's map, on the team lattice and of sane size, marking every cell round a
    blank-map pursuer occupied: the rebuilt map has no free cell, so the agent keeps planning
    on the structure it had (and does not rebuild on every tick)."""
    s = AGENTS["blank pursuer"]
    assert s.pose is not None
    wall = MapUpdate(P1, NOW_S, 0.05, -50.0, -50.0, np.full((2000, 2000), 20, dtype=np.int8))
    before = s.world
    after, _ = step(s, Inputs(odometry=(_odo(NOW_S, s.pose.x_m, s.pose.y_m),), messages=(wall,)), NOW_S)
    assert after.world.cells is before.cells and after.world.sources != before.sources
