"""Landmark storage for FastSLAM: copy-on-write rows shared by particles, slots with extents.

Particle p's landmark in slot s is row ``lm_row[p, s]`` of a :class:`LandmarkStore` (-1: the
particle has no landmark there). A row is never changed once written: an EKF update writes a
new row and repoints the particle's slot, so resampling copies only the small (P, S) index and
particles that share ancestry share the rows of every landmark they have not touched since.
A slot is one landmark as created from one observation at one step: every particle that
created a landmark from that observation gets the same slot, and descendants inherit it, so a
slot names the same wall across the particles. ``slot_box`` is the union of the extents of all
rows ever written for a slot (an axis-aligned box, m), ``slot_dev`` the largest heading
difference of those rows from the first one's (``slot_ref``); the association's query
(:func:`near_pairs`) tests these instead of every particle's landmarks.

The store is a buffer mutated in place, deliberately: appending a scan's few hundred new rows
is what keeps the cost of a scan independent of the size of the map. States stay values: a
state reads only rows and slots below its own counts, and those are never rewritten. Only the
latest writer of a store (``version``) appends in place; any other state is first compacted
into a fresh store (:func:`writable`), as is a store that ran out of room (dead rows and slots
are dropped then). The slot boxes and heading ranges of existing slots only ever grow in
place; the association uses them as a conservative pre-filter of exact gates on each row's
own extent and heading, so an older state's results do not depend on that growth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.estimation.slam_geometry import wrap

ROOM_FACTOR = 3  # a compacted store gets room for this many times its live rows and slots


@dataclass(slots=True, eq=False)
class LandmarkStore:
    """Rows (``mu`` (N, 2), ``cov`` (N, 2, 2), ``ends`` (N, 2, 2) m, ``hits`` (N,)) and slots
    (``slot_box`` (S, 4) xmin, ymin, xmax, ymax in m; ``slot_ref``, ``slot_dev`` (S,) a heading
    alpha and the largest deviation from it, rad; ``slot_born`` (S,) creation step), each
    with spare capacity; ``n_rows``/``n_slots`` are the used counts. Row 0 is a dummy (zero
    line, unit covariance) that masked gathers may read. Mutable (see the module docstring);
    make one with :func:`new_store`."""

    mu: NDArray[np.float64]
    cov: NDArray[np.float64]
    ends: NDArray[np.float64]
    hits: NDArray[np.int32]
    slot_box: NDArray[np.float64]
    slot_ref: NDArray[np.float64]
    slot_dev: NDArray[np.float64]
    slot_born: NDArray[np.int32]
    n_rows: int = 1
    n_slots: int = 0
    version: int = 0

    @property
    def cap_rows(self) -> int:
        return len(self.mu)

    @property
    def cap_slots(self) -> int:
        return len(self.slot_box)

    def add_rows(self, mu: NDArray[np.float64], cov: NDArray[np.float64],
                 ends: NDArray[np.float64], hits: NDArray[np.integer[Any]],
                 slots: NDArray[np.intp]) -> NDArray[np.intp]:
        """Append rows (capacity must have been reserved by :func:`writable`) for ``slots``,
        growing those slots' boxes to cover them; returns the new row indices."""
        n = len(mu)
        rows = np.arange(self.n_rows, self.n_rows + n)
        self.mu[rows], self.cov[rows], self.ends[rows], self.hits[rows] = mu, cov, ends, hits
        self.n_rows += n
        lo, hi = np.minimum(ends[:, 0], ends[:, 1]), np.maximum(ends[:, 0], ends[:, 1])
        np.minimum.at(self.slot_box[:, 0], slots, lo[:, 0])
        np.minimum.at(self.slot_box[:, 1], slots, lo[:, 1])
        np.maximum.at(self.slot_box[:, 2], slots, hi[:, 0])
        np.maximum.at(self.slot_box[:, 3], slots, hi[:, 1])
        fresh = np.isnan(self.slot_ref[slots])
        self.slot_ref[slots[fresh]] = mu[fresh, 1]
        np.maximum.at(self.slot_dev, slots, np.abs(wrap(mu[:, 1] - self.slot_ref[slots])))
        return rows

    def add_slots(self, n: int, born: int) -> NDArray[np.intp]:
        """``n`` new slots created at step ``born``, with empty boxes and headings (their
        first row sets them)."""
        slots = np.arange(self.n_slots, self.n_slots + n)
        self.slot_box[slots] = (np.inf, np.inf, -np.inf, -np.inf)
        self.slot_ref[slots], self.slot_dev[slots] = np.nan, 0.0
        self.slot_born[slots] = born
        self.n_slots += n
        return slots


