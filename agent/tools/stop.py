"""``pe-agent stop --game ID``: the team-wide stop, every robot of the game at once.

It publishes a :class:`~agent.protocol.messages.GameOver` with reason ``abort`` on the game's
events key ``pe/<game>/events``, which every agent subscribes to. The sender is
``world/0`` (:attr:`~agent.types.Role.WORLD`, "never a robot": the role the simulator's
referee announces time-outs with); the decoder accepts it, and an agent's core, on the first
game-over it hears, sets ``game_over`` and from then on commands zero velocity and reports
the phase ``stopped`` (``agent.core.fold.fold_messages``, ``agent.core.step``). The robot
processes keep running (holding the robot still) until they are stopped themselves.

The message is repeated a few times a second until every robot whose liveliness token is up
has published a state in phase ``stopped``, or ``--wait`` seconds pass, so a robot that was
briefly out of reach still gets it; what each robot answered is printed.

Stamps: an agent drops messages stamped far from its own clock (``Plausibility`` in
``agent.core.fold``), and each robot's clock is its own (robot mode: the host's monotonic
clock, seconds since boot; simulation: the world's time). So the stop is stamped on the
clocks the robots' own states show: one message per group of robots whose clocks agree to
within ``CLOCK_GROUP_S``, each stamped with that group's clock now. It listens up to
``LISTEN_FIRST_S`` for the robots' states first; a robot not heard by then is sent the wall
clock (and its agent may drop that one, until its state is heard). Exit codes: 0 every
robot seen confirmed it stopped, 1 some did not (or no robot of that game answered: check the
game id and the endpoints), 2 a Zenoh or argument error.

The session is opened with the same Zenoh flags as ``pe-agent`` (``-e``, ``-l``, ``-m``,
``--no-multicast-scouting``, ``--cfg``, ``--zenoh-config``); on a TLS team give it the
operator's certificate through ``--zenoh-config`` (see ``pe-agent certs``).
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence

import zenoh

from agent.config import ConfigError, load_config
from agent.protocol import keys
from agent.protocol import messages as wire
from agent.protocol.messages import GameOver, RobotState
from agent.tools import zenoh_error
from agent.transport.session import ZenohFlags
from agent.types import Phase, RobotId, Role

OPERATOR = RobotId(Role.WORLD, 0)
"""The sender of the stop: not a robot, so no agent mistakes it for itself or a teammate."""
REPEAT_PERIOD_S = 0.2  # resend period: robots reconnecting after a Wi-Fi drop still hear it
CLOCK_GROUP_S = 1.0  # robots whose clocks agree this well share one stamp (agents allow a few s ahead)
LISTEN_FIRST_S = 1.0  # robots publish their state at 10 Hz: this long hears every clock that is up


def abort_payload(game: str, stamp_s: float) -> bytes:
    """The encoded team-wide stop for ``game``."""
    return wire.encode(GameOver(OPERATOR, stamp_s, "abort"), game)


class Confirmations:
    """Which robots are up (liveliness) and which reported ``stopped``; fed from Zenoh
    callbacks, so it owns a lock and mutable sets (read only through :meth:`snapshot`)."""

    def __init__(self, game: str) -> None:
        self.game = game
        self._lock = threading.Lock()
        self._alive: set[RobotId] = set()
        self._stopped: set[RobotId] = set()
        self._clocks: dict[RobotId, tuple[float, float]] = {}  # robot -> (its stamp, our monotonic)

    def on_alive(self, sample: zenoh.Sample) -> None:
        rid = keys.robot_from_key(str(sample.key_expr))
        if rid is None:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(rid)
            else:
                self._alive.discard(rid)

    def on_state(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), self.game)
        except wire.MessageError:
            return
        if not isinstance(msg, RobotState):
            return
        with self._lock:
            self._clocks[msg.sender] = (msg.stamp_s, time.monotonic())
            if msg.phase == Phase.STOPPED.value:
                self._stopped.add(msg.sender)

    def clocks_known(self) -> bool:
        """Whether some robot is up and every robot up has shown its clock."""
        with self._lock:
            return bool(self._alive) and self._alive <= set(self._clocks)

    def stamps(self, now_mono: float) -> list[float]:
        """One stamp per group of robot clocks (see the module docstring); wall time if none."""
        with self._lock:
            clocks = list(self._clocks.values())
        return robot_clock_stamps([(s, now_mono - t) for s, t in clocks]) or [time.time()]

    def snapshot(self) -> tuple[frozenset[RobotId], frozenset[RobotId]]:
        """(robots up, robots that reported stopped)."""
        with self._lock:
            return frozenset(self._alive), frozenset(self._stopped)


def robot_clock_stamps(heard: Sequence[tuple[float, float]], group_s: float = CLOCK_GROUP_S) -> list[float]:
    """Each robot clock's reading now, from (its last stamp, seconds since we heard it), one
    per group of clocks within ``group_s``: the group's latest, so none is stamped behind and
    none more than ``group_s`` ahead."""
    out: list[float] = []
    first = -math.inf
    for t in sorted(s + age for s, age in heard):
        if out and t - first <= group_s:
            out[-1] = t
        else:
            first = t
            out.append(t)
    return out


def all_stopped(alive: frozenset[RobotId], stopped: frozenset[RobotId]) -> bool:
    """Every robot seen (up or reporting) has confirmed, and there was at least one."""
    return bool(alive | stopped) and alive <= stopped


def send_stop(
    session: zenoh.Session,
    game: str,
    wait_s: float,
    *,
    clock: Callable[[], float] = time.monotonic,
) -> tuple[frozenset[RobotId], frozenset[RobotId], int]:
    """Publish the stop until every robot confirmed or ``wait_s`` passed; returns
    (robots up, robots stopped, rounds sent). At least one round is always sent."""
    seen = Confirmations(game)
    pub = session.declare_publisher(
        keys.events(game),
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.REAL_TIME,
        express=True,
    )
    subs = [
        session.declare_subscriber(keys.all_robots_topic(game, "state"), seen.on_state),
        session.liveliness().declare_subscriber(keys.alive_all(game), seen.on_alive, history=True),
    ]
    sent = 0
    try:
        deadline = clock() + wait_s
        listen_until = clock() + min(wait_s, LISTEN_FIRST_S)
        while not seen.clocks_known() and clock() < listen_until:
            time.sleep(0.02)
        while True:
            for stamp in seen.stamps(time.monotonic()):
                pub.put(abort_payload(game, stamp))
            sent += 1
            alive, stopped = seen.snapshot()
            if all_stopped(alive, stopped) or clock() >= deadline:
                return alive, stopped, sent
            time.sleep(REPEAT_PERIOD_S)
    finally:
        for s in subs:
            s.undeclare()  # type: ignore[no-untyped-call]
        pub.undeclare()  # type: ignore[no-untyped-call]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pe-agent stop",
        description=(
            "Stop every robot of a game at once: publishes GameOver 'abort' on pe/<game>/events "
            "and waits until each robot reports it stopped."
        ),
        epilog="Exit codes: 0 every robot confirmed, 1 some did not (or none answered), 2 error.",
    )
    p.add_argument("--game", help="the game id (the robots' [game] game_id)")
    p.add_argument("--config", help="a robot's TOML config: its [game] game_id and [zenoh] table")
    p.add_argument("--wait", type=float, default=3.0, metavar="S",
                   help="resend and wait for confirmations this long (default 3 s)")
    ZenohFlags.add_arguments(p.add_argument_group("Zenoh (as in pe-agent)"))
    return p


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.wait < 0:
        p.error("--wait must be non-negative")
    try:
        config = load_config(args.config) if args.config else None
    except ConfigError as e:
        print(f"pe-agent stop: error: {e}", file=sys.stderr)
        return 2
    game = args.game or (config.game.game_id if config else None)
    if not game:
        p.error("give --game ID (or --config with the robots' [game] game_id)")
    try:
        session = zenoh.open(ZenohFlags.from_args(args).config(config.zenoh if config else None))
    except (zenoh.ZError, ValueError) as e:
        where = "check -e, -l, --cfg, --zenoh-config"
        print(f"pe-agent stop: error ({where}): {zenoh_error(e)}", file=sys.stderr)
        return 2
    try:
        alive, stopped, sent = send_stop(session, game, args.wait)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    names = ", ".join(sorted(map(str, stopped))) or "none"
    missing = sorted(map(str, alive - stopped))
    print(f"stop sent to game {game!r} ({sent} times); stopped: {names}")
    if not alive | stopped:
        print(f"no robot of game {game!r} answered: check --game and the endpoints (-e)", file=sys.stderr)
        return 1
    if missing:
        print(f"not confirmed within {args.wait:g} s: {', '.join(missing)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
