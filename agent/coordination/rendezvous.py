"""Rendezvous: a teammate's frame from seeing it move (unknown start poses).

When this pursuer's laser tracks bodies (JPDAF tracks, :mod:`agent.estimation.tracking`) at
the same time as an unlinked teammate announces where it is in its own frame, one of those
bodies may be the teammate: every (track, teammate) pair of positions is a candidate point
correspondence between the two frames. Walking people, the evader and broken tracks make
most of them wrong, so the transform is found by RANSAC over the pairs (two correspondences
fix a rigid 2-D transform), refitted on its inliers (the Procrustes / Kabsch fit), and
believed only when enough inliers spread over enough of the teammate's path fit it tightly
and no different transform is nearly as well supported (Howard 2006 and Fox et al. 2006
merge maps the same way from robots that see each other).

Pure and deterministic: the evidence is a frozen mapping of teammate to its latest pairs,
and RANSAC's generator is seeded by the evidence's size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.estimation.tracking.tracks import Track
from agent.protocol.messages import RobotState
from agent.types import Pose2, RobotId

Pair = tuple[float, float, float, float, float]  # (stamp_s, x_me, y_me, x_peer, y_peer), s and m
Evidence = dict[RobotId, tuple[Pair, ...]]


@dataclass(frozen=True, slots=True)
class RendezvousConfig:
    """What a sighting pair must be and what a fit must show before a link."""

    max_age_s: float = 0.25  # a teammate state this far from the track's stamp is not paired (10 Hz states)
    max_range_m: float = 8.0  # tracks beyond this are too noisy to place a frame
    window: int = 240  # pairs kept per teammate: ~20 s of 5 Hz scans with a few tracks each
    min_inliers: int = 20  # ~4 s of seeing the teammate move
    min_extent_m: float = 1.5  # the inliers' path must span this much (many sightings of 0.1 m noise);
    # a link keeps being refitted as the path grows (merge.fold_rendezvous)
    inlier_m: float = 0.25  # a track's position error (~0.1 m) plus SLAM noise on both sides
    max_rms_m: float = 0.1  # of the refit on the inliers (right fits: 0.04-0.1 m; a wrong one seen: 0.12)
    hypotheses: int = 600  # RANSAC draws; most are discarded (too close, or not distance-preserving)
    min_span_m: float = 1.0  # the two draws' teammate positions this far apart fix the rotation
    rival_share: float = 0.6  # another transform with this share of the best's inliers: ambiguous
    fit_every: int = 5  # RANSAC on every 5th new pair batch (~1 s): cost, not accuracy


DEFAULT_RENDEZVOUS = RendezvousConfig()


def fit(pairs: NDArray[np.float64]) -> tuple[Pose2, float]:
    """The rigid transform taking the peer's points onto this robot's (least squares over the
    rows ``(stamp, x_me, y_me, x_peer, y_peer)``) and its RMS residual (m)."""
    q, p = pairs[:, 1:3], pairs[:, 3:5]
    qc, pc = q.mean(axis=0), p.mean(axis=0)
    h = (p - pc).T @ (q - qc)
    th = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = math.cos(th), math.sin(th)
    t = qc - np.array([[c, -s], [s, c]]) @ pc
    res = np.linalg.norm(q - (p @ np.array([[c, s], [-s, c]]) + t), axis=1)
    return Pose2(float(t[0]), float(t[1]), th), float(np.sqrt(np.mean(res**2)))


def extent_m(pairs: NDArray[np.float64]) -> float:
    """How far apart the teammate's own positions are (the larger bounding-box side, m)."""
    a = pairs[:, 3:5]
    return float(np.max(a.max(axis=0) - a.min(axis=0)))


def observe(
    evidence: Evidence,
    held: dict[RobotId, RobotState],
    tracks: tuple[Track, ...],
    me: Pose2,
    scan_stamp_s: float,
    cfg: RendezvousConfig = DEFAULT_RENDEZVOUS,
) -> Evidence:
    """``evidence`` with this scan's pairs: every confirmed track updated at ``scan_stamp_s``
    within range, against every held teammate state at most ``max_age_s`` from it (the
    teammate's position moved on to the scan's stamp by its own speed and heading)."""
    here = (me.x_m, me.y_m)
    fresh = [
        t for t in tracks if t.stamp_s == scan_stamp_s and math.dist(t.position, here) <= cfg.max_range_m
    ]
    if not fresh:
        return evidence
    out = dict(evidence)
    for rid, st in sorted(held.items()):
        dt = scan_stamp_s - st.stamp_s
        if abs(dt) > cfg.max_age_s:
            continue
        px = st.pose.x_m + st.v_mps * dt * math.cos(st.pose.theta_rad)
        py = st.pose.y_m + st.v_mps * dt * math.sin(st.pose.theta_rad)
        new = tuple((scan_stamp_s, t.position[0], t.position[1], px, py) for t in fresh)
        out[rid] = (*out.get(rid, ()), *new)[-cfg.window :]
    return out


