"""Exact JPDA association marginals (Bar-Shalom's joint events), by a dynamic programme.

A joint event gives each track at most one measurement and each measurement at most one
track; its weight is the product of ``p_detect * likelihood / clutter_density`` over the
assigned pairs and ``1 - p_detect * p_gate`` over the tracks left without a measurement
(``../shared/reference/algorithms.md`` section 4.1; Stone Soup's ``PDAHypothesiser`` weights
the same way). ``beta[i, j + 1]`` sums the normalised weights of the events giving
measurement ``j`` to track ``i``, ``beta[i, 0]`` those leaving track ``i`` without one.

How (ours, in the spirit of Maskell's efficient hypothesis management):

* The bipartite gate graph is split into connected clusters; clusters are independent.
* In a cluster, the items of one side ("A", processed one at a time) pick a partner on the
  other side ("B") or none. The state is the set of *used* B items among those still
  adjacent to a later A item: a B item enters the state at its first A neighbour and is
  summed out (with its own "left over" weight) after its last one. Forward and backward
  passes over the A items give every pair's marginal exactly. When one side of the cluster
  is small (``SMALL_SIDE``) it is the state, whole, and with a positive miss weight and a
  tiny side (``DENSE_SIDE``) each step is one dense matrix; so 8 fully gated tracks cost
  2**8 states per step whatever the number of measurements. Larger clusters take the side
  and the (greedy) order whose states are cheapest, so chains of tracks stay small.
* Weights are scaled per track in the log domain (each track's best option is 1) and the
  forward and backward vectors are rescaled every step, so likelihoods of 1e-200 or 1e200
  neither underflow nor overflow.

``p_detect * p_gate == 1`` makes the miss weight 0, so a track must take a measurement and
some data admit no joint event. We then return the limit as ``1 - p_detect * p_gate -> 0+``:
the events with the fewest tracks left over, weighted as usual. A track with no gated
measurement therefore gets ``beta[i, 0] == 1`` (as it does for any ``p_detect``), and two
tracks sharing a single measurement split it by their weights; the result is never NaN and
is continuous in ``p_detect``. Internally each value carries the power of that vanishing
miss weight (``k``) next to its coefficient (``w``); with a positive miss weight ``k`` is 0.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

MAX_STATE_BITS = 16
"""Largest state (B items open at once) a cluster may need: its gather tables hold
2**16 x 16 entries (8 MB); only 17 mutually gated tracks sharing 17 measurements exceed it."""

SMALL_SIDE = 10
"""A cluster side this small carries the whole state (2**10 states at most), in any order."""

DENSE_SIDE = 6
"""A side this small with a positive miss weight runs as (64, 64) matrices per step."""

_INF = math.inf


@dataclass(frozen=True, slots=True)
class _Step:
    """One A item's step: B items open before it, opened by it, and summed out after it."""

    item: int
    n_open: int  # B items open before the step (low bits of the step's state)
    members: tuple[int, ...]  # B items of the step's state, bit p = members[p]
    closing: tuple[int, ...]  # bits summed out after the step


def _validated(likelihood: object, p_detect: float, clutter_density: float, p_gate: float) -> FloatArray:
    """The likelihood array as float64, after checking every input (ValueError on a bad one)."""
    for name, value in (("p_detect", p_detect), ("p_gate", p_gate)):
        if not isinstance(value, (int, float, np.floating, np.integer)) or not (0.0 < float(value) <= 1.0):
            raise ValueError(f"{name} must be a probability in (0, 1], got {value!r}")
    if not isinstance(clutter_density, (int, float, np.floating, np.integer)) or not (
        0.0 < float(clutter_density) < _INF
    ):
        raise ValueError(
            f"clutter_density must be a positive finite density (per unit measurement volume), "
            f"got {clutter_density!r}"
        )
    try:
        lik = np.asarray(likelihood, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"likelihood must be a numeric (n_tracks, n_measurements) array: {exc}") from exc
    if lik.ndim != 2:
        raise ValueError(f"likelihood must be 2-D (n_tracks, n_measurements), got shape {lik.shape}")
    if not np.all(np.isfinite(lik)):
        raise ValueError("likelihood must be finite (no NaN or inf)")
    if np.any(lik < 0.0):
        raise ValueError("likelihood must be non-negative (0 outside the gate)")
    return lik


