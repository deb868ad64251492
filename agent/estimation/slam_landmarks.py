"""Oriented line landmarks: the measurement model and the per-particle landmark EKFs.

A landmark is an *oriented* line (rho, alpha) in the world frame:
``x cos(alpha) + y sin(alpha) = rho``, alpha the direction from the observing robot towards
the wall (so rho may be negative). Seen from pose (x, y, theta) it is measured as

    rho_r = rho - x cos(alpha) - y sin(alpha),    alpha_r = alpha - theta

(:func:`predict_line`, the model h; :func:`line_jacobians`; :func:`init_line` its inverse).
The two faces of a wall, and the two walls of a corridor, have opposite alpha and are never
confused. Given the sampled poses, each matched landmark gets an EKF update
(:func:`update_landmarks`), duplicates found by the association are merged
(:func:`merge_landmarks`) and each unmatched observation starts a landmark
(:func:`add_landmarks`). These write new rows into the step's landmark store and repoint the
step's own (P, S) slot index in place (see :mod:`agent.estimation.slam_store`); they touch
only the landmarks of this scan, never whole per-particle arrays.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.estimation.slam_geometry import along_line, points_on_line, to_world, wrap
from agent.estimation.slam_store import LandmarkStore, writable
from agent.estimation.slam_types import Association, SlamState


def predict_line(mu: NDArray[np.float64], pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """Expected measurement (rho_r, alpha_r) of oriented world lines ``mu`` (..., 2) from
    poses (..., 3) (the measurement model h)."""
    ca, sa = np.cos(mu[..., 1]), np.sin(mu[..., 1])
    return np.stack(
        (mu[..., 0] - pose[..., 0] * ca - pose[..., 1] * sa, wrap(mu[..., 1] - pose[..., 2])),
        axis=-1,
    )


def line_jacobians(
    mu: NDArray[np.float64], pose: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(H, G): dh/d(rho, alpha) (..., 2, 2) and dh/d(x, y, theta) (..., 2, 3)."""
    ca, sa = np.cos(mu[..., 1]), np.sin(mu[..., 1])
    x, y = pose[..., 0], pose[..., 1]
    one, zero = np.ones_like(ca), np.zeros_like(ca)
    h = np.stack((np.stack((one, x * sa - y * ca), -1), np.stack((zero, one), -1)), -2)
    g = np.stack(
        (np.stack((-ca, -sa, zero), -1), np.stack((zero, zero, -one), -1)), -2
    )
    return h, g


