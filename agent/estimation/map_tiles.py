"""Maps as deltas: each pursuer shares the tiles of its map that changed, teammates keep the
team map up to date from them tile by tile (issue 13, DESIGN section 4).

Publishing (:func:`delta`): every ``map_period_s`` the tiles of the own
:class:`~agent.estimation.occupancy.TiledGrid` whose array is new since they were last sent
(copy-on-write makes that an identity test) go out as one
:class:`~agent.protocol.messages.MapTiles` with the next sequence number: a tile never sent
at once (new ground for the team's planners), one sent before at most every ``map_tile_s``.
With nothing sent, a heartbeat (no tiles, the current number) every ``map_idle_s`` lets a
teammate notice a lost last delta and a late joiner find the stream.

Receiving (:func:`absorb`): a :class:`Layer` per teammate holds its quantised tiles, the
version up to which it holds every change (``seq``) and the newest version heard of
(``latest``). A tile is taken from any message not older than the one it came from, so deltas,
repairs and whole maps may arrive in any order. A message starting past ``seq`` leaves a gap
(``latest > seq``): the core then asks that teammate for what changed after ``seq``
(:class:`~agent.protocol.messages.MapRequest`, :func:`gaps`), which its bus answers from the
same kind of layer kept of its own stream (:func:`serve`). A new ``epoch_s`` (the teammate
restarted) replaces its layer.

The team map (:class:`TeamMaps`): per tile, the teammates' quantised tiles summed as int16
(only the tiles a message changed are re-summed), added to the own map's tile and clamped:
cell for cell the old whole-map merge (:func:`agent.estimation.map_merge.merge`) of the own
map and the teammates' quantised maps.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from agent.estimation.occupancy import Bounds, GridConfig, LogOddsGrid, TiledGrid, TileKey, paint
from agent.protocol.messages import MAP_LOGODDS_SCALE, MapRequest, MapTiles
from agent.types import RobotId

AHEAD_MAX = 64  # delta numbers held past a gap: far more than arrive (2 Hz) while a repair is on its way


def quantise(a: NDArray[np.float32]) -> NDArray[np.int8]:
    """Log-odds as the wire's int8 (1/16 steps)."""
    return np.clip(np.round(a * MAP_LOGODDS_SCALE), -127, 127).astype(np.int8)


def union(a: Bounds | None, b: Bounds | None) -> Bounds | None:
    if a is None or b is None:
        return a if b is None else b
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


# --- publishing -------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Share:
    """What this robot has told the team of its map: its stream's ``epoch_s`` (None before the
    first message), the last version ``seq``, the own tiles as they were at the last look
    (``sent``: the tile arrays teammates hold the value of, compared by identity; the grid's
    own dict when all are up to date), when each tile last went out (``sent_at``), when a
    message last did (``sent_s``) and when the map was last looked at (``checked_s``)."""

    epoch_s: float | None = None
    seq: int = 0
    sent: Mapping[TileKey, NDArray[np.float32]] = field(default_factory=dict)
    sent_at: Mapping[TileKey, float] = field(default_factory=dict)
    sent_s: float = -math.inf
    checked_s: float = -math.inf


def delta(share: Share, own: TiledGrid, me: RobotId, now: float, idle_s: float, tile_s: float
          ) -> tuple[Share, MapTiles | None]:
    """The next message of the own stream, or None: the changed tiles never sent before, and
    those last sent at least ``tile_s`` ago (a fresh area takes ten scans to saturate: sending
    every step of it was most of the traffic); with nothing sent for ``idle_s``, a heartbeat."""
    old, at = share.sent, share.sent_at
    changed = sorted(k for k, a in own.tiles.items() if old.get(k) is not a)
    due = [k for k in changed if now - at.get(k, -math.inf) >= tile_s - 1e-6]
    keys: list[TileKey] = []
    t = own.tile_cells
    tiles = np.zeros((0, t, t), np.int8)
    sent = old
    if due:  # a new array holds a change (integration keeps the old one when nothing changed)
        keys = due
        tiles = quantise(np.stack([own.tiles[k] for k in due]))
        tiles.flags.writeable = False
        sent = own.tiles if len(due) == len(changed) else {**old, **{k: own.tiles[k] for k in due}}
        at = {**at, **dict.fromkeys(keys, now)}
    epoch = share.epoch_s if share.epoch_s is not None else now
    if keys:
        seq = share.seq + 1
        msg = MapTiles(me, now, epoch, seq, share.seq, own.resolution_m, t, own.bounds,
                       np.array(keys, dtype=np.int32).reshape(-1, 2), tiles)
        return Share(epoch, seq, sent, at, now, now), msg
    if share.seq > 0 and now - share.sent_s >= idle_s:
        beat = MapTiles(me, now, epoch, share.seq, share.seq, own.resolution_m, t, own.bounds,
                        np.zeros((0, 2), np.int32), np.zeros((0, t, t), np.int8))
        return Share(epoch, share.seq, sent, at, now, now), beat
    return Share(share.epoch_s, share.seq, sent, at, share.sent_s, now), None


