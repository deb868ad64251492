"""Line features from one laser scan: Hough transform, gap splitting, total least squares.

A line is ``x cos(alpha) + y sin(alpha) = rho`` in the robot frame (the scan's ``mount`` is
applied), with ``rho >= 0`` (metres) and ``alpha`` (radians, in [-pi, pi)) the direction from
the robot to the closest point of the line. That orientation is what lets the SLAM tell the
two faces of a wall apart. The Hough accumulator (OpenCV, about 3 cm x 1 deg) only proposes
lines; every segment is refitted by total least squares, because the SICK noise (about 1 cm)
is much finer than the accumulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.types import BeamFlag, LaserScan


@dataclass(frozen=True, slots=True)
class LineConfig:
    """Tuning of the extractor; distances in metres, angles in radians."""

    min_range_m: float = 0.05
    max_range_m: float = 20.0  # beams further away are too sparse and noisy for lines
    rho_step_m: float = 0.03
    theta_step_rad: float = math.radians(1.0)
    max_candidates: int = 60  # Hough peaks examined, strongest first ...
    max_misses: int = 10  # ... until this many in a row gave no line (the rest is clutter)
    candidate_inlier_m: float = 0.06  # point-to-Hough-line distance that counts as support
    inlier_sigmas: float = 3.0  # points kept by the refit, in residual standard deviations
    gap_factor: float = 3.0  # split where a gap exceeds this many expected point spacings
    min_gap_m: float = 0.15
    max_gap_m: float = 0.6
    min_points: int = 6
    min_length_m: float = 0.3
    max_rms_m: float = 0.025  # curved or cluttered point runs are not lines
    merge_gap_m: float = 1.5  # collinear pieces closer than this are one wall (doors)
    sigma_floor_m: float = 0.005  # lower bound of the per-point noise used for covariances


@dataclass(frozen=True, slots=True)
class LineSet:
    """Lines found in one scan, robot frame; arrays are read-only.

    ``rho`` (K,) m, ``alpha`` (K,) rad, ``cov`` (K, 2, 2) covariance of (rho, alpha) in m²,
    m·rad, rad²; ``endpoints`` (K, 2, 2) the segment ends ``[[x0, y0], [x1, y1]]`` in m;
    ``n_points`` (K,) supporting beams.
    """

    rho: NDArray[np.float64]
    alpha: NDArray[np.float64]
    cov: NDArray[np.float64]
    endpoints: NDArray[np.float64]
    n_points: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.rho)

    @staticmethod
    def empty() -> LineSet:
        return LineSet(
            np.zeros(0), np.zeros(0), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)),
            np.zeros(0, dtype=np.int64),
        )


def scan_points(scan: LaserScan, config: LineConfig) -> NDArray[np.float64]:
    """Cartesian (N, 2) points of the usable beams in the robot frame, in beam order."""
    r = np.asarray(scan.ranges_m, dtype=np.float64)
    ok = np.isfinite(r) & (r > config.min_range_m) & (r < min(config.max_range_m, scan.max_range_m))
    if scan.flags is not None:
        ok &= np.asarray(scan.flags) == BeamFlag.OK
    b = scan.bearings_rad[ok] + scan.mount.theta_rad
    r = r[ok]
    return np.column_stack(
        (scan.mount.x_m + r * np.cos(b), scan.mount.y_m + r * np.sin(b))
    )


@dataclass(frozen=True, slots=True)
class _Fit:
    rho: float
    alpha: float
    cov: NDArray[np.float64]
    rms: float


def fit_line_tls(pts: NDArray[np.float64], sigma_floor_m: float) -> _Fit:
    """Total-least-squares line through ``pts`` (N >= 3) with the covariance of (rho, alpha).

    The normal is the minor axis of the scatter matrix (closed form for 2 x 2). The
    covariance is sigma² (JᵀJ)⁻¹ with residual Jacobian rows J_i = [-1, s_i] (s_i the
    position of point i along the line); sigma is the residual RMS, floored. Everything
    follows from the first and second moments of the points (this runs ~40 times a scan).
    """
    k = len(pts)
    sx, sy = (float(v) for v in pts.sum(axis=0))
    m = pts.T @ pts
    mxx, myy, mxy = float(m[0, 0]), float(m[1, 1]), float(m[0, 1])
    cx, cy = sx / k, sy / k
    sxx, syy, sxy = mxx - sx * cx, myy - sy * cy, mxy - sx * cy
    alpha = 0.5 * math.atan2(-2.0 * sxy, syy - sxx)
    nx, ny = math.cos(alpha), math.sin(alpha)
    rho = nx * cx + ny * cy
    if rho < 0.0:
        nx, ny, rho, alpha = -nx, -ny, -rho, alpha + math.pi
    alpha = (alpha + math.pi) % (2.0 * math.pi) - math.pi
    ss = max(nx * nx * sxx + 2.0 * nx * ny * sxy + ny * ny * syy, 0.0)  # residual sum
    var = max(ss / max(k - 2, 1), sigma_floor_m**2)
    s1 = -ny * sx + nx * sy  # sums of the along-line positions and their squares
    s2 = ny * ny * mxx - 2.0 * nx * ny * mxy + nx * nx * myy
    cov = var / (k * s2 - s1 * s1) * np.array([[s2, s1], [s1, k]])
    return _Fit(rho, alpha, cov, math.sqrt(ss / k))


@dataclass(frozen=True, slots=True)
class _Scan:
    """Points (N, 2) of one scan in beam order, with their range, bearing, the beam step and
    the expected point spacing of each (computed once per scan)."""

    pts: NDArray[np.float64]
    r: NDArray[np.float64]
    bearing: NDArray[np.float64]
    dphi: float
    gap_base: NDArray[np.float64]  # gap_factor * dphi * r per point: the gap before incidence

    @staticmethod
    def of(pts: NDArray[np.float64], dphi: float, config: LineConfig) -> _Scan:
        r = np.hypot(pts[:, 0], pts[:, 1])
        return _Scan(pts, r, np.arctan2(pts[:, 1], pts[:, 0]), dphi, config.gap_factor * dphi * r)


def _split_runs(scan: _Scan, idx: NDArray[np.intp], alpha: float, config: LineConfig
                ) -> list[NDArray[np.intp]]:
    """Split inlier indices (beam order) where consecutive points are further apart than
    a few expected spacings r·dphi/|cos(incidence)|, clipped to [min_gap, max_gap]; keep
    only the runs that could be a line (``min_points`` points spanning ``min_length_m``),
    decided for all runs at once: most runs of a Hough candidate are short fragments."""
    n = len(idx)
    if n < config.min_points:
        return []
    p = scan.pts[idx]
    d = p[1:] - p[:-1]
    head = idx[:-1]
    incid = np.maximum(np.abs(np.cos(scan.bearing[head] - alpha)), 0.2)
    limit = np.minimum(np.maximum(scan.gap_base[head] / incid, config.min_gap_m), config.max_gap_m)
    cut = np.flatnonzero(d[:, 0] ** 2 + d[:, 1] ** 2 > limit**2) + 1
    if len(cut) == 0:  # one run (common in refits): no bookkeeping arrays
        dx, dy = p[-1] - p[0]
        return [idx] if math.hypot(dx, dy) >= config.min_length_m else []
    start = np.concatenate(([0], cut))
    stop = np.concatenate((cut, [n]))
    span = p[stop - 1] - p[start]
    ok = ((stop - start >= config.min_points)
          & (np.hypot(span[:, 0], span[:, 1]) >= config.min_length_m))
    return [idx[a:b] for a, b in zip(start[ok].tolist(), stop[ok].tolist(), strict=True)]


def extract_lines(scan: LaserScan, config: LineConfig | None = None,
                  points: NDArray[np.float64] | None = None) -> LineSet:
    """Find the wall segments of ``scan`` (see the module docstring for conventions);
    ``points``: its :func:`scan_points` when the caller has them already."""
    cfg = config or LineConfig()
    pts = scan_points(scan, cfg) if points is None else points
    if len(pts) < cfg.min_points:
        return LineSet.empty()
    reach = float(np.abs(pts).max()) * math.sqrt(2.0) + cfg.rho_step_m
    peaks = cv2.HoughLinesPointSet(
        pts.astype(np.float32).reshape(-1, 1, 2), cfg.max_candidates, cfg.min_points - 1,
        -reach, reach, cfg.rho_step_m, 0.0, math.pi, cfg.theta_step_rad,
    )
    if peaks is None:
        return LineSet.empty()
    sc = _Scan.of(pts, abs(scan.angle_increment_rad), cfg)
    cand = peaks.reshape(-1, 3)[:, 1:]
    dist = np.abs(
        pts[None, :, 0] * np.cos(cand[:, 1:2]) + pts[None, :, 1] * np.sin(cand[:, 1:2])
        - cand[:, 0:1]
    )
    support = dist < cfg.candidate_inlier_m
    free = np.ones(len(pts), dtype=bool)
    n_free = np.count_nonzero(support, axis=1)  # unclaimed support per candidate
    out: list[tuple[_Fit, NDArray[np.intp]]] = []
    c, misses = 0, 0
    while misses < cfg.max_misses:
        # next candidate that still has enough unclaimed support (one pass per line)
        left = np.flatnonzero(n_free[c:] >= cfg.min_points)
        if len(left) == 0:
            break
        c += int(left[0])
        idx = np.flatnonzero(support[c] & free)
        pieces = [seg for run in _split_runs(sc, idx, float(cand[c, 1]), cfg)
                  for seg in _refine(sc, run, cfg)]
        misses = 0 if pieces else misses + 1
        for fit, used in _merge_collinear(pts, pieces, cfg):
            n_free -= np.count_nonzero(support[:, used] & free[used], axis=1)
            free[used] = False
            out.append((fit, used))
        c += 1
    if not out:
        return LineSet.empty()
    return LineSet(
        np.array([f.rho for f, _ in out]),
        np.array([f.alpha for f, _ in out]),
        np.stack([f.cov for f, _ in out]),
        np.stack([_endpoints(pts, f, i) for f, i in out]),
        np.array([len(i) for _, i in out], dtype=np.int64),
    )


def _endpoints(pts: NDArray[np.float64], fit: _Fit, idx: NDArray[np.intp]) -> NDArray[np.float64]:
    """The first and last supporting points (beam order) projected onto the fitted line."""
    n = np.array([math.cos(fit.alpha), math.sin(fit.alpha)])
    t = np.array([-n[1], n[0]])
    s = pts[idx[[0, -1]]] @ t
    return fit.rho * n[None, :] + s[:, None] * t[None, :]


def _length(pts: NDArray[np.float64], fit: _Fit, idx: NDArray[np.intp]) -> float:
    e = _endpoints(pts, fit, idx)
    return float(np.hypot(*(e[1] - e[0])))


def _refine(scan: _Scan, run: NDArray[np.intp], config: LineConfig
            ) -> list[tuple[_Fit, NDArray[np.intp]]]:
    """TLS-fit one run (of ``min_points`` spanning ``min_length_m``, as
    :func:`_split_runs` keeps), drop its outliers, split again at the gaps that opens, and
    refit each piece; keep the clean, long enough pieces."""
    pts = scan.pts
    fit = fit_line_tls(pts[run], config.sigma_floor_m)
    n = np.array([math.cos(fit.alpha), math.sin(fit.alpha)])
    resid = np.abs(pts[run] @ n - fit.rho)
    keep = run[resid <= max(config.inlier_sigmas * fit.rms, 2.0 * config.sigma_floor_m)]
    out = []
    for piece in _split_runs(scan, keep, fit.alpha, config):
        f = fit_line_tls(pts[piece], config.sigma_floor_m)
        if f.rms <= config.max_rms_m and _length(pts, f, piece) >= config.min_length_m:
            out.append((f, piece))
    return out


def _merge_collinear(
    pts: NDArray[np.float64], segs: list[tuple[_Fit, NDArray[np.intp]]], config: LineConfig
) -> list[tuple[_Fit, NDArray[np.intp]]]:
    """Join neighbouring pieces of one Hough line (a wall broken by a door or an occluder)
    when they are closer than ``merge_gap_m`` and still fit one line cleanly: one
    observation per wall, fitted on all its points, instead of near-duplicates."""
    segs = sorted(segs, key=lambda s: int(s[1][0]))
    out: list[tuple[_Fit, NDArray[np.intp]]] = []
    for fit, idx in segs:
        if out:
            last_idx = out[-1][1]
            gap = float(np.hypot(*(pts[idx[0]] - pts[last_idx[-1]])))
            if gap <= config.merge_gap_m:
                both = np.concatenate((last_idx, idx))
                joint = fit_line_tls(pts[both], config.sigma_floor_m)
                if joint.rms <= config.max_rms_m:
                    out[-1] = (joint, both)
                    continue
        out.append((fit, idx))
    return out
