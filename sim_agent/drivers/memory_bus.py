"""An in-memory bus for lock-step simulation: messages published during one cycle are
delivered to every other agent at the start of the next, in a fixed order (deterministic).

Messages go through the real msgpack codec, so lock-step exercises the same encode/validate
path as Zenoh. Map requests behave as Zenoh's queries to the map queryables: each endpoint
keeps a layer of the map stream it published (:func:`agent.estimation.map_tiles.absorb`), and
at the end of the cycle a request is answered from the target's layer (every pursuer's for a
request to all) to the requester alone. Bytes published are counted per endpoint and topic
(``MemoryBus.sent_bytes``; answers count for the robot answering).
The referee folds the pursuers' tile deltas itself (:class:`sim_agent.world.coverage.CoverageScorer`).
"""

from __future__ import annotations

from collections import Counter

from agent.estimation import map_tiles
from agent.estimation.map_tiles import Layer
from agent.ports import Inbox
from agent.protocol import messages as wire
from agent.protocol.messages import EvaderReport, MapRequest, MapTiles, Message, RobotState
from agent.types import RobotId, Role


def topic(msg: Message) -> str:
    """The traffic counter a message counts under (the Zenoh bus's topics)."""
    if isinstance(msg, RobotState):
        return "state"
    if isinstance(msg, EvaderReport):
        return "evader"
    if isinstance(msg, MapTiles):
        return "map"
    if isinstance(msg, MapRequest):
        return "map_request"
    return "events"


class MemoryHub:
    """Shared by all agents of one lock-step game."""

    def __init__(self, game: str) -> None:
        self.game = game
        self._pending: list[tuple[RobotId, bytes]] = []
        self._inboxes: dict[RobotId, Inbox] = {}
        self._streams: dict[RobotId, Layer] = {}  # each endpoint's own map stream, as published
        self.dropped = 0
        self.delivered: list[Message] = []
        self.sent_bytes: dict[RobotId, Counter[str]] = {}

    def endpoint(self, me: RobotId) -> MemoryBus:
        self._inboxes[me] = Inbox()
        self._streams.pop(me, None)  # a restarted robot starts a new stream
        self.sent_bytes.setdefault(me, Counter())
        return MemoryBus(self, me)

    def remove(self, me: RobotId) -> None:
        """A robot left: the others are told it is lost (as Zenoh liveliness would)."""
        self._inboxes.pop(me, None)
        self._streams.pop(me, None)
        for box in self._inboxes.values():
            box.lost.append(me)

    def flush(self) -> list[Message]:
        """Deliver this cycle's messages and answer its map requests; returns what was
        published, decoded (for the referee)."""
        out: list[Message] = []
        for sender, payload in self._pending:
            try:
                msg = wire.decode(payload, self.game)
            except wire.MessageError:
                self.dropped += 1
                continue
            if isinstance(msg, MapRequest):
                self._answer(sender, msg)
                continue
            out.append(msg)
            for rid, box in self._inboxes.items():
                if rid != sender:
                    box.messages.append(msg)
        self._pending.clear()
        return out

    def _answer(self, sender: RobotId, req: MapRequest) -> None:
        box = self._inboxes.get(sender)
        if box is None:
            return
        targets = [req.target] if req.target is not None else sorted(
            r for r in self._streams if r.role is Role.PURSUER)
        for target in targets:
            layer = self._streams.get(target)
            if target == sender or layer is None:
                continue
            reply = map_tiles.serve(layer, req, target, layer.stamp_s)
            if reply is None:
                continue
            payload = wire.encode(reply, self.game)
            self.sent_bytes[target]["map_full"] += len(payload)
            box.messages.append(wire.decode(payload, self.game))

    def post(self, sender: RobotId, msg: Message) -> None:
        payload = wire.encode(msg, self.game)
        self.sent_bytes.setdefault(sender, Counter())[topic(msg)] += len(payload)
        if isinstance(msg, MapTiles):
            self._streams[sender], _ = map_tiles.absorb(self._streams.get(sender), msg)
        self._pending.append((sender, payload))

    def take(self, me: RobotId) -> Inbox:
        box = self._inboxes.get(me)
        if box is None:
            return Inbox()
        self._inboxes[me] = Inbox()
        return box


class MemoryBus:
    """One agent's endpoint on a :class:`MemoryHub`."""

    def __init__(self, hub: MemoryHub, me: RobotId) -> None:
        self.hub, self.me = hub, me

    @property
    def sent_bytes(self) -> Counter[str]:
        """Bytes this robot published so far, per topic (``state``, ``evader``, ``events``,
        ``map`` deltas, ``map_full`` answers to requests, ``map_request``)."""
        return self.hub.sent_bytes[self.me]

    def publish(self, msg: Message) -> None:
        self.hub.post(self.me, msg)

    def drain(self) -> Inbox:
        return self.hub.take(self.me)

    def close(self) -> None:
        self.hub.remove(self.me)