# --- receiving --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Layer:
    """One robot's map stream as heard: quantised ``tiles`` and the version each came with
    (``tile_seq``); every change up to ``seq`` held, ``ahead`` the deltas held past a gap,
    ``latest`` the newest version heard of; ``version`` counts the messages that changed a
    tile (what the planner's rebuild watches); ``asked_s`` when the gap was last asked for."""

    epoch_s: float
    resolution_m: float
    tile_cells: int
    bounds: Bounds
    tiles: Mapping[TileKey, NDArray[np.int8]] = field(default_factory=dict)
    tile_seq: Mapping[TileKey, int] = field(default_factory=dict)
    seq: int = 0
    latest: int = 0
    ahead: frozenset[int] = frozenset()
    version: int = 0
    stamp_s: float = -math.inf
    asked_s: float = -math.inf

    @property
    def gap(self) -> bool:
        """Whether a change this layer heard of is missing."""
        return self.latest > self.seq

    def grid(self) -> LogOddsGrid:
        """The layer as a dense log-odds grid over its bounds."""
        tiles = {k: v.astype(np.float32) / np.float32(MAP_LOGODDS_SCALE) for k, v in self.tiles.items()}
        b = self.bounds
        return LogOddsGrid(paint(b, self.tile_cells, tiles), self.resolution_m,
                           b[0] * self.resolution_m, b[1] * self.resolution_m)


def absorb(layer: Layer | None, msg: MapTiles) -> tuple[Layer, list[TileKey]]:
    """The layer after ``msg`` (a new layer on a new epoch) and the tiles whose value changed."""
    out, changed, _, _ = _absorb(layer, msg)
    return out, changed


_NO_TILES = np.zeros((0, 0, 0), np.int8)


def _absorb(layer: Layer | None, msg: MapTiles
            ) -> tuple[Layer, list[TileKey], NDArray[np.int8], NDArray[np.int8]]:
    """:func:`absorb`, and the changed tiles' values after and before (n, T, T)."""
    if layer is not None and msg.epoch_s < layer.epoch_s:
        return layer, [], _NO_TILES, _NO_TILES  # late news of a stream the sender has restarted since
    if layer is None or layer.epoch_s != msg.epoch_s or layer.tile_cells != msg.tile_cells:
        layer = Layer(msg.epoch_s, msg.resolution_m, msg.tile_cells, msg.bounds)
    tiles, tile_seq = dict(layer.tiles), dict(layer.tile_seq)
    changed: list[TileKey] = []
    keys = [(tx, ty) for tx, ty in msg.keys.tolist()]
    fresh = [i for i, k in enumerate(keys) if tile_seq.get(k, -1) <= msg.seq]  # else a newer value came first
    new = old = _NO_TILES
    if fresh:
        t = layer.tile_cells
        zero = np.zeros((t, t), np.int8)
        fresh_keys = [keys[i] for i in fresh]
        tile_seq.update(dict.fromkeys(fresh_keys, msg.seq))
        new = msg.tiles[fresh]
        old = np.stack([tiles.get(k, zero) for k in fresh_keys])
        if msg.base == layer.seq and msg.base == msg.seq - 1:  # the next delta: its tiles changed
            picked = list(range(len(fresh)))
        else:  # a repair, a whole map or a repeat: keep only what is news
            absent = np.fromiter((k not in tiles for k in fresh_keys), bool, len(fresh_keys))
            picked = np.flatnonzero((new != old).reshape(len(fresh), -1).any(axis=1) | absent).tolist()
        for n in picked:
            q = new[n].copy()  # its own buffer: a view would keep the message alive
            q.flags.writeable = False
            tiles[fresh_keys[n]] = q
        changed = [fresh_keys[n] for n in picked]
        if len(picked) < len(fresh):
            new, old = new[picked], old[picked]
    seq, ahead = layer.seq, layer.ahead
    if msg.base <= seq:
        seq = max(seq, msg.seq)
        while seq + 1 in ahead:
            seq += 1
        ahead = frozenset(s for s in ahead if s > seq)
    elif msg.base == msg.seq - 1:  # a delta past a gap: held, so the repair may end before it
        ahead = frozenset(sorted(ahead | {msg.seq})[-AHEAD_MAX:])
    bounds = union(layer.bounds, msg.bounds)
    assert bounds is not None
    return Layer(
        layer.epoch_s, layer.resolution_m, layer.tile_cells, bounds, tiles, tile_seq, seq,
        max(layer.latest, msg.seq, seq), ahead, layer.version + (1 if changed else 0),
        msg.stamp_s, layer.asked_s,
    ), changed, new, old