def jpda_marginals(
    likelihood: FloatArray, p_detect: float, clutter_density: float, p_gate: float = 1.0
) -> FloatArray:
    """Exact JPDA marginals: ``beta`` of shape (n_tracks, n_measurements + 1), rows summing to 1.

    ``likelihood[i, j]``: the pdf of measurement ``j`` under track ``i``'s predicted
    measurement (per unit measurement volume, as ``clutter_density``), 0 outside the gate.
    ``beta[i, 0]``: track ``i`` had no measurement; ``beta[i, j + 1]``: measurement ``j`` is
    track ``i``'s. ``p_gate`` is the gate's probability of holding a detected target's
    measurement. Raises ValueError on negative, NaN or infinite likelihoods, an array that
    is not 2-D, probabilities outside (0, 1], a non-positive or infinite density, or a
    cluster needing more than ``MAX_STATE_BITS`` open measurements or tracks at once.
    """
    lik = _validated(likelihood, p_detect, clutter_density, p_gate)
    n_tracks, n_meas = lik.shape
    beta = np.zeros((n_tracks, n_meas + 1))
    beta[:, 0] = 1.0
    if n_tracks == 0 or n_meas == 0:
        return beta
    miss = 1.0 - float(p_detect) * float(p_gate)
    log_scale = math.log(float(p_detect)) - math.log(float(clutter_density))
    inside = lik > 0.0
    log_w = np.full(lik.shape, -_INF)  # -inf outside the gate
    log_w[inside] = np.log(lik[inside]) + log_scale
    log_miss = math.log(miss) if miss > 0.0 else -_INF
    row_max = np.maximum(log_w.max(axis=1), log_miss)
    gated = np.isfinite(row_max)
    weight = np.zeros_like(lik)
    weight[gated] = np.exp(log_w[gated] - row_max[gated, None])  # each track's best option is 1
    if miss > 0.0:  # the miss option, scaled with its track; k = 0
        miss_k = np.zeros(n_tracks)
        miss_w = np.exp(log_miss - np.where(gated, row_max, 0.0))
    else:  # the vanishing miss weight: first power of epsilon, scaled with its track below
        miss_k = np.ones(n_tracks)
        miss_w = np.ones(n_tracks)
    adjacent = weight > 0.0  # a weight under 1e-308 of its track's best counts as gated out
    label = _track_clusters(adjacent)
    meas_label = np.where(adjacent.any(axis=0), label[adjacent.argmax(axis=0)], -1)
    for cluster in sorted(set(meas_label[meas_label >= 0].tolist())):
        tracks = np.flatnonzero(label == cluster)
        meas = np.flatnonzero(meas_label == cluster)
        left_k, left_w = miss_k[tracks], miss_w[tracks]
        if miss == 0.0:  # eps / track scale; the cluster's common factor of eps is free
            top = row_max[tracks]
            left_w = np.exp(np.minimum(top.max() - top, 700.0))
        elif np.any(left_w == 0.0):  # a miss under 1e-308 of the track's best: vanishing too
            left_k = (left_w == 0.0).astype(np.float64)
            left_w = np.where(left_w == 0.0, 1.0, left_w)
        pair, left_tracks = _cluster_beta(
            weight[tracks][:, meas], left_k, left_w, miss == 0.0 or bool(left_k.any())
        )
        beta[tracks, 0] = left_tracks
        beta[tracks[:, None], meas + 1] = pair
    total = beta.sum(axis=1, keepdims=True)
    lost = total[:, 0] <= 0.0  # unreachable but for underflow past the scaling: coast
    beta[lost] = 0.0
    beta[lost, 0] = total[lost] = 1.0
    return beta / total  # rounding only: each row sums to 1 already


