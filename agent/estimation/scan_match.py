"""Scan-to-scan registration: point-to-line ICP of a scan on a local map of the last few scans.

The SLAM's laser-odometry front end (:func:`register_scans`): it refines the odometry delta
between scans before the particle filter's proposal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree


@dataclass(frozen=True, slots=True)
class MatchConfig:
    """Point-to-line ICP of a scan on the last few scans (a laser-odometry front end)."""

    max_iterations: int = 10
    max_points: int = 180  # the scan is thinned to about this many points
    start_pair_m: float = 0.5  # pairing distance of the first iteration ...
    end_pair_m: float = 0.1  # ... shrinking to this one ...
    shrink_iterations: int = 4  # ... after this many iterations
    normal_gap_m: float = 0.3  # neighbours further apart give no normal
    huber_m: float = 0.03  # residuals beyond this are down-weighted (clutter, moved objects)
    sigma_m: float = 0.02  # point-to-line noise assumed for the information matrix
    min_pairs: int = 30
    converged_m: float = 5e-4  # stop when a step moves less (m + rad)
    window: int = 10  # register on the points of this many previous scans (a local map)
    voxel_m: float = 0.05  # the local map keeps one point per cell of this size


@dataclass(frozen=True, slots=True)
class ScanRef:
    """Reference points (N, 2) with unit normals (N, 2) in the robot frame of the latest
    scan, and ``age`` (N,): how many scans ago each point was measured (0 = latest)."""

    points: NDArray[np.float64]
    normals: NDArray[np.float64]
    age: NDArray[np.int32]


def scan_reference(points: NDArray[np.float64], config: MatchConfig) -> ScanRef:
    """Points of one scan (beam order) with normals from their two beam neighbours; points
    whose neighbours are too far apart (edges, clutter) are left out."""
    if len(points) < 3:
        return ScanRef(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int32))
    d = points[2:] - points[:-2]
    span = np.hypot(d[:, 0], d[:, 1])
    gap = np.maximum(
        np.hypot(*(points[1:-1] - points[:-2]).T), np.hypot(*(points[2:] - points[1:-1]).T)
    )
    ok = (gap < config.normal_gap_m) & (span > 1e-6)
    n = np.column_stack((-d[:, 1], d[:, 0]))[ok] / span[ok, None]
    return ScanRef(points[1:-1][ok], n, np.zeros(int(ok.sum()), np.int32))


def extend_reference(
    old: ScanRef | None, new: ScanRef, motion: NDArray[np.float64], config: MatchConfig
) -> ScanRef:
    """A local map for registration: the last ``window`` scans' points, moved into the
    frame of the newest scan (``motion`` is its pose in the frame of ``old``)."""
    if old is None or config.window <= 1:
        return new
    keep = old.age < config.window - 1
    c, s = math.cos(motion[2]), math.sin(motion[2])
    rot = np.array([[c, -s], [s, c]])  # frame of the new scan -> frame of old
    pts = np.vstack((new.points, (old.points[keep] - motion[:2]) @ rot))
    nrm = np.vstack((new.normals, old.normals[keep] @ rot))
    age = np.concatenate((new.age, old.age[keep] + 1))
    # one point per voxel, the newest: overlapping scans add little but cost time
    cell = np.floor(pts / config.voxel_m).astype(np.int64)
    _, first = np.unique(cell[:, 0] * 1_000_003 + cell[:, 1], return_index=True)
    first.sort()
    return ScanRef(pts[first], nrm[first], age[first])


def register_scans(
    ref: ScanRef, points: NDArray[np.float64], init: NDArray[np.float64],
    prior_cov: NDArray[np.float64], config: MatchConfig,
) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
    """Relative pose (x, y, theta) of the current scan's frame in the reference scan's
    frame, from ``init`` (odometry, covariance ``prior_cov``) by Gauss-Newton point-to-line
    ICP with Huber weights; the odometry prior keeps it well posed in corridors. Returns
    the estimate and the information matrix (3, 3) of the scan alone (small along a
    corridor), or ``(init, None)`` when there are too few pairs."""
    if len(ref.points) < config.min_pairs or len(points) < config.min_pairs:
        return init, None
    points = points[:: max(1, len(points) // config.max_points)]
    tree = cKDTree(ref.points, balanced_tree=False)  # the exact same pairs, built faster
    n_ref = len(ref.points)
    prior_info = np.linalg.inv(prior_cov)
    x = init.astype(np.float64).copy()
    w_sig = 1.0 / config.sigma_m**2
    for it in range(config.max_iterations):
        frac = min(1.0, it / config.shrink_iterations)
        pair_m = config.start_pair_m + (config.end_pair_m - config.start_pair_m) * frac
        c, s = math.cos(x[2]), math.sin(x[2])
        q = points @ np.array([[c, s], [-s, c]]) + x[:2]
        _, j = tree.query(q, distance_upper_bound=pair_m)
        ok = j < n_ref  # a point with no neighbour within pair_m gets index n_ref
        pj = j[ok]
        if len(pj) < config.min_pairs:
            return init, None
        qq = q[ok]
        n = ref.normals[pj]
        r = np.einsum("ij,ij->i", n, qq - ref.points[pj])
        dq = np.empty_like(qq)  # d q / d theta
        dq[:, 0] = -(qq[:, 1] - x[1])
        dq[:, 1] = qq[:, 0] - x[0]
        jac = np.empty((len(pj), 3))
        jac[:, :2] = n
        jac[:, 2] = np.einsum("ij,ij->i", n, dq)
        a = np.abs(r)
        w = np.where(a <= config.huber_m, 1.0, config.huber_m / np.maximum(a, 1e-12)) * w_sig
        dx = x - init
        dx[2] = (dx[2] + math.pi) % (2 * math.pi) - math.pi
        info = jac.T @ (jac * w[:, None])
        grad = jac.T @ (w * r) + prior_info @ dx
        step = -np.linalg.solve(info + prior_info, grad)
        x += step
        if it >= config.shrink_iterations and (
                abs(step[0]) + abs(step[1]) + abs(step[2]) < config.converged_m):
            break
    return x, info