def serve(layer: Layer | None, req: MapRequest, me: RobotId, now: float) -> MapTiles | None:
    """The answer to ``req`` from the own stream's layer: the tiles changed after
    ``req.since`` (everything for another epoch or since 0); None before the first message."""
    if layer is None:
        return None
    since = req.since if req.epoch_s == layer.epoch_s and req.since <= layer.seq else 0
    keys = sorted(k for k, s in layer.tile_seq.items() if s > since)
    t = layer.tile_cells
    tiles = np.stack([layer.tiles[k] for k in keys]) if keys else np.zeros((0, t, t), np.int8)
    return MapTiles(me, now, layer.epoch_s, layer.seq, since, layer.resolution_m, t, layer.bounds,
                    np.array(keys, dtype=np.int32).reshape(-1, 2), tiles)


# --- the team map -----------------------------------------------------------------------


class _Memo:
    """The last dense team map and the tiles it was made of. Deliberately mutable: a cache
    shared by the successive (frozen) :class:`TeamMaps` of one agent, so a new team map
    re-sums only the tiles whose array changed since; what :meth:`TeamMaps.grid` returns is
    a function of its arguments alone, whatever the memo holds."""

    __slots__ = ("value",)

    def __init__(self) -> None:
        self.value: tuple[Bounds, Mapping[TileKey, NDArray[np.float32]],
                          Mapping[TileKey, NDArray[np.int16]], NDArray[np.float32]] | None = None