def _cluster_beta(
    w: FloatArray, left_k: FloatArray, left_w: FloatArray, limit: bool
) -> tuple[FloatArray, FloatArray]:
    """One cluster's pair marginals (tracks, measurements) and miss marginals (tracks).

    The state runs over one side (B): all of it when it is small (the order is then moot),
    with dense transition matrices when it is tiny; otherwise the scheduled side and order
    whose largest state is cheapest."""
    n_t, n_m = w.shape
    ones = (np.zeros(n_m), np.ones(n_m))
    if not limit and min(n_t, n_m) <= DENSE_SIDE:
        if n_m <= DENSE_SIDE and (n_t > DENSE_SIDE or _dense_cost(n_t, n_m) <= _dense_cost(n_m, n_t)):
            pair, left, _ = _dense(w, left_w, ones[1])  # A: tracks, B: measurements
            return pair, left
        pair, _, left = _dense(w.T, ones[1], left_w)
        return pair.T, left
    if min(n_t, n_m) <= SMALL_SIDE:
        if n_m <= SMALL_SIDE and (n_t > SMALL_SIDE or _full_cost(n_t, n_m) <= _full_cost(n_m, n_t)):
            steps = _full_schedule(n_t, n_m)
            pair, left, _ = _cluster(steps, w, (left_k, left_w), ones, limit)
            return pair, left
        steps = _full_schedule(n_m, n_t)
        pair, _, left = _cluster(steps, w.T, ones, (left_k, left_w), limit)
        return pair.T, left
    by_tracks, by_meas = _schedule(w > 0.0), _schedule((w > 0.0).T)
    if min(_bits(by_tracks), _bits(by_meas)) > MAX_STATE_BITS:
        raise ValueError(
            f"JPDA cluster too entangled for exact marginals: {n_t} tracks and {n_m} "
            f"measurements need more than {MAX_STATE_BITS} open at once; tighten the gates"
        )
    if _bits(by_meas) > MAX_STATE_BITS or (
        _bits(by_tracks) <= MAX_STATE_BITS and _cost(by_tracks) <= _cost(by_meas)
    ):
        pair, left, _ = _cluster(by_tracks, w, (left_k, left_w), ones, limit)
        return pair, left
    pair, _, left = _cluster(by_meas, w.T, ones, (left_k, left_w), limit)
    return pair.T, left


def _dense_cost(n_a: int, n_b: int) -> float:
    """Relative CPU of a dense pass: per-step overhead plus the (2**n_b)**2 step matrices."""
    return n_a * (1.0 + 4.0**n_b * n_b / 50_000.0)


def _full_cost(n_a: int, n_b: int) -> float:
    """Relative CPU of a full-state pass: per-step overhead plus the state's gathers."""
    return n_a * (1.0 + 2.0**n_b * (1 + n_b) / 4096.0)


