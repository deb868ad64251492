"""The pose side of FastSLAM 2.0: motion noise, the proposal and weight, resampling, ancestry.

The odometry (or scan-registered) motion has a covariance that grows with the step
(:func:`motion_covariance`, :func:`matched_covariance`); the proposal folds the matched line
observations into it exactly, since the line measurement model is linear in the pose
(:func:`pose_proposal`); particles are resampled with one uniform draw
(:func:`low_variance_resample`), and each step's poses and resampling map are kept in an
ancestry list for the best trajectory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from agent.estimation.slam_geometry import LOG_2PI, wrap
from agent.estimation.slam_landmarks import innovation_cov, mahalanobis2
from agent.estimation.slam_types import History, SlamConfig, SlamState


def motion_covariance(delta: NDArray[np.float64], config: SlamConfig) -> NDArray[np.float64]:
    """Covariance (3, 3) of one odometry step ``delta`` in the robot frame at its start."""
    d = math.hypot(delta[0], delta[1])
    rot = abs(float(delta[2]))
    sx = config.sigma_long_per_m * d + config.sigma_trans_floor_m
    sy = config.sigma_lat_per_m * d + config.sigma_trans_floor_m
    st = config.sigma_rot_per_rad * rot + config.sigma_rot_per_m * d + config.sigma_rot_floor_rad
    return np.diag([sx * sx, sy * sy, st * st])


def matched_covariance(delta: NDArray[np.float64], config: SlamConfig) -> NDArray[np.float64]:
    """Covariance (3, 3) of a motion measured by scan registration (robot frame)."""
    d = math.hypot(delta[0], delta[1])
    st = config.match_sigma_m + config.match_sigma_per_m * d
    sr = config.match_sigma_rad + config.match_sigma_per_rad * abs(float(delta[2]))
    return np.diag([st * st, st * st, sr * sr])


def world_motion_cov(poses: NDArray[np.float64], cov_u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-particle (P, 3, 3) covariance of x ⊕ (u + e), e ~ N(0, cov_u): rotate by theta."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    j = np.zeros((len(poses), 3, 3))
    j[:, 0, 0], j[:, 0, 1], j[:, 1, 0], j[:, 1, 1], j[:, 2, 2] = c, -s, s, c, 1.0
    return j @ cov_u @ j.transpose(0, 2, 1)


@dataclass(frozen=True, slots=True)
class Proposal:
    """Per particle: Gaussian pose proposal (``mean`` (P, 3), ``cov`` (P, 3, 3)) and the
    log likelihood (P,) of the observations it used."""

    mean: NDArray[np.float64]
    cov: NDArray[np.float64]
    log_lik: NDArray[np.float64]


def pose_proposal(
    pred: NDArray[np.float64], pcov: NDArray[np.float64], mu: NDArray[np.float64],
    sig: NDArray[np.float64], z: NDArray[np.float64], r: NDArray[np.float64],
    mask: NDArray[np.bool_],
) -> Proposal:
    """FastSLAM 2.0 proposal and weight, exact because h is linear in the pose.

    ``pred`` (P, 3) predicted poses with covariance ``pcov`` (P, 3, 3); ``mu``/``sig``
    (P, Z, 2[, 2]) the landmark matched to each observation ``z`` (Z, 2) with noise ``r``
    (Z, 2, 2); ``mask`` (P, Z) which pairs to use. With innovations nu_k, Q_k = H Σ Hᵀ + R
    and pose Jacobians G_k: Λ = P⁻¹ + Σ G_kᵀ Q_k⁻¹ G_k, mean = pred + Λ⁻¹ Σ G_kᵀ Q_k⁻¹ nu_k,
    and log_lik = log N(nu; 0, blockdiag(Q) + G P Gᵀ), evaluated with the matrix
    determinant lemma and Woodbury identity so only 2 x 2 and 3 x 3 matrices are inverted.
    """
    x, y = pred[:, 0, None], pred[:, 1, None]
    ca, sa = np.cos(mu[..., 1]), np.sin(mu[..., 1])  # (P, Z)
    q00, q01, q11 = innovation_cov(ca, sa, pred[:, None, :], sig, r[None])
    qdet = q00 * q11 - q01 * q01
    w = mask.astype(np.float64)
    i00, i01, i11 = w * q11 / qdet, -w * q01 / qdet, w * q00 / qdet  # masked Q⁻¹
    nu0 = w * (z[None, :, 0] - (mu[..., 0] - x * ca - y * sa))
    nu1 = w * wrap(z[None, :, 1] - (mu[..., 1] - pred[:, 2, None]))
    u0, u1 = i00 * nu0 + i01 * nu1, i01 * nu0 + i11 * nu1  # Q⁻¹ nu
    # Σ Gᵀ Q⁻¹ G and Σ Gᵀ Q⁻¹ nu with G = [[-cos α, -sin α, 0], [0, 0, -1]], written out
    info = np.empty((len(pred), 3, 3))
    info[:, 0, 0] = (i00 * ca * ca).sum(axis=1)
    info[:, 0, 1] = info[:, 1, 0] = (i00 * ca * sa).sum(axis=1)
    info[:, 1, 1] = (i00 * sa * sa).sum(axis=1)
    info[:, 0, 2] = info[:, 2, 0] = (i01 * ca).sum(axis=1)
    info[:, 1, 2] = info[:, 2, 1] = (i01 * sa).sum(axis=1)
    info[:, 2, 2] = i11.sum(axis=1)
    b = -np.stack(((ca * u0).sum(axis=1), (sa * u0).sum(axis=1), u1.sum(axis=1)), axis=-1)
    lam = np.linalg.inv(pcov) + info
    cov = np.linalg.inv(lam)
    cov = 0.5 * (cov + cov.transpose(0, 2, 1))
    shift = np.einsum("pij,pj->pi", cov, b)
    mean = pred + shift
    mean[:, 2] = wrap(mean[:, 2])
    maha = (nu0 * u0 + nu1 * u1).sum(axis=1) - np.einsum("pi,pi->p", b, shift)
    logdet = ((np.log(qdet) + 2.0 * LOG_2PI) * w).sum(axis=1)
    logdet += np.linalg.slogdet(pcov)[1] + np.linalg.slogdet(lam)[1]
    return Proposal(mean, cov, -0.5 * (maha + logdet))


def consistent(
    prop: Proposal, mu: NDArray[np.float64], sig: NDArray[np.float64],
    z: NDArray[np.float64], r: NDArray[np.float64], gate: float,
) -> NDArray[np.bool_]:
    """(P, Z): does each observation agree with its landmark at the proposal (within
    ``gate``, Mahalanobis² under H Σ Hᵀ + G Σx Gᵀ + R)?"""
    pose = prop.mean[:, None, :]
    ca, sa = np.cos(mu[..., 1]), np.sin(mu[..., 1])
    nu0 = z[None, :, 0] - (mu[..., 0] - pose[..., 0] * ca - pose[..., 1] * sa)
    nu1 = wrap(z[None, :, 1] - (mu[..., 1] - pose[..., 2]))
    d2, _ = mahalanobis2(nu0, nu1, *innovation_cov(ca, sa, pose, sig, r[None],
                                                   prop.cov[:, None]))
    return d2 < gate


def push_history(state: SlamState, poses: NDArray[np.float64], parents: NDArray[np.intp]) -> History | None:
    """The ancestry with one more node (``poses`` and their ``parents``); None when not kept."""
    if not state.config.keep_trajectory:
        return None
    return History(poses, parents, state.history)


def logsumexp(a: NDArray[np.float64]) -> float:
    """log Σ exp(a), computed without overflow."""
    top = float(a.max())
    return top + math.log(float(np.exp(a - top).sum()))


def low_variance_resample(weights: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.intp]:
    """Systematic (low-variance) resampling: indices of the survivors, one draw of rng."""
    n = len(weights)
    c = np.cumsum(weights / weights.sum())
    c[-1] = 1.0
    u = (rng.random() + np.arange(n)) / n
    return np.searchsorted(c, u, side="right").astype(np.intp)


def select_particles(state: SlamState, idx: NDArray[np.intp]) -> SlamState:
    """The particle set made of copies of particles ``idx``, with uniform weights. Only the
    (P, S) slot index is copied: copies share their landmarks' rows until they update them."""
    n = len(idx)
    return replace(
        state, poses=state.poses[idx], log_w=np.full(n, -math.log(n)), score=state.score[idx],
        lm_row=state.lm_row[idx], resampled=True,
    )