def innovation_cov(
    ca: NDArray[np.float64], sa: NDArray[np.float64], pose: NDArray[np.float64],
    sig: NDArray[np.float64], r: NDArray[np.float64], pose_cov: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Elements (l00, l01, l11) of H Σ Hᵀ + R (+ G P Gᵀ with ``pose_cov`` P) for lines with
    heading cosines/sines ``ca``, ``sa`` (...) seen from ``pose`` (..., 3): the Jacobians of
    :func:`line_jacobians` (H = [[1, x sin α - y cos α], [0, 1]], G = [[-cos α, -sin α, 0],
    [0, 0, -1]]) written out, since batched 2 x 2 matrix products cost far more than these
    element-wise terms. Arguments broadcast."""
    b = pose[..., 0] * sa - pose[..., 1] * ca
    s00, s01, s11 = sig[..., 0, 0], sig[..., 0, 1], sig[..., 1, 1]
    l00 = s00 + 2.0 * b * s01 + b * b * s11 + r[..., 0, 0]
    l01 = s01 + b * s11 + r[..., 0, 1]
    l11 = s11 + r[..., 1, 1]
    if pose_cov is not None:
        p = pose_cov
        l00 = l00 + ca * ca * p[..., 0, 0] + 2.0 * ca * sa * p[..., 0, 1] + sa * sa * p[..., 1, 1]
        l01 = l01 + ca * p[..., 0, 2] + sa * p[..., 1, 2]
        l11 = l11 + p[..., 2, 2]
    return l00, l01, l11


def mahalanobis2(
    nu0: NDArray[np.float64], nu1: NDArray[np.float64], l00: NDArray[np.float64],
    l01: NDArray[np.float64], l11: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Mahalanobis² of innovations (nu0, nu1) under [[l00, l01], [l01, l11]], and its
    determinant."""
    det = l00 * l11 - l01 * l01
    return (l11 * nu0 * nu0 - 2.0 * l01 * nu0 * nu1 + l00 * nu1 * nu1) / det, det


def init_line(z: NDArray[np.float64], pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """World line (rho, alpha) measured as ``z`` (..., 2) from ``pose`` (the inverse of h)."""
    alpha = wrap(z[..., 1] + pose[..., 2])
    rho = z[..., 0] + pose[..., 0] * np.cos(alpha) + pose[..., 1] * np.sin(alpha)
    return np.stack((rho, alpha), axis=-1)


def update_landmarks(
    store: LandmarkStore, lm_row: NDArray[np.int32], poses: NDArray[np.float64],
    assoc: Association, z: NDArray[np.float64], r: NDArray[np.float64],
    ends: NDArray[np.float64],
) -> None:
    """EKF update of every matched landmark at the sampled poses (Joseph form), and growth
    of its segment to cover the observed one: new rows, repointed in ``lm_row``."""
    pi, ki = np.nonzero(assoc.use)
    if len(pi) == 0:
        return
    mi, rows = assoc.landmark[pi, ki], assoc.row[pi, ki]
    mu, sig = store.mu[rows], store.cov[rows]
    pose = poses[pi]
    ca, sa = np.cos(mu[:, 1]), np.sin(mu[:, 1])
    rr = r[ki]
    q00, q01, q11 = innovation_cov(ca, sa, pose, sig, rr)
    det = q00 * q11 - q01 * q01
    i00, i01, i11 = q11 / det, -q01 / det, q00 / det
    nu0 = z[ki, 0] - (mu[:, 0] - pose[:, 0] * ca - pose[:, 1] * sa)
    nu1 = wrap(z[ki, 1] - (mu[:, 1] - pose[:, 2]))
    # gain K = Σ Hᵀ Q⁻¹ and the Joseph form (I - K H) Σ (I - K H)ᵀ + K R Kᵀ, written out
    # for H = [[1, b], [0, 1]] (2 x 2 batched products cost more than the terms)
    b = pose[:, 0] * sa - pose[:, 1] * ca
    s00, s01, s11 = sig[:, 0, 0], sig[:, 0, 1], sig[:, 1, 1]
    a00, a01, a10, a11 = s00 + b * s01, s01, s01 + b * s11, s11  # Σ Hᵀ
    k00, k01 = a00 * i00 + a01 * i01, a00 * i01 + a01 * i11
    k10, k11 = a10 * i00 + a11 * i01, a10 * i01 + a11 * i11
    mu_new = np.column_stack((mu[:, 0] + k00 * nu0 + k01 * nu1,
                              wrap(mu[:, 1] + k10 * nu0 + k11 * nu1)))
    m00, m01 = 1.0 - k00, -(k00 * b + k01)
    m10, m11 = -k10, 1.0 - (k10 * b + k11)
    t00, t01 = m00 * s00 + m01 * s01, m00 * s01 + m01 * s11
    t10, t11 = m10 * s00 + m11 * s01, m10 * s01 + m11 * s11
    r00, r01, r11 = rr[:, 0, 0], rr[:, 0, 1], rr[:, 1, 1]
    u00, u01 = k00 * r00 + k01 * r01, k00 * r01 + k01 * r11
    u10, u11 = k10 * r00 + k11 * r01, k10 * r01 + k11 * r11
    sig_new = np.empty_like(sig)
    sig_new[:, 0, 0] = t00 * m00 + t01 * m01 + u00 * k00 + u01 * k01
    sig_new[:, 0, 1] = sig_new[:, 1, 0] = t00 * m10 + t01 * m11 + u00 * k10 + u01 * k11
    sig_new[:, 1, 1] = t10 * m10 + t11 * m11 + u10 * k10 + u11 * k11
    obs = to_world(poses, ends)[pi, ki]  # (n, 2, 2)
    ends_new = _union(mu_new, along_line(mu_new, store.ends[rows]), along_line(mu_new, obs))
    lm_row[pi, mi] = store.add_rows(mu_new, sig_new, ends_new, store.hits[rows] + 1, mi)


def add_landmarks(
    store: LandmarkStore, lm_row: NDArray[np.int32], poses: NDArray[np.float64],
    assoc: Association, z: NDArray[np.float64], r: NDArray[np.float64],
    ends: NDArray[np.float64], step: int,
) -> NDArray[np.int32]:
    """Start an EKF for every unmatched observation: mean from the inverse model at the
    sampled pose, covariance H⁻¹ R H⁻ᵀ (the pose is given in FastSLAM). The particles that
    start one from the same observation share its new slot. Returns ``lm_row`` with the new
    slots' columns."""
    pi, ki = np.nonzero(assoc.new)
    if len(pi) == 0:
        return lm_row
    ks = np.flatnonzero(assoc.new.any(axis=0))
    slot_of = np.full(assoc.new.shape[1], -1, dtype=np.intp)
    slot_of[ks] = store.add_slots(len(ks), step)
    mi = slot_of[ki]
    mu = init_line(z[ki], poses[pi])
    h, _ = line_jacobians(mu, poses[pi])
    hinv = h.copy()
    hinv[:, 0, 1] = -h[:, 0, 1]
    sig = hinv @ r[ki] @ hinv.transpose(0, 2, 1)
    rows = store.add_rows(mu, sig, to_world(poses, ends)[pi, ki], np.ones(len(pi), np.int32), mi)
    out = np.full((len(lm_row), lm_row.shape[1] + len(ks)), -1, dtype=np.int32)
    out[:, :lm_row.shape[1]] = lm_row
    out[pi, mi] = rows
    return out


def merge_landmarks(store: LandmarkStore, lm_row: NDArray[np.int32], merge: NDArray[np.intp]
                    ) -> None:
    """Delete absorbed duplicates; the kept landmark inherits their extent and hits (when one
    landmark absorbs several, the extent of the last one listed, the hits of all)."""
    if len(merge) == 0:
        return
    pi, keep, gone = merge.T
    kr, gr = lm_row[pi, keep], lm_row[pi, gone]
    mu = store.mu[kr]
    ends_new = _union(mu, along_line(mu, store.ends[kr]), along_line(mu, store.ends[gr]))
    _, which = np.unique(pi * lm_row.shape[1] + keep, return_inverse=True)
    last = np.zeros(int(which.max()) + 1, dtype=np.intp)
    np.maximum.at(last, which, np.arange(len(which)))
    hits = store.hits[kr[last]] + np.bincount(which, weights=store.hits[gr]).astype(np.int32)
    lm_row[pi[last], keep[last]] = store.add_rows(
        mu[last], store.cov[kr[last]], ends_new[last], hits, keep[last])
    lm_row[pi, gone] = -1


def _union(mu: NDArray[np.float64], a: NDArray[np.float64], b: NDArray[np.float64]
           ) -> NDArray[np.float64]:
    """Ends (n, 2, 2) on lines ``mu`` of the span of two segments given by their positions
    ``a``, ``b`` (n, 2) along the lines."""
    lo = np.minimum(np.minimum(a[:, 0], a[:, 1]), np.minimum(b[:, 0], b[:, 1]))
    hi = np.maximum(np.maximum(a[:, 0], a[:, 1]), np.maximum(b[:, 0], b[:, 1]))
    return points_on_line(mu, np.stack((lo, hi), 1))


def with_landmarks(
    state: SlamState, mu: NDArray[np.float64], cov: NDArray[np.float64],
    ends: NDArray[np.float64], hits: NDArray[np.integer[Any]],
) -> SlamState:
    """``state`` with K more landmarks, the same in every particle (a prior map): ``mu``
    (K, 2), ``cov`` (K, 2, 2), world segment ``ends`` (K, 2, 2), ``hits`` (K,)."""
    k = len(mu)
    store, lm_row = writable(state.store, state.version, state.lm_row, state.n_rows, k, k)
    slots = store.add_slots(k, state.step)
    rows = store.add_rows(np.asarray(mu, float), np.asarray(cov, float), np.asarray(ends, float),
                          np.asarray(hits, np.int32), slots)
    lm_row = np.hstack((lm_row, np.tile(rows.astype(np.int32), (state.n_particles, 1))))
    store.version += 1
    return replace(state, lm_row=lm_row, store=store, n_rows=store.n_rows, version=store.version)
