"""Track management: initiation, M-of-N confirmation, deletion, and which track is the evader.

Initiation (the paper's "velocity cannot be directly obtained" problem): a measurement the
tracks explain less than ``init_max_explained`` starts a tentative track at its position with
zero velocity and a velocity σ of half the fastest speed, so any plausible motion lies inside
the next gates; the following scans' JPDA updates make the velocity converge (a one-point
initiator; two-point initiation would need the association it is meant to provide).

Confirmation by the sequential track score (Blackman's; ours in the details): each laser scan
in which a track is visible adds ln(1 - P_D P_G + Σ_j P_D N(z_j) / λ), the likelihood ratio of
the scan under "this is an object" against "this was clutter" (a marker frame adds only its
positive part: people carry no marker, so no marker is no evidence against them). A track is
confirmed at ``confirm_score`` with ``confirm_hits`` detections: two detections near the
predicted positions suffice, while clutter falling anywhere in a new track's wide gate gives
little; and once it has moved ``confirm_moved_m`` from its birth or a marker has seen it (a
body that never moves is structure the map being built lacks yet, ours). Deletion: a
tentative track below ``tentative_delete_score`` or older than
``tentative_max_age_s``; a confirmed one after ``max_misses`` consecutive visible laser misses
or when its position σ outgrows ``max_position_sigma_m`` (the evader's own, larger, limit
for the evader track); and duplicates (two tracks on one body, see :func:`_drop_duplicates`).

The evader (ours, after the paper's marker identity): each track carries the log-likelihood
ratio that it is the evader. A camera frame in which a track was visible adds, with β the
association marginals and c the detector's confidence, Σ_j β_ij c_j ln(P_D/P_FA) +
β_i0 ln((1 - P_D)/(1 - P_FA)), where P_FA is the rate at which a non-evader yields a sure
marker detection; laser scans add nothing. A track only the laser sees (a person in a
marker-coloured shirt: the detector checks shape too) never gains evidence. The evader is the
confirmed track with the highest ratio at least ``evader_llr_threshold``; the current evader
keeps the role unless another beats it by ``evader_switch_margin``. When the evader track is
deleted the role is vacant until a track (a new one after re-acquisition) earns it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from agent.estimation.tracking.tracks import (
    Measurement,
    MeasurementKind,
    Track,
    TrackerConfig,
    Tracks,
    TrackStatus,
)


def new_track(tid: int, meas: Measurement, stamp_s: float, cfg: TrackerConfig) -> Track:
    """A tentative track at ``meas`` (standing, velocity σ = max speed / 2)."""
    sv2 = cfg.init_velocity_sigma_mps**2
    a, b, c, d = meas.covariance
    cov = (a, b, 0.0, 0.0, c, d, 0.0, 0.0, 0.0, 0.0, sv2, 0.0, 0.0, 0.0, 0.0, sv2)
    marker = meas.kind is MeasurementKind.MARKER
    llr = _clamp(meas.confidence * cfg.marker_hit_llr, cfg) if marker else 0.0
    return Track(
        tid, (meas.position[0], meas.position[1], 0.0, 0.0), cov, stamp_s, TrackStatus.TENTATIVE,
        hits=1, score=0.0, misses=0, born_s=stamp_s, last_hit_s=stamp_s, evader_llr=llr,
        marker_hits=1 if marker else 0, last_marker_s=stamp_s if marker else -math.inf,
        born_at=meas.position,
    )


def initiate(
    tracks: Tracks, measurements: list[Measurement], explained: NDArray[np.float64], stamp_s: float,
    origin: tuple[float, float] | None, cfg: TrackerConfig,
) -> Tracks:
    """New tentative tracks from the measurements the tracks did not explain (none nearer than
    ``min_init_range_m`` to ``origin``, the sensor, and none beyond ``max_tracks``)."""
    new: list[Track] = []
    tid = tracks.next_id
    room = cfg.max_tracks - len(tracks.tracks)
    for j, meas in enumerate(measurements):
        if len(new) >= room:
            break
        if explained[j] >= cfg.init_max_explained:
            continue
        if origin is not None and math.dist(meas.position, origin) < cfg.min_init_range_m:
            continue
        new.append(new_track(tid, meas, stamp_s, cfg))
        tid += 1
    if not new:
        return tracks
    return replace(tracks, tracks=(*tracks.tracks, *new), next_id=tid)


def record(
    track: Track, detected: bool, log_lr: float, stamp_s: float, laser: bool, can_miss: bool,
    cfg: TrackerConfig,
) -> Track:
    """``track`` after a scan in which it was (at least partly) visible: detected or not, with
    the scan's log-likelihood ratio; an undetected track counts a miss only if ``can_miss``
    (mostly visible), and a marker frame (not ``laser``) neither misses nor lowers the score."""
    if not laser:
        log_lr = max(log_lr, 0.0)
        if not detected:
            return track if log_lr == 0.0 else replace(track, score=min(track.score + log_lr, cfg.max_score))
    score = min(track.score + log_lr, cfg.max_score)
    hits = track.hits + int(detected)
    status = track.status
    if status is TrackStatus.TENTATIVE and score >= cfg.confirm_score and hits >= cfg.confirm_hits:
        moved = math.dist(track.position, track.born_at) >= cfg.confirm_moved_m
        if moved or track.marker_hits > 0:
            status = TrackStatus.CONFIRMED
    if detected:
        return replace(track, score=score, hits=hits, status=status, misses=0, last_hit_s=stamp_s)
    return replace(track, score=score, status=status, misses=track.misses + int(can_miss))


def marker_evidence(
    track: Track, beta_row: NDArray[np.float64], confidence: NDArray[np.float64], seen: float,
    stamp_s: float, cfg: TrackerConfig,
) -> Track:
    """``track`` after a camera frame which saw the share ``seen`` of it, ``beta_row`` its
    association marginals with the frame's markers (column 0: none), ``confidence`` theirs.
    The miss term is that of a partly visible track, ln((1 - P_D f)/(1 - P_FA f))."""
    hit_mass = float(beta_row[1:] @ confidence)
    f = seen
    miss = math.log((1.0 - cfg.marker_p_detect * f) / (1.0 - cfg.marker_false_rate * f))
    delta = hit_mass * cfg.marker_hit_llr + float(beta_row[0]) * miss
    got = float(beta_row[1:].sum()) >= 0.5
    return replace(
        track, evader_llr=_clamp(track.evader_llr + delta, cfg),
        marker_hits=track.marker_hits + int(got), last_marker_s=stamp_s if got else track.last_marker_s,
    )


def prune(tracks: Tracks, now_s: float, cfg: TrackerConfig) -> Tracks:
    """Tracks without the deleted ones (see the module docstring)."""
    keep: list[Track] = []
    for t in tracks.tracks:
        if t.status is TrackStatus.TENTATIVE:
            if t.score <= cfg.tentative_delete_score or now_s - t.born_s > cfg.tentative_max_age_s:
                continue
            if t.position_sigma_m > cfg.max_position_sigma_m:
                continue
        else:
            limit = cfg.evader_max_position_sigma_m if t.tid == tracks.evader_id else cfg.max_position_sigma_m
            if t.misses >= cfg.max_misses or t.position_sigma_m > limit:
                continue
        keep.append(t)
    keep = _drop_duplicates(keep, tracks.evader_id, cfg)
    if len(keep) == len(tracks.tracks):
        return tracks
    return replace(tracks, tracks=tuple(keep))


def _drop_duplicates(tracks: list[Track], evader_id: int | None, cfg: TrackerConfig) -> list[Track]:
    """Without duplicates: of two tracks nearer than ``merge_distance_m``, the evader, then a
    confirmed track, then the older one is kept, with the larger evader evidence of the two (a
    track lost behind an occluder and started again when the object reappears, a marker just
    outside its body's gate, one body seen as two arcs round an occluder: two bodies cannot be
    that near)."""
    n = len(tracks)
    if n < 2:
        return tracks
    m = np.array([t.mean for t in tracks])
    d2 = ((m[:, None, :2] - m[None, :, :2]) ** 2).sum(axis=2)
    close = d2 < cfg.merge_distance_m**2
    np.fill_diagonal(close, False)
    if not close.any():
        return tracks
    t_ = tracks
    rank = sorted(range(n), key=lambda i: (t_[i].tid != evader_id, not t_[i].confirmed, t_[i].tid))
    dropped = np.zeros(n, dtype=bool)
    out = list(tracks)
    for i in rank:  # best first: each kept track removes its duplicates and takes their evidence
        if not dropped[i]:
            dup = close[i] & ~dropped
            dup[i] = False
            if dup.any():
                gone = [tracks[j] for j in np.flatnonzero(dup)]
                t = out[i]
                out[i] = replace(
                    t, evader_llr=max(t.evader_llr, *(g.evader_llr for g in gone)),
                    marker_hits=t.marker_hits + sum(g.marker_hits for g in gone),
                    last_marker_s=max(t.last_marker_s, *(g.last_marker_s for g in gone)),
                )
            dropped |= dup
    return [t for i, t in enumerate(out) if not dropped[i]]


def choose_evader(tracks: Tracks, cfg: TrackerConfig) -> Tracks:
    """``tracks`` with ``evader_id`` set to the evader track (or None)."""
    cands = [t for t in tracks.tracks if t.confirmed and t.evader_llr >= cfg.evader_llr_threshold]
    best = max(cands, key=lambda t: (t.evader_llr, -t.tid), default=None)
    chosen: int | None = None if best is None else best.tid
    current = tracks.get(tracks.evader_id) if tracks.evader_id is not None else None
    if (best is not None and current is not None and current in cands
            and current.evader_llr >= best.evader_llr - cfg.evader_switch_margin):
        chosen = current.tid
    if chosen == tracks.evader_id:
        return tracks
    return replace(tracks, evader_id=chosen)


def _clamp(llr: float, cfg: TrackerConfig) -> float:
    return min(max(llr, cfg.evader_llr_min), cfg.evader_llr_max)