@dataclass(frozen=True, slots=True)
class TeamMaps:
    """The teammates' map layers and, per tile, the sum of their quantised tiles (int16:
    exact), kept up to date message by message; ``bounds`` the union of their extents;
    ``wanted`` when the whole map of a teammate heard of but without a layer was (or counts as)
    asked for."""

    layers: Mapping[RobotId, Layer] = field(default_factory=dict)
    wanted: Mapping[RobotId, float] = field(default_factory=dict)
    qsum: Mapping[TileKey, NDArray[np.int16]] = field(default_factory=dict)
    bounds: Bounds | None = None
    memo: _Memo = field(default_factory=_Memo, compare=False, repr=False)

    def apply(self, msg: MapTiles) -> TeamMaps:
        """The team after one teammate's message: its layer, and the sums of the tiles it changed."""
        old = self.layers.get(msg.sender)
        layer, changed, now_q, was_q = _absorb(old, msg)
        restarted = old is not None and old.epoch_s != layer.epoch_s
        if restarted:
            assert old is not None
            changed = sorted(set(changed) | set(old.tiles))  # the old stream's tiles leave the sum
        layers = {**self.layers, msg.sender: layer}
        qsum = dict(self.qsum) if changed else self.qsum
        t = layer.tile_cells
        if changed and not restarted:  # the usual case, in one go
            assert isinstance(qsum, dict)
            z16 = np.zeros((t, t), np.int16)
            sums = np.stack([qsum.get(k, z16) for k in changed]) + now_q.astype(np.int16) - was_q
            for n, k in enumerate(changed):
                s = sums[n].copy()
                s.flags.writeable = False
                qsum[k] = s
        elif changed:
            assert isinstance(qsum, dict)
            ordered = [lay for _, lay in sorted(layers.items())]
            for k in changed:
                parts = [lay.tiles[k] for lay in ordered if k in lay.tiles]
                if parts:
                    s = np.sum(np.stack(parts).astype(np.int16), axis=0, dtype=np.int16)
                    s.flags.writeable = False
                    qsum[k] = s
                else:
                    qsum.pop(k, None)
        if restarted:
            bounds: Bounds | None = None
            for lay in layers.values():
                bounds = union(bounds, lay.bounds)
        else:  # extents only grow within a stream
            bounds = union(self.bounds, layer.bounds)
        wanted = self.wanted if msg.sender not in self.wanted else {
            r: w for r, w in self.wanted.items() if r != msg.sender}
        return TeamMaps(layers, wanted, qsum, bounds, self.memo)

    def asked(self, robot: RobotId, now: float) -> TeamMaps:
        """The same team, with what is missing of ``robot``'s map asked for at ``now``."""
        if robot not in self.layers:
            return replace(self, wanted={**self.wanted, robot: now})
        return replace(self, layers={**self.layers, robot: replace(self.layers[robot], asked_s=now)})

    def grid(self, own: TiledGrid, config: GridConfig) -> LogOddsGrid:
        """The team map: the own map plus the teammates' quantised maps, clamped to the
        mapper's limits, over the union of every extent (only the tiles changed since the last
        call are summed again)."""
        bounds = union(own.bounds, self.bounds)
        assert bounds is not None
        t, res = own.tile_cells, own.resolution_m
        c0, r0, c1, r1 = bounds
        memo = self.memo.value
        if memo is not None and union(memo[0], bounds) == bounds:  # the last map lies inside
            (m0, n0, m1, n1), m_own, m_sum, dense = memo
            redo = {k for k, a in own.tiles.items() if m_own.get(k) is not a}
            redo |= {k for k, a in self.qsum.items() if m_sum.get(k) is not a}
            redo |= {k for k in m_own if k not in own.tiles} | {k for k in m_sum if k not in self.qsum}
            if memo[0] == bounds:
                out = dense.copy() if redo else dense
            else:  # grown: the last map copied in, the tiles it cut at its edge drawn again
                out = np.zeros((r1 - r0, c1 - c0), dtype=np.float32)
                out[n0 - r0 : n1 - r0, m0 - c0 : m1 - c0] = dense
                redo |= {(x, y) for x, y in {*own.tiles, *self.qsum}
                         if x * t < m0 or (x + 1) * t > m1 or y * t < n0 or (y + 1) * t > n1}
        else:
            redo = set(own.tiles) | set(self.qsum)
            out = np.zeros((r1 - r0, c1 - c0), dtype=np.float32)
        if redo:
            keys = sorted(redo)
            z32, z16 = np.zeros((t, t), np.float32), np.zeros((t, t), np.int16)
            mine = np.stack([own.tiles.get(k, z32) for k in keys])
            theirs = np.stack([self.qsum.get(k, z16) for k in keys]).astype(np.float32)
            tiles = mine + theirs / np.float32(MAP_LOGODDS_SCALE)
            np.clip(tiles, config.l_min, config.l_max, out=tiles)
            for (tx, ty), tile in zip(keys, tiles, strict=True):
                x0, y0 = tx * t, ty * t
                a0, b0, a1, b1 = max(x0, c0), max(y0, r0), min(x0 + t, c1), min(y0 + t, r1)
                if a1 > a0 and b1 > b0:
                    out[b0 - r0 : b1 - r0, a0 - c0 : a1 - c0] = tile[b0 - y0 : b1 - y0, a0 - x0 : a1 - x0]
        out.flags.writeable = False
        self.memo.value = (bounds, own.tiles, self.qsum, out)
        return LogOddsGrid(out, res, c0 * res, r0 * res)


def gaps(team: TeamMaps, me: RobotId, now: float, repair_s: float, known: Iterable[RobotId] = (),
         join_s: float = 0.0) -> tuple[TeamMaps, list[MapRequest]]:
    """Requests for what is missing of teammates' maps, and the team with them marked as
    asked: the changes after a gap in a layer; the whole map of a teammate in ``known`` (heard
    of) but without a layer ``join_s`` after it was first heard of (a robot that joins late or
    restarts; at a game's start the first deltas come sooner); each asked again while missing
    every ``repair_s``."""
    out: list[MapRequest] = []
    for r, lay in sorted(team.layers.items()):
        if lay.gap and now - lay.asked_s >= repair_s:
            out.append(MapRequest(me, now, r, lay.seq, lay.epoch_s))
            team = team.asked(r, now)
    for r in sorted(set(known) - set(team.layers) - {me}):
        if r not in team.wanted:
            team = team.asked(r, now - repair_s + join_s)  # as if asked: the first ask after join_s
        if now - team.wanted[r] >= repair_s - 1e-9:
            out.append(MapRequest(me, now, r))
            team = team.asked(r, now)
    return team, out
