"""SLAM accuracy: the Kümmerle et al. (2009) relations metric and absolute trajectory error.

Relations metric: for every ground-truth relation (t1, t2, δ*) -- the true pose at t2 in the
robot frame at t1 -- the estimated relative pose δ = p1⁻¹ ⊕ p2 is compared through
e = δ*⁻¹ ⊕ δ; the translational error is |e_xy| (m), the rotational error |e_theta|
(reported in degrees). Scores are the mean and standard deviation of the absolute and the
squared errors over the relations whose two timestamps both have an estimated pose.
It needs no global frame, so it measures a per-robot map before any merging.
ATE: RMS position error after the rigid (rotation + translation, no scale) alignment
that minimises it (Umeyama / Horn closed form in 2-D).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agent.estimation.slam_geometry import compose, wrap


@dataclass(frozen=True, slots=True)
class Relations:
    """Ground-truth relations: timestamps ``t1``, ``t2`` (s) and ``delta`` (N, 3) x, y, yaw."""

    t1: NDArray[np.float64]
    t2: NDArray[np.float64]
    delta: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.t1)


@dataclass(frozen=True, slots=True)
class RelationsScore:
    """Relations metric over ``n_used`` of ``n_total`` relations (m, deg, m², deg²)."""

    n_used: int
    n_total: int
    trans_mean_m: float
    trans_std_m: float
    rot_mean_deg: float
    rot_std_deg: float
    trans2_mean_m2: float
    trans2_std_m2: float
    rot2_mean_deg2: float
    rot2_std_deg2: float

    def summary(self) -> str:
        return (
            f"{self.trans_mean_m:.3f} ± {self.trans_std_m:.3f} m, "
            f"{self.rot_mean_deg:.2f} ± {self.rot_std_deg:.2f} deg "
            f"(squared {self.trans2_mean_m2:.4f} m², {self.rot2_mean_deg2:.2f} deg²; "
            f"{self.n_used}/{self.n_total} relations)"
        )


def load_relations(path: str | Path) -> Relations:
    """Read a ``.relations`` file (``t1 t2 x y z roll pitch yaw`` per line)."""
    a = np.loadtxt(path, ndmin=2)
    return Relations(a[:, 0], a[:, 1], a[:, [2, 3, 7]])


def relative(p1: NDArray[np.float64], p2: NDArray[np.float64]) -> NDArray[np.float64]:
    """Poses (..., 3) ``p2`` expressed in the frames of ``p1`` (p1⁻¹ ⊕ p2)."""
    c, s = np.cos(p1[..., 2]), np.sin(p1[..., 2])
    dx, dy = p2[..., 0] - p1[..., 0], p2[..., 1] - p1[..., 1]
    return np.stack((c * dx + s * dy, -s * dx + c * dy, wrap(p2[..., 2] - p1[..., 2])), -1)


def match_stamps(
    stamps: NDArray[np.float64], query: NDArray[np.float64], tolerance_s: float
) -> NDArray[np.intp]:
    """Index of the nearest stamp for every query time, -1 when none is within tolerance."""
    order = np.argsort(stamps, kind="stable")
    s = stamps[order]
    j = np.clip(np.searchsorted(s, query), 1, len(s) - 1)
    left_closer = np.abs(query - s[j - 1]) <= np.abs(s[j] - query)
    j = np.where(left_closer, j - 1, j)
    return np.where(np.abs(s[j] - query) <= tolerance_s, order[j], -1)


def relations_error(
    stamps: NDArray[np.float64], poses: NDArray[np.float64], relations: Relations,
    tolerance_s: float = 0.006, distinct: bool = False,
) -> RelationsScore:
    """Score poses (N, 3) at ``stamps`` (N,) against ``relations`` (see module docstring).

    A relation is used when both its times are within ``tolerance_s`` of an estimated
    pose. With ``distinct``, relations whose two times fall on the *same* pose are left out:
    when a log keeps only some scans (as the GMapping-corrected Intel log does) such a
    relation compares a real motion with zero and scores the subsampling, not the SLAM.
    """
    i1 = match_stamps(stamps, relations.t1, tolerance_s)
    i2 = match_stamps(stamps, relations.t2, tolerance_s)
    ok = (i1 >= 0) & (i2 >= 0)
    if distinct:
        ok &= i1 != i2
    if not ok.any():
        raise ValueError("no relation has both timestamps among the estimated poses")
    est = relative(poses[i1[ok]], poses[i2[ok]])
    ref = relations.delta[ok]
    inv_ref = relative(ref, np.zeros_like(ref))
    err = compose(inv_ref, est)
    t = np.hypot(err[:, 0], err[:, 1])
    r = np.degrees(np.abs(wrap(err[:, 2])))
    return RelationsScore(
        int(ok.sum()), len(relations), float(t.mean()), float(t.std()), float(r.mean()),
        float(r.std()), float((t**2).mean()), float((t**2).std()), float((r**2).mean()),
        float((r**2).std()),
    )


def align_rigid(
    est_xy: NDArray[np.float64], ref_xy: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rotation R (2, 2) and translation t (2,) minimising Σ |R est + t - ref|²."""
    me, mr = est_xy.mean(axis=0), ref_xy.mean(axis=0)
    cov = (ref_xy - mr).T @ (est_xy - me)
    u, _, vt = np.linalg.svd(cov)
    d = np.diag([1.0, math.copysign(1.0, float(np.linalg.det(u @ vt)))])
    rot = u @ d @ vt
    return rot, mr - rot @ me


@dataclass(frozen=True, slots=True)
class AteScore:
    """Absolute trajectory error after rigid alignment, m."""

    rmse_m: float
    mean_m: float
    max_m: float


def ate(est_xy: NDArray[np.float64], ref_xy: NDArray[np.float64]) -> AteScore:
    """ATE of positions (N, 2) against reference positions (N, 2) at the same times."""
    rot, t = align_rigid(est_xy, ref_xy)
    e = np.hypot(*(est_xy @ rot.T + t - ref_xy).T)
    return AteScore(float(np.sqrt((e**2).mean())), float(e.mean()), float(e.max()))
