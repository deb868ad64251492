"""Team message codec: round trips and rejection of malformed or foreign messages."""

from __future__ import annotations

import contextlib
import math

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.protocol import messages as wire
from agent.protocol.messages import EvaderReport, GameOver, MessageError, RobotState
from agent.types import Pose2, RobotId, Role

P1, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.EVADER, 0)
SAMPLES = [
    RobotState(P1, 12.5, Pose2(1.0, -2.0, 0.5), 0.4, -0.1, "pursue", (3.0, 4.0), RobotId(Role.PURSUER, 2)),
    RobotState(E0, 0.0, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, "wander"),
    EvaderReport(P1, 3.2, Pose2(1.0, 1.0, 0.0), (4.0, 5.0), (0.1, 0.0, 0.0, 0.2), 0.3, 1.0, 8.0),
    EvaderReport(P1, 3.3, Pose2(1.0, 1.0, 0.0), None),
    EvaderReport(P1, 3.4, Pose2(1.0, 1.0, 0.0), None, None, 0.2, 1.0, 8.0, 0.7, 0.02),
    GameOver(E0, 71.2, "capture", P1, 0.79),
    GameOver(RobotId(Role.WORLD, 0), 300.0, "timeout"),
    RobotState(P1, 1.0, Pose2(1.0, 2.0, 0.1), 0.0, 0.0, "search", frame=P1),
    EvaderReport(P1, 3.5, Pose2(1.0, 1.0, 0.0), (4.0, 5.0), frame=P1),
    wire.FrameLink(P1, 9.0, RobotId(Role.PURSUER, 2), 3.0, -1.5, 0.7, 0.93, "map"),
]


@pytest.mark.parametrize("msg", SAMPLES)
def test_round_trip(msg: wire.Message) -> None:
    """encode then decode gives the same message back."""
    assert wire.decode(wire.encode(msg, "g1"), "g1") == msg


def test_foreign_game_and_version_are_rejected() -> None:
    """A message of another game, or of another protocol version, is refused."""
    payload = wire.encode(SAMPLES[0], "g1")
    with pytest.raises(MessageError, match="game"):
        wire.decode(payload, "g2")
    d = msgpack.unpackb(payload)
    d["v"] = 99
    with pytest.raises(MessageError, match="version"):
        wire.decode(msgpack.packb(d), "g1")


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("pose", [1.0, 2.0], "pose"),
        ("pose", [1.0, math.nan, 0.0], "finite"),
        ("vel", "fast", "vel"),
        ("phase", "dancing", "phase"),
        ("from", "robot/1", "robot id"),
        ("avoiding", "robot/1", "avoiding"),
        ("avoiding", 3, "avoiding"),
        ("type", "hello", "unknown message type"),
        ("t", True, "finite number"),
    ],
)
def test_malformed_fields_are_rejected(field: str, value: object, match: str) -> None:
    """Each wrong field type or value gives a MessageError that says which field."""
    d = msgpack.unpackb(wire.encode(SAMPLES[0], "g1"))
    d[field] = value
    with pytest.raises(MessageError, match=match):
        wire.decode(msgpack.packb(d), "g1")


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("bearing", b"abc", "bearing"),
        ("bearing", [1.0], "bearing"),
        ("bearing", [math.nan, 0.1], "bearing"),
        ("bearing", [True, 0.1], "bearing"),
        ("cam", [0.0, 1.0], "cam"),
    ],
)
def test_malformed_report_fields_are_rejected(field: str, value: object, match: str) -> None:
    """A camera report whose bearing-only sighting or camera footprint is malformed is refused."""
    d = msgpack.unpackb(wire.encode(SAMPLES[4], "g1"))
    d[field] = value
    with pytest.raises(MessageError, match=match):
        wire.decode(msgpack.packb(d), "g1")


@given(st.binary(max_size=300))
def test_garbage_never_raises_anything_but_message_error(data: bytes) -> None:
    """Arbitrary bytes either decode or raise MessageError, never anything else."""
    with contextlib.suppress(MessageError):
        wire.decode(data, "g1")


KEYS = ["v", "game", "from", "t", "type", "pose", "vel", "phase", "pos", "cam", "observer", "reason", "by",
        "dist", "avoiding", "target", "seen", "cells"]
VALUES = st.one_of(st.none(), st.integers(min_value=-(2**63), max_value=2**64 - 1), st.floats(),
                   st.text(max_size=8), st.lists(st.floats(), max_size=4), st.binary(max_size=9))


@given(st.dictionaries(st.sampled_from(KEYS), VALUES, max_size=16))
def test_wrong_shapes_never_raise_anything_but_message_error(d: dict[str, object]) -> None:
    """Well-formed msgpack maps with wrong contents are rejected cleanly."""
    d.setdefault("v", 1)
    d.setdefault("game", "g1")
    with contextlib.suppress(MessageError):
        wire.decode(msgpack.packb(d), "g1")


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("frame", "pursuer/2", "team frame or the sender's own"),
        ("t", 1e12, "'t'"),
        ("from", "pursuer/5000", "robot number"),
        ("pose", [1e6, 0.0, 0.0], "pose"),
        ("vel", [0.4, 100.0], "vel"),
        ("target", [math.inf, 0.0], "target"),
    ],
)
def test_values_no_robot_can_send_are_rejected(field: str, value: object, match: str) -> None:
    """Well-typed values beyond the protocol's bounds (another frame, a stamp past the year
    5000, a robot number no team has, a pose 1000 km away, a turn rate of 100 rad/s)."""
    d = msgpack.unpackb(wire.encode(SAMPLES[0], "g1"))
    d[field] = value
    with pytest.raises(MessageError, match=match):
        wire.decode(msgpack.packb(d), "g1")


def test_bounds_let_every_honest_sample_through() -> None:
    """The bounds are not tighter than what the agents send: every sample, and the extremes
    the bounds allow (a full-turn camera at 100 m, a 1e4 m^2 variance), decode."""
    edge = EvaderReport(P1, 0.0, Pose2(-1e5, 1e5, math.pi), (1e5, -1e5), (1e4, 0.0, 0.0, 1e4), 0.0,
                        2 * math.pi, 100.0, None, 0.0, (20.0, 0.0))
    for msg in [*SAMPLES, edge]:
        assert wire.check_plausible(msg) is msg
        assert wire.decode(wire.encode(msg, "g1"), "g1") == msg
