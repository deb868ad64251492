"""The team bus over Eclipse Zenoh: one session per process, msgpack messages, liveliness.

Key space (see :mod:`agent.protocol.keys`): every robot publishes its state and evader
reports under its own key and subscribes to everyone's; game-wide events go to
``pe/<game>/events``. Each robot holds a liveliness token ``pe/<game>/alive/<role>/<id>``;
when a token disappears (process died, link lost for longer than the lease) the others get a
``lost`` input. Zenoh callbacks only decode and enqueue into bounded queues; malformed or
foreign messages are counted and dropped, never raised. Sessions are opened from the command
line's flags in :mod:`agent.transport.session`.

Maps travel as tile deltas on ``.../map`` (:mod:`agent.estimation.map_tiles`). The bus keeps a
layer of the stream it published and serves it on its queryable ``.../map/full``: a
:class:`~agent.protocol.messages.MapRequest` the core publishes becomes a query (to one
pursuer, or to ``pe/<game>/pursuer/*/map/full`` for all) whose replies, decoded in the
callback, arrive through :meth:`ZenohBus.drain` like any message. Queries to this robot wait
in the queryable's channel and are answered in :meth:`ZenohBus.drain`, on the agent's thread
(no Zenoh call in a callback). ``sent_bytes`` counts the bytes published per topic.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from agent.estimation import map_tiles
from agent.estimation.map_tiles import Layer
from agent.ports import Inbox
from agent.protocol import keys
from agent.protocol import messages as wire
from agent.protocol.messages import (
    EvaderReport,
    GameOver,
    MapRequest,
    MapTiles,
    MapUpdate,
    Message,
    RobotState,
)
from agent.types import RobotId, Role

log = logging.getLogger(__name__)

QUEUE_LEN = 1024
QUERY_TIMEOUT_S = 2.0  # a map request's replies are awaited this long (the core asks again on a gap)
MAP_FULL = "map/full"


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
        self.sent_bytes: dict[str, int] = dict.fromkeys(
            ("state", "evader", "events", "map", "map_full", "map_request"), 0)
        self._stream: Layer | None = None  # this robot's map stream as published, for the queryable
        self._pubs = {
            topic: session.declare_publisher(
                keys.robot_topic(game, me, topic),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
                express=True,
            )
            for topic in ("state", "evader")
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
            for t in ("state", "evader", "map")
        ]
        self._subs.append(session.declare_subscriber(keys.events(game), self._on_sample))
        self._map_key = keys.robot_topic(game, me, MAP_FULL)
        self._queryable = session.declare_queryable(self._map_key)  # a channel, read in drain()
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

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is None:
            return  # an error reply or a time-out: the core asks again while the gap lasts
        self._on_sample(reply.ok)

    def publish(self, msg: Message) -> None:
        payload = wire.encode(msg, self.game)
        if isinstance(msg, RobotState):
            self._put("state", self._pubs["state"], payload)
        elif isinstance(msg, EvaderReport):
            self._put("evader", self._pubs["evader"], payload)
        elif isinstance(msg, MapTiles):
            self._stream, _ = map_tiles.absorb(self._stream, msg)
            self._put("map", self._pubs["map"], payload)
        elif isinstance(msg, MapUpdate):  # a whole map (not sent by agents since issue 13)
            self._put("map", self._pubs["map"], payload)
        elif isinstance(msg, MapRequest):
            target = (keys.robot_topic(self.game, msg.target, MAP_FULL) if msg.target is not None
                      else keys.role_topic(self.game, Role.PURSUER, MAP_FULL))
            self.sent_bytes["map_request"] += len(payload)
            self.session.get(target, self._on_reply, payload=payload, timeout=QUERY_TIMEOUT_S)
        elif isinstance(msg, GameOver):
            self._put("events", self._events, payload)

    def _put(self, topic: str, pub: zenoh.Publisher, payload: bytes) -> None:
        self.sent_bytes[topic] += len(payload)
        pub.put(payload)

    def _answer_queries(self) -> None:
        """Answer the map requests waiting in the queryable's channel, from the own stream."""
        while (query := self._queryable.try_recv()) is not None:
            try:
                body = query.payload.to_bytes() if query.payload is not None else b""
                req = wire.decode(body, self.game)
                if not isinstance(req, MapRequest):
                    raise wire.MessageError(f"a map query holds a {type(req).__name__}")
            except wire.MessageError as e:
                self.invalid += 1
                log.debug("dropped map query on %s: %s", query.key_expr, e)
                query.drop()
                continue
            stream = self._stream
            reply = map_tiles.serve(stream, req, self.me, stream.stamp_s) if stream is not None else None
            if reply is not None and req.sender != self.me:
                payload = wire.encode(reply, self.game)
                self.sent_bytes["map_full"] += len(payload)
                query.reply(self._map_key, payload)
            query.drop()

    def drain(self) -> Inbox:
        self._answer_queries()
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
            self._queryable.undeclare()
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