def new_store(cap_rows: int, cap_slots: int) -> LandmarkStore:
    """An empty store with room for ``cap_rows`` rows (the dummy included) and ``cap_slots``
    slots."""
    return LandmarkStore(
        mu=np.zeros((cap_rows, 2)), cov=np.tile(np.eye(2), (cap_rows, 1, 1)),
        ends=np.zeros((cap_rows, 2, 2)), hits=np.zeros(cap_rows, np.int32),
        slot_box=np.zeros((cap_slots, 4)), slot_ref=np.zeros(cap_slots),
        slot_dev=np.zeros(cap_slots), slot_born=np.zeros(cap_slots, np.int32),
    )


def empty_store() -> LandmarkStore:
    """A store with room for a first few scans."""
    return new_store(cap_rows=4096, cap_slots=256)


def writable(
    store: LandmarkStore, version: int, lm_row: NDArray[np.int32], n_rows: int,
    need_rows: int, need_slots: int,
) -> tuple[LandmarkStore, NDArray[np.int32]]:
    """A store the caller may append ``need_rows`` rows and ``need_slots`` slots to, and its
    own copy of ``lm_row`` (P, S) in that store's numbering.

    ``store`` itself when the state (``version``, ``n_rows``) is its latest writer and it has
    room; otherwise a compacted copy holding only the rows and slots ``lm_row`` uses."""
    n_slots = lm_row.shape[1]
    if (store.version == version and store.n_rows == n_rows and store.n_slots == n_slots
            and n_rows + need_rows <= store.cap_rows
            and n_slots + need_slots <= store.cap_slots):
        return store, lm_row.copy()
    return _compacted(store, lm_row, need_rows, need_slots)


def _compacted(store: LandmarkStore, lm_row: NDArray[np.int32], need_rows: int,
               need_slots: int) -> tuple[LandmarkStore, NDArray[np.int32]]:
    """A fresh store with the live rows and slots of ``lm_row`` (order kept), renumbered."""
    live_slots = np.flatnonzero((lm_row >= 0).any(axis=0))
    lm_row = lm_row[:, live_slots]
    used = lm_row >= 0
    mark = np.zeros(store.n_rows, bool)
    mark[lm_row[used]] = True
    mark[0] = False
    live_rows = np.flatnonzero(mark)
    cap_rows = max(store.cap_rows, _room(1 + len(live_rows) + need_rows))
    cap_slots = max(store.cap_slots, _room(len(live_slots) + need_slots))
    out = new_store(cap_rows, cap_slots)
    n = len(live_rows)
    out.mu[1:n + 1], out.cov[1:n + 1] = store.mu[live_rows], store.cov[live_rows]
    out.ends[1:n + 1], out.hits[1:n + 1] = store.ends[live_rows], store.hits[live_rows]
    out.n_rows = n + 1
    k = len(live_slots)
    out.slot_box[:k], out.slot_born[:k] = store.slot_box[live_slots], store.slot_born[live_slots]
    out.slot_ref[:k], out.slot_dev[:k] = store.slot_ref[live_slots], store.slot_dev[live_slots]
    out.n_slots = k
    renumber = np.full(store.n_rows, -1, np.int32)
    renumber[live_rows] = np.arange(1, n + 1, dtype=np.int32)
    out_row = np.full(lm_row.shape, -1, np.int32)
    out_row[used] = renumber[lm_row[used]]
    return out, out_row


def _room(n: int) -> int:
    """Capacity for ``n`` entries: ``ROOM_FACTOR`` times, rounded up to a power of two."""
    return 1 << max(int(ROOM_FACTOR * n - 1).bit_length(), 4)


def near_pairs(
    store: LandmarkStore, n_slots: int, obs_lo: NDArray[np.float64],
    obs_hi: NDArray[np.float64], obs_alpha: NDArray[np.float64], alpha_tol: float,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """(slot, observation) pairs, sorted by slot then observation, that may match: the
    slot's box intersects the observation's (corners ``obs_lo``, ``obs_hi`` (Z, 2), m, grown
    by the caller's margin) and its heading range comes within ``alpha_tol`` of the
    observation's world heading ``obs_alpha`` (Z,)."""
    box = store.slot_box[:n_slots]
    hit = ((box[:, None, 0] <= obs_hi[None, :, 0]) & (box[:, None, 2] >= obs_lo[None, :, 0])
           & (box[:, None, 1] <= obs_hi[None, :, 1]) & (box[:, None, 3] >= obs_lo[None, :, 1])
           & (np.abs(wrap(obs_alpha[None, :] - store.slot_ref[:n_slots, None]))
              <= alpha_tol + store.slot_dev[:n_slots, None]))
    s, k = np.nonzero(hit)
    return s.astype(np.intp), k.astype(np.intp)
