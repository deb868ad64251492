"""The team bus over Eclipse Zenoh: one session per process, msgpack messages, liveliness.

Key space (see :mod:`agent.protocol.keys`): every robot publishes its state and evader
reports (and frame links) under its own key and subscribes to everyone's; game-wide events go to
``pe/<game>/events``. Each robot holds a liveliness token ``pe/<game>/alive/<role>/<id>``;
when a token disappears (process died, link lost for longer than the lease) the others get a
``lost`` input. Zenoh callbacks only decode and enqueue into bounded queues; malformed or
foreign messages are counted and dropped, never raised. Sessions are opened from the command
line's flags in :mod:`agent.transport.session`.

Sender binding (:func:`binding_error`): a message must arrive on its own kind's key of the robot
it names as its sender (a ``RobotState`` from pursuer 1 on ``pe/<game>/pursuer/1/state``, a
``FrameLink`` on ``.../frames``); the events key carries only ``GameOver``, from the referee or
operator (``world/0``), a pursuer claiming its own capture, or the evader announcing its own.
Anything else is dropped and counted in ``misbound``. With the TLS deployment's access control
(:mod:`agent.tools.certs`) a robot cannot put under another's keys at all, so the key names the
certificate and the binding names the robot behind a message.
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
from agent.types import RobotId, Role

log = logging.getLogger(__name__)

QUEUE_LEN = 1024
_TOPIC = {RobotState: "state", EvaderReport: "evader", MapUpdate: "map", FrameLink: "frames"}


def binding_error(key: str, msg: Message, game: str) -> str | None:
    """Why ``msg`` cannot have come on ``key`` of ``game`` (None: it may have; see the module)."""
    if key == keys.events(game):
        if not isinstance(msg, GameOver):
            return f"a {type(msg).__name__} on the events key"
        role = msg.sender.role
        if role is Role.WORLD:
            return None
        if msg.reason != "capture":
            return f"{msg.sender} may not end the game by {msg.reason!r}"
        if role is Role.PURSUER and msg.captured_by != msg.sender:
            return f"{msg.sender} claims a capture by {msg.captured_by}"
        if role is Role.EVADER and (msg.captured_by is None or msg.captured_by.role is not Role.PURSUER):
            return f"{msg.sender} claims a capture by {msg.captured_by}"
        return None
    topic = _TOPIC.get(type(msg))
    if topic is None:
        return f"a {type(msg).__name__} on {key}"
    if key != keys.robot_topic(game, msg.sender, topic):
        return f"a {type(msg).__name__} from {msg.sender} on {key}"
    return None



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
        self.misbound = 0  # messages whose sender or kind does not match their key (dropped)
        self.failed = 0  # callbacks that failed on a sample (contained, counted)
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
            self._take(sample)
        except Exception as e:  # a callback contains its failure: Zenoh's thread must go on
            self.failed += 1
            if self.failed == 1:
                log.warning("message callback failed (%s: %.200s); such failures are counted",
                            type(e).__name__, e)

    def _take(self, sample: zenoh.Sample) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), self.game)
        except wire.MessageError as e:
            self.invalid += 1
            log.debug("dropped message on %s: %s", sample.key_expr, e)
            return
        if msg.sender == self.me:
            return
        key = str(sample.key_expr)
        why = binding_error(key, msg, self.game)
        if why is not None:
            self.misbound += 1
            if self.misbound == 1:  # a flood must not flood the log
                log.warning("dropped %s (sender binding); such messages are counted", why)
            return
        self.received += 1
        self._enqueue(self._messages, msg)

    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            rid = keys.robot_from_key(key)
        except ValueError:  # digits int() refuses (e.g. superscripts): no robot of ours
            rid = None
        if rid is None or rid == self.me or key != keys.alive(self.game, rid):
            return  # also alive/pursuer/01 or non-ASCII digits: not the key the robot declares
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