def _dense(
    weight: FloatArray, a_left: FloatArray, b_left: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``_cluster`` for a tiny B side and positive left-over weights: every A item's step as
    one (2**n_b, 2**n_b) matrix, the marginals of all steps in one contraction."""
    n_a, n_b = weight.shape
    size = 1 << n_b
    clear, move = _moves(n_b)
    y = np.arange(size)
    step = (weight @ move.reshape(n_b, -1)).reshape(n_a, size, size)
    step[:, y, y] += a_left[:, None]
    b_end = np.where(clear, b_left, 1.0).prod(axis=1)  # unused B items' left-over weight
    fwd = np.empty((n_a + 1, size))
    f = np.zeros(size)
    f[0] = 1.0
    for t in range(n_a):  # each row scaled to max 1: marginals are per-step ratios
        fwd[t] = f
        f = f @ step[t]
        f /= f.max()
    fwd[n_a] = f
    bwd = np.empty((n_a + 1, size))
    g = b_end
    for t in range(n_a, 0, -1):
        bwd[t] = g
        g = step[t - 1] @ g
        g /= g.max()
    pair = weight * (np.matmul(fwd[:-1], move) * bwd[1:]).sum(axis=2).T
    a_marg = a_left * (fwd[:-1] * bwd[1:]).sum(axis=1)
    z = a_marg + pair.sum(axis=1)
    z[~(z > 0.0)] = _INF  # 0 only by underflow past the scaling: the row comes back empty
    end = fwd[n_a] * b_end
    return pair / z[:, None], a_marg / z, (end @ clear) / end.sum()


def _schedule(adjacent: NDArray[np.bool_]) -> list[_Step]:
    """The steps over the rows (A items), ordered greedily to keep the open B set small."""
    n_a = adjacent.shape[0]
    neighbours = [frozenset(np.flatnonzero(adjacent[a]).tolist()) for a in range(n_a)]
    remaining = adjacent.sum(axis=0).tolist()
    members: list[int] = []
    todo = set(range(n_a))
    steps: list[_Step] = []
    while todo:
        open_set = set(members)
        _, _, a = min(
            (len(open_set | neighbours[c]), -sum(remaining[b] == 1 for b in neighbours[c]), c) for c in todo
        )
        todo.remove(a)
        n_open = len(members)
        members = members + sorted(neighbours[a] - open_set)
        for b in neighbours[a]:
            remaining[b] -= 1
        closing = tuple(p for p, b in enumerate(members) if remaining[b] == 0)
        steps.append(_Step(a, n_open, tuple(members), closing))
        members = [b for b in members if remaining[b] > 0]
    return steps


@functools.cache
def _moves(n_b: int) -> tuple[NDArray[np.bool_], FloatArray]:
    """Constant tables of ``_dense`` (read-only): ``clear[x, b]``, B item b unused in state x;
    ``move[b, x, x | bit b] = 1``, B item b taken from state x."""
    size = 1 << n_b
    y = np.arange(size)
    bits = np.left_shift(1, np.arange(n_b))
    clear = (y[:, None] & bits) == 0
    b_idx, x_idx = np.nonzero(clear.T)
    move = np.zeros((n_b, size, size))
    move[b_idx, x_idx, x_idx | bits[b_idx]] = 1.0
    clear.setflags(write=False)
    move.setflags(write=False)
    return clear, move


def _full_schedule(n_a: int, n_b: int) -> list[_Step]:
    """Steps over the A items in order with every B item in the state throughout."""
    members = tuple(range(n_b))
    return [_Step(a, 0 if a == 0 else n_b, members, members if a == n_a - 1 else ()) for a in range(n_a)]


def _track_clusters(adjacent: NDArray[np.bool_]) -> NDArray[np.intp]:
    """Per track, the lowest track index it is connected to through shared gated measurements."""
    reach = (adjacent.astype(np.float64) @ adjacent.T.astype(np.float64)) > 0.0
    np.fill_diagonal(reach, True)
    while True:  # transitive closure by squaring: log2(n_tracks) rounds
        grown = (reach.astype(np.float64) @ reach.astype(np.float64)) > 0.0
        if np.array_equal(grown, reach):
            return np.asarray(reach.argmax(axis=1), dtype=np.intp)
        reach = grown


def _bits(steps: list[_Step]) -> int:
    """The largest state of a schedule, in B items."""
    return max(len(s.members) for s in steps)


def _cost(steps: list[_Step]) -> float:
    """Work of a schedule: states times options, summed over the steps."""
    return sum(2.0 ** len(s.members) * (1 + len(s.members)) for s in steps)


def _cluster(
    steps: list[_Step],
    weight: FloatArray,
    a_left: tuple[FloatArray, FloatArray],
    b_left: tuple[FloatArray, FloatArray],
    limit: bool,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Marginals of one cluster: pairs (n_a, n_b), A items left over (n_a), B left over (n_b).

    ``weight[a, b]``: the pair's weight (0: not gated); ``a_left``/``b_left``: the (k, w)
    weight ``w * eps**k`` of an item left without a partner. With ``limit`` every value
    carries its power of eps (sums keep the lowest); without, ``k`` is None throughout.
    """
    n_a, n_b = weight.shape
    pair = np.zeros((n_a, n_b))
    a_marg = np.zeros(n_a)
    b_marg = np.zeros(n_b)
    cache: dict[tuple[tuple[int, ...], tuple[int, ...]], _Tables] = {}
    tables = [_tables(s, b_left, cache) for s in steps]
    saved: list[tuple[KArray, FloatArray, KArray, FloatArray]] = []
    k: KArray = np.zeros(1) if limit else None
    w = np.ones(1)
    for s, tb in zip(steps, tables, strict=True):  # forward: value of the earlier A items' choices
        fk, fw = k, w
        if s.n_open < len(s.members):  # the B items opened here start unused (the high bits)
            fw = np.zeros(tb.proj.size)
            fw[: w.size] = w
            if k is not None:
                fk = np.full(tb.proj.size, _INF)
                fk[: k.size] = k
        wp = weight[s.item, list(s.members)]
        take = tb.has * wp  # (states, members): weight of taking B item p, bit p now set
        uk, uw = a_left[0][s.item], a_left[1][s.item]
        gk, gw = _row_sum(  # this A item left over, or taking p (clear before)
            _kplus(fk, uk),
            fw * uw,
            _kplus(_kat(fk, tb.src), np.where(take > 0.0, 0.0, _INF)),
            fw[tb.src] * take,
        )
        saved.append((fk, fw, gk, gw))
        if s.closing:
            gk, gw = _grouped(tb.proj, tb.n_after, _kplus(gk, tb.left_k), gw * tb.left_w)
        k, w = _rescaled(gk, gw)
    k = np.zeros(1) if limit else None
    w = np.ones(1)
    for s, tb, (fk, fw, gk, gw) in zip(reversed(steps), reversed(tables), reversed(saved), strict=True):
        ck, cw = k, w  # backward value on this step's grown state
        if s.closing:
            ck, cw = _kplus(_kat(k, tb.proj), tb.left_k), w[tb.proj] * tb.left_w
        wp = weight[s.item, list(s.members)]
        take = wp - tb.has * wp  # weight of taking p from a state without it
        uk, uw = a_left[0][s.item], a_left[1][s.item]
        tk = _kplus(_kat(ck, tb.src), np.where(take > 0.0, 0.0, _INF))
        tw = cw[tb.src] * take
        bk, bw = _row_sum(_kplus(ck, uk), cw * uw, tk, tw)
        zk, zw = _total(_kplus(fk, bk), fw * bw)  # the normaliser, in this step's scaling
        if zw > 0.0:  # 0 only by underflow beyond the scaling: the rows keep their prior
            pk, pw = _col_totals(_kplus(_kcol(fk), tk), fw[:, None] * tw)
            pair[s.item, list(s.members)] = _ratio(pk, pw, zk, zw)
            lk, lw = _total(_kplus(_kplus(fk, ck), uk), fw * cw * uw)
            a_marg[s.item] = lw / zw if lk == zk else 0.0
            if s.closing:
                ek = _kplus(_kcol(_kplus(gk, ck)), np.where(tb.cleared, 0.0, _INF))
                ek, ew = _col_totals(ek, np.where(tb.cleared, (gw * cw)[:, None], 0.0))
                b_marg[[s.members[p] for p in s.closing]] = _ratio(ek, ew, zk, zw)
        n_open = 1 << s.n_open  # back to the state entering the step (new items unused)
        k, w = _rescaled(_kat(bk, slice(0, n_open)), bw[:n_open])
    return pair, a_marg, b_marg


@dataclass(frozen=True, slots=True)
class _Tables:
    """Index tables of a step's state vector (2**len(members) entries, bit p = members[p])."""

    src: NDArray[np.intp]  # (states, members): the state with bit p flipped
    has: FloatArray  # (states, members): 1.0 where bit p is set
    proj: NDArray[np.intp]  # (states,): the state once the closing bits are summed out
    n_after: int  # states after the step
    cleared: NDArray[np.bool_]  # (states, closing): the closing item is unused
    left_k: FloatArray  # (states,): eps power of the closing items left unused
    left_w: FloatArray  # (states,): their left-over weight


def _tables(
    s: _Step,
    b_left: tuple[FloatArray, FloatArray],
    cache: dict[tuple[tuple[int, ...], tuple[int, ...]], _Tables],
) -> _Tables:
    """The gather tables of a step, shared by both passes and by steps with the same state."""
    key = (s.members, s.closing)
    if key in cache:
        return cache[key]
    n = len(s.members)
    y = np.arange(1 << n, dtype=np.intp)
    bits = np.left_shift(1, np.arange(n, dtype=np.intp))
    keep = [p for p in range(n) if p not in s.closing]
    proj = np.zeros_like(y)
    for r, p in enumerate(keep):
        proj |= ((y >> p) & 1) << r
    cleared = ((y[:, None] >> np.array(s.closing, dtype=np.intp)) & 1) == 0
    closed = [s.members[p] for p in s.closing]
    cache[key] = _Tables(
        src=y[:, None] ^ bits,
        has=((y[:, None] & bits) != 0).astype(np.float64),
        proj=proj,
        n_after=1 << len(keep),
        cleared=cleared,
        left_k=np.where(cleared, b_left[0][closed], 0.0).sum(axis=1),
        left_w=np.where(cleared, b_left[1][closed], 1.0).prod(axis=1),
    )
    return cache[key]


KArray = FloatArray | None
"""Powers of the vanishing miss weight next to a value array, or None when it is positive."""


def _kplus(k: KArray, x: KArray | float) -> KArray:
    return None if k is None or x is None else k + x


def _kat(k: KArray, index: NDArray[np.intp] | slice) -> KArray:
    return None if k is None else k[index]


def _kcol(k: KArray) -> KArray:
    return None if k is None else k[:, None]


def _row_sum(k0: KArray, w0: FloatArray, k: KArray, w: FloatArray) -> tuple[KArray, FloatArray]:
    """Sum of a (states,) term and the rows of a (states, partners) term."""
    if k0 is None or k is None:
        return None, w0 + w.sum(axis=1)
    k_min = np.minimum(k0, k.min(axis=1))
    w_sum = np.where(k0 == k_min, w0, 0.0) + np.where(k == k_min[:, None], w, 0.0).sum(axis=1)
    return k_min, w_sum


def _col_totals(k: KArray, w: FloatArray) -> tuple[KArray, FloatArray]:
    """Sums over the rows of (states, n) terms: n totals."""
    if k is None:
        return None, w.sum(axis=0)
    k = np.where(w > 0.0, k, _INF)
    k_min = k.min(axis=0)
    return k_min, np.where(k == k_min, w, 0.0).sum(axis=0)


def _total(k: KArray, w: FloatArray) -> tuple[float | None, float]:
    """Sum of all entries, keeping the lowest power of eps."""
    if k is None:
        return None, float(w.sum())
    live = w > 0.0
    if not np.any(live):
        return _INF, 0.0
    k_min = float(k[live].min())
    return k_min, float(w[live & (k == k_min)].sum())


def _ratio(k: KArray, w: FloatArray, k_z: float | None, w_z: float) -> FloatArray:
    """Probabilities: totals over the normaliser (a higher power of eps vanishes)."""
    if k is None:
        return w / w_z
    return np.where(k == k_z, w / w_z, 0.0)


def _grouped(proj: NDArray[np.intp], n: int, k: KArray, w: FloatArray) -> tuple[KArray, FloatArray]:
    """Sums of the entries mapped to each of n states (the closing items summed out)."""
    if k is None:
        return None, np.asarray(np.bincount(proj, weights=w, minlength=n), dtype=np.float64)
    k = np.where(w > 0.0, k, _INF)
    k_min = np.full(n, _INF)
    np.minimum.at(k_min, proj, k)
    sums = np.bincount(proj, weights=np.where(k == k_min[proj], w, 0.0), minlength=n)
    return k_min, np.asarray(sums, dtype=np.float64)


def _rescaled(k: KArray, w: FloatArray) -> tuple[KArray, FloatArray]:
    """The state vector scaled so its leading entry is 1 (eps**0); marginals are ratios."""
    live = w > 0.0
    if not np.any(live):
        return k, w
    if k is None:
        return None, w / float(w.max())
    k = np.where(live, k, _INF)
    k_min = float(k.min())
    return k - k_min, w / float(w[k == k_min].max())
