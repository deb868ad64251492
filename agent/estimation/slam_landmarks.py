"""Oriented line landmarks: the measurement model and the per-particle landmark EKFs.

A landmark is an *oriented* line (rho, alpha) in the world frame:
``x cos(alpha) + y sin(alpha) = rho``, alpha the direction from the observing robot towards
the wall (so rho may be negative). Seen from pose (x, y, theta) it is measured as

    rho_r = rho - x cos(alpha) - y sin(alpha),    alpha_r = alpha - theta

(:func:`predict_line`, the model h; :func:`line_jacobians`; :func:`init_line` its inverse).
The two faces of a wall, and the two walls of a corridor, have opposite alpha and are never
confused. Given the sampled poses, each matched landmark gets an EKF update
(:func:`update_landmarks`), each unmatched observation starts one (:func:`add_landmarks`), and
duplicates found by the association are merged (:func:`merge_landmarks`).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.estimation.slam_geometry import along_line, inv2, points_on_line, to_world, wrap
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


def init_line(z: NDArray[np.float64], pose: NDArray[np.float64]) -> NDArray[np.float64]:
    """World line (rho, alpha) measured as ``z`` (..., 2) from ``pose`` (the inverse of h)."""
    alpha = wrap(z[..., 1] + pose[..., 2])
    rho = z[..., 0] + pose[..., 0] * np.cos(alpha) + pose[..., 1] * np.sin(alpha)
    return np.stack((rho, alpha), axis=-1)


def update_landmarks(
    state: SlamState, poses: NDArray[np.float64], assoc: Association,
    z: NDArray[np.float64], r: NDArray[np.float64], ends: NDArray[np.float64],
) -> SlamState:
    """EKF update of every matched landmark at the sampled poses (Joseph form), and growth
    of its segment to cover the observed one."""
    pi, ki = np.nonzero(assoc.use)
    if len(pi) == 0:
        return state
    mi = assoc.landmark[pi, ki]
    mu, sig = state.lm_mu[pi, mi], state.lm_cov[pi, mi]
    h, _ = line_jacobians(mu, poses[pi])
    zhat = predict_line(mu, poses[pi])
    nu = np.stack((z[ki, 0] - zhat[:, 0], wrap(z[ki, 1] - zhat[:, 1])), -1)
    ht = h.transpose(0, 2, 1)
    qinv, _ = inv2(h @ sig @ ht + r[ki])
    k = sig @ ht @ qinv
    mu_new = mu + np.einsum("nij,nj->ni", k, nu)
    mu_new[:, 1] = wrap(mu_new[:, 1])
    ikh = np.eye(2) - k @ h
    sig_new = ikh @ sig @ ikh.transpose(0, 2, 1) + k @ r[ki] @ k.transpose(0, 2, 1)
    obs = to_world(poses, ends)[pi, ki]  # (n, 2, 2)
    t = np.concatenate((along_line(mu_new, state.lm_ends[pi, mi]), along_line(mu_new, obs)), axis=1)
    ends_new = points_on_line(mu_new, np.stack((t.min(1), t.max(1)), 1))
    lm_mu, lm_cov, lm_ends = state.lm_mu.copy(), state.lm_cov.copy(), state.lm_ends.copy()
    lm_hits = state.lm_hits.copy()
    lm_mu[pi, mi], lm_cov[pi, mi], lm_ends[pi, mi] = mu_new, sig_new, ends_new
    lm_hits[pi, mi] += 1
    return replace(state, lm_mu=lm_mu, lm_cov=lm_cov, lm_ends=lm_ends, lm_hits=lm_hits)


def add_landmarks(
    state: SlamState, poses: NDArray[np.float64], assoc: Association,
    z: NDArray[np.float64], r: NDArray[np.float64], ends: NDArray[np.float64],
) -> SlamState:
    """Start an EKF for every unmatched observation: mean from the inverse model at the
    sampled pose, covariance H⁻¹ R H⁻ᵀ (the pose is given in FastSLAM)."""
    pi, ki = np.nonzero(assoc.new)
    if len(pi) == 0:
        return state
    count = np.bincount(pi, minlength=state.n_particles)
    state = reserve_slots(state, count)
    first = np.concatenate(([0], np.cumsum(count)[:-1]))
    slot = state.n_slots[pi] + np.arange(len(pi)) - first[pi]
    mu = init_line(z[ki], poses[pi])
    h, _ = line_jacobians(mu, poses[pi])
    hinv = h.copy()
    hinv[:, 0, 1] = -h[:, 0, 1]
    sig = hinv @ r[ki] @ hinv.transpose(0, 2, 1)
    lm_mu, lm_cov, lm_ends = state.lm_mu.copy(), state.lm_cov.copy(), state.lm_ends.copy()
    lm_hits, lm_born, lm_valid = state.lm_hits.copy(), state.lm_born.copy(), state.lm_valid.copy()
    lm_mu[pi, slot], lm_cov[pi, slot] = mu, sig
    lm_ends[pi, slot] = to_world(poses, ends)[pi, ki]
    lm_hits[pi, slot], lm_born[pi, slot], lm_valid[pi, slot] = 1, state.step, True
    return replace(state, lm_mu=lm_mu, lm_cov=lm_cov, lm_ends=lm_ends, lm_hits=lm_hits,
                   lm_born=lm_born, lm_valid=lm_valid, n_slots=state.n_slots + count)


def merge_landmarks(state: SlamState, merge: NDArray[np.intp]) -> SlamState:
    """Delete absorbed duplicates; the kept landmark inherits their extent and hits."""
    if len(merge) == 0:
        return state
    pi, keep, gone = merge.T
    mu = state.lm_mu[pi, keep]
    t = np.concatenate(
        (along_line(mu, state.lm_ends[pi, keep]), along_line(mu, state.lm_ends[pi, gone])), axis=1)
    lm_ends, lm_hits, lm_valid = state.lm_ends.copy(), state.lm_hits.copy(), state.lm_valid.copy()
    lm_ends[pi, keep] = points_on_line(mu, np.stack((t.min(1), t.max(1)), 1))
    np.add.at(lm_hits, (pi, keep), state.lm_hits[pi, gone])
    lm_valid[pi, gone] = False
    return replace(state, lm_ends=lm_ends, lm_hits=lm_hits, lm_valid=lm_valid)


def reserve_slots(state: SlamState, count: NDArray[np.intp]) -> SlamState:
    """Make room for ``count`` (P,) new landmarks per particle: compact deleted landmarks
    away first, then double the capacity if that is not enough."""
    cap = state.lm_valid.shape[1]
    if int((state.n_slots + count).max()) <= cap:
        return state
    order = np.argsort(~state.lm_valid, axis=1, kind="stable")
    rows = np.arange(state.n_particles)[:, None]
    n_valid = state.lm_valid.sum(axis=1).astype(np.intp)
    need = int((n_valid + count).max())
    grow = 0 if need <= cap else max(cap, need - cap)

    def take(a: NDArray[Any]) -> NDArray[Any]:
        a = a[rows, order]
        return np.pad(a, [(0, 0), (0, grow)] + [(0, 0)] * (a.ndim - 2)) if grow else a

    cov = take(state.lm_cov)
    cov[:, cap:] = np.eye(2)
    return replace(
        state, lm_mu=take(state.lm_mu), lm_cov=cov, lm_ends=take(state.lm_ends),
        lm_hits=take(state.lm_hits), lm_born=take(state.lm_born),
        lm_valid=take(state.lm_valid), n_slots=n_valid,
    )
