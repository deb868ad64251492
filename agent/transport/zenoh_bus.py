"""The team bus over Eclipse Zenoh: one session per process, msgpack messages, liveliness.

Key space (see :mod:`agent.protocol.keys`): every robot publishes its state and evader
reports (and frame links) under its own key and subscribes to everyone's; game-wide events go to
``pe/<game>/events``. Each robot holds a liveliness token ``pe/<game>/alive/<role>/<id>``;
when a token disappears (process died, link lost for longer than the lease) the others get a
``lost`` input. Zenoh callbacks only decode and enqueue into bounded queues; malformed or
foreign messages are counted and dropped, never raised. Sessions are opened from the command
line's flags in :mod:`agent.transport.session`.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from agent.ports import Inbox
from agent.protocol import keys
from agent.protocol import messages as wire
from agent.protocol.messages import EvaderReport, FrameLink, GameOver, MapUpdate, Message, RobotState
from agent.types import RobotId

log = logging.getLogger(__name__)

QUEUE_LEN = 1024


class ZenohBus:
    """The runner's :class:`agent.ports.Bus` over a Zenoh session (owned by the bus)."""

    def __init__(self, session: zenoh.Session, game: str, me: RobotId) -> None:
        self.session, self.game, self.me = session, game, me
        self._lock = threading.Lock()
        self._messages: deque[Message] = deque(maxlen=QUEUE_LEN)
        self._lost: deque[RobotId] = deque(maxlen=QUEUE_LEN)
        self.received = 0
        self.invalid = 0
        self.overflowed = 0
        self._pubs = {
            topic: session.declare_publisher(
                keys.robot_topic(game, me, topic),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                express=True,
            )
            for topic in ("state", "evader", "frames")
        }
        # maps are large and superseded by the next one: lower priority, never block the loop
        self._pubs["map"] = session.declare_publisher(
            keys.robot_topic(game, me, "map"),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.DATA,
        )
        self._events = session.declare_publisher(
            keys.events(game),
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._subs = [
            session.declare_subscriber(keys.all_robots_topic(game, t), self._on_sample)
            for t in ("state", "evader", "map", "frames")
        ]
        self._subs.append(session.declare_subscriber(keys.events(game), self._on_sample))
        self._token = session.liveliness().declare_token(keys.alive(game, me))
        self._alive_sub = session.liveliness().declare_subscriber(
            keys.alive_all(game), self._on_liveliness, history=True
        )

    def _enqueue(self, q: deque[Any], item: Any) -> None:
        with self._lock:
            if len(q) == q.maxlen:
                self.overflowed += 1
            q.append(item)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), self.game)
        except wire.MessageError as e:
            self.invalid += 1
            log.debug("dropped message on %s: %s", sample.key_expr, e)
            return
        if msg.sender == self.me:
            return
        self.received += 1
        self._enqueue(self._messages, msg)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        rid = keys.robot_from_key(str(sample.key_expr))
        if rid is None or rid == self.me:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            self._enqueue(self._lost, rid)

    def publish(self, msg: Message) -> None:
        payload = wire.encode(msg, self.game)
        if isinstance(msg, RobotState):
            self._pubs["state"].put(payload)
        elif isinstance(msg, EvaderReport):
            self._pubs["evader"].put(payload)
        elif isinstance(msg, MapUpdate):
            self._pubs["map"].put(payload)
        elif isinstance(msg, FrameLink):
            self._pubs["frames"].put(payload)
        elif isinstance(msg, GameOver):
            self._events.put(payload)

    def drain(self) -> Inbox:
        with self._lock:
            box = Inbox(list(self._messages), list(self._lost))
            self._messages.clear()
            self._lost.clear()
        return box

    def close(self) -> None:
        """Withdraw the liveliness token and close the session (idempotent)."""
        if self.session.is_closed():
            return
        try:
            self._token.undeclare()
            for s in (*self._subs, self._alive_sub):
                s.undeclare()
        finally:
            self.session.close()


def wait_for_tokens(
    session: zenoh.Session,
    game: str,
    expected: set[RobotId],
    timeout_s: float,
    on_progress: Callable[[set[RobotId]], None] | None = None,
) -> set[RobotId]:
    """Block until every expected robot's liveliness token is present (or the timeout);
    returns the robots seen."""
    seen: set[RobotId] = set()
    cond = threading.Condition()

    def on_token(sample: zenoh.Sample) -> None:
        rid = keys.robot_from_key(str(sample.key_expr))
        if rid is None:
            return
        with cond:
            if sample.kind == zenoh.SampleKind.PUT:
                seen.add(rid)
            else:
                seen.discard(rid)
            cond.notify_all()

    sub = session.liveliness().declare_subscriber(keys.alive_all(game), on_token, history=True)
    try:
        with cond:
            cond.wait_for(lambda: expected <= seen, timeout=timeout_s)
            if on_progress:
                on_progress(set(seen))
            return set(seen)
    finally:
        sub.undeclare()