def forget(evidence: Evidence, peers: set[RobotId]) -> Evidence:
    """The evidence of the teammates still unlinked (``peers``)."""
    return {k: v for k, v in evidence.items() if k in peers}


@dataclass(frozen=True, slots=True)
class Found:
    """A rendezvous fit good enough to link ``peer``'s frame."""

    peer: RobotId
    transform: Pose2
    rms_m: float
    inliers: int
    score: float  # 1 at no residual, 0 at max_rms_m


def _hypotheses(a: NDArray[np.float64], cfg: RendezvousConfig) -> NDArray[np.float64]:
    """Transforms (x, y, theta) from random pairs of correspondences whose teammate positions
    are at least ``min_span_m`` apart, one row each."""
    rng = np.random.default_rng(len(a))
    i = rng.integers(0, len(a), cfg.hypotheses)
    j = rng.integers(0, len(a), cfg.hypotheses)
    dp = a[j, 3:5] - a[i, 3:5]
    dq = a[j, 1:3] - a[i, 1:3]
    ok = (np.hypot(dp[:, 0], dp[:, 1]) >= cfg.min_span_m) & (a[i, 0] != a[j, 0])
    # the two bodies must be as far apart in both frames (a rigid transform keeps distances)
    ok &= np.abs(np.hypot(dp[:, 0], dp[:, 1]) - np.hypot(dq[:, 0], dq[:, 1])) <= 2 * cfg.inlier_m
    i, dp, dq = i[ok], dp[ok], dq[ok]
    th = np.arctan2(dq[:, 1], dq[:, 0]) - np.arctan2(dp[:, 1], dp[:, 0])
    c, s = np.cos(th), np.sin(th)
    tx = a[i, 1] - (c * a[i, 3] - s * a[i, 4])
    ty = a[i, 2] - (s * a[i, 3] + c * a[i, 4])
    return np.stack([tx, ty, th], axis=1)


def _inliers(a: NDArray[np.float64], h: NDArray[np.float64], cfg: RendezvousConfig) -> NDArray[np.bool_]:
    """Per hypothesis (rows) and pair (columns): does the pair fit within ``inlier_m``?"""
    c, s = np.cos(h[:, 2:3]), np.sin(h[:, 2:3])
    x = c * a[None, :, 3] - s * a[None, :, 4] + h[:, 0:1]
    y = s * a[None, :, 3] + c * a[None, :, 4] + h[:, 1:2]
    return np.hypot(x - a[None, :, 1], y - a[None, :, 2]) <= cfg.inlier_m


def _support(a: NDArray[np.float64], mask: NDArray[np.bool_]) -> NDArray[np.int64]:
    """Inliers counted once per scan stamp (a stamp's teammate is one body at most)."""
    order = np.argsort(a[:, 0], kind="stable")
    _, starts = np.unique(a[order, 0], return_index=True)  # each stamp's first column, in order
    per_stamp = np.logical_or.reduceat(mask[:, order], starts, axis=1)
    return per_stamp.sum(axis=1).astype(np.int64)


def links(evidence: Evidence, cfg: RendezvousConfig = DEFAULT_RENDEZVOUS) -> list[Found]:
    """The teammates whose frame the evidence fixes unambiguously (see the module doc)."""
    found: list[Found] = []
    for rid, pairs in sorted(evidence.items()):
        if len(pairs) < cfg.min_inliers:
            continue
        a = np.asarray(pairs, dtype=np.float64)
        h = _hypotheses(a, cfg)
        if len(h) == 0:
            continue
        mask = _inliers(a, h, cfg)
        support = _support(a, mask)
        best = int(np.argmax(support))
        if support[best] < cfg.min_inliers:
            continue
        inl = a[mask[best]]
        t, rms = fit(inl)
        if rms > cfg.max_rms_m or extent_m(inl) < cfg.min_extent_m:
            continue
        # a rival: a transform a metre or 10 degrees away with nearly as much support
        far = (np.hypot(h[:, 0] - t.x_m, h[:, 1] - t.y_m) > 1.0) | (
            np.abs(np.angle(np.exp(1j * (h[:, 2] - t.theta_rad)))) > math.radians(10.0)
        )
        if np.any(far & (support >= cfg.rival_share * support[best])):
            continue
        found.append(Found(rid, t, rms, int(support[best]), max(0.0, 1.0 - rms / cfg.max_rms_m)))
    return found
