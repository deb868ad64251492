"""An in-memory bus for lock-step simulation: messages published during one cycle are
delivered to every other agent at the start of the next, in a fixed order (deterministic).

Messages go through the real msgpack codec, so lock-step exercises the same encode/validate
path as Zenoh.
"""

from __future__ import annotations

from agent.ports import Inbox
from agent.protocol import messages as wire
from agent.protocol.messages import Message
from agent.types import RobotId


class MemoryHub:
    """Shared by all agents of one lock-step game."""

    def __init__(self, game: str) -> None:
        self.game = game
        self._pending: list[tuple[RobotId, bytes]] = []
        self._inboxes: dict[RobotId, Inbox] = {}
        self.dropped = 0
        self.delivered: list[Message] = []

    def endpoint(self, me: RobotId) -> MemoryBus:
        self._inboxes[me] = Inbox()
        return MemoryBus(self, me)

    def remove(self, me: RobotId) -> None:
        """A robot left: the others are told it is lost (as Zenoh liveliness would)."""
        self._inboxes.pop(me, None)
        for box in self._inboxes.values():
            box.lost.append(me)

    def flush(self) -> list[Message]:
        """Deliver this cycle's messages; returns them decoded (for the referee)."""
        out: list[Message] = []
        for sender, payload in self._pending:
            try:
                msg = wire.decode(payload, self.game)
            except wire.MessageError:
                self.dropped += 1
                continue
            out.append(msg)
            for rid, box in self._inboxes.items():
                if rid != sender:
                    box.messages.append(msg)
        self._pending.clear()
        return out

    def post(self, sender: RobotId, msg: Message) -> None:
        self._pending.append((sender, wire.encode(msg, self.game)))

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

    def publish(self, msg: Message) -> None:
        self.hub.post(self.me, msg)

    def drain(self) -> Inbox:
        return self.hub.take(self.me)

    def close(self) -> None:
        self.hub.remove(self.me)
