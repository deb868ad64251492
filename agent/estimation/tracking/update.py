"""The JPDA update of all tracks by one sensor's scan (``reference/algorithms.md`` 4.1).

For tracks i (predicted to the scan's stamp) and measurements j, with H selecting the
position: innovation v_ij = z_j - H x_i, S_ij = H P_i Hᵀ + R_j, gate v_ijᵀ S_ij⁻¹ v_ij ≤ γ
(χ² 2 dof), likelihood N(v_ij; 0, S_ij) inside the gate and 0 outside, association marginals
β from :func:`~agent.estimation.tracking.jpda.jpda_marginals`, then the PDA combined update.
Each measurement has its own R_j (a laser cluster's and a marker's differ), so the gain
differs per pair and the update is written as the Gaussian-mixture reduction of the
per-hypothesis posteriors x_ij, P_ij = (I - K_ij H) P_i (hypothesis 0: the prediction):
x_i = Σ_j β_ij x_ij, P_i = Σ_j β_ij (P_ij + (x_ij - x_i)(x_ij - x_i)ᵀ). With a common R this
is exactly algorithms.md's β_i0 P + (1 - β_i0)(I - KH)P + K(Σ β v vᵀ - ṽ ṽᵀ)Kᵀ (Stone Soup's
``gm_reduce_single`` does the same).

Per-track detection probability (ours, exact): ``jpda_marginals`` takes one scalar P_D, so
row i's likelihoods are scaled by s_i = [P_i / (1 - P_i P_G)] · [(1 - P P_G) / P]. A joint
event's weight with per-track P_i, divided by the event-independent Π_i (1 - P_i P_G), equals
the scalar function's weight on the scaled likelihoods divided by its own constant, so the
marginals are those of per-track P_D. A track that cannot be seen (P_i = 0) has a zero row:
β_i0 = 1, it is only predicted, and it takes no measurement from the tracks it overlaps.

Association is split into clusters of tracks linked through shared gated measurements (the
connected components of the gate graph); each cluster is solved exactly (in closed form for a
single track or a single measurement, by ``jpda_marginals`` otherwise). A cluster of more
than ``max_cluster_tracks`` tracks (a crowd in one spot) falls back to per-track PDA.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.estimation.tracking.jpda import jpda_marginals


@dataclass(frozen=True, slots=True)
class ScanUpdate:
    """The result of one scan's update: new means (n, 4) and covariances (n, 4, 4), the
    marginals ``beta`` (n, m + 1; column 0: no measurement), how much of each measurement
    the tracks explain, ``explained`` (m,) = Σ_i β_ij, and each track's log-likelihood ratio
    of this scan under "the object exists" against "it is clutter", ``log_lr`` (n,) =
    ln(1 - P_i P_G + Σ_j P_i N_ij w_j / λ) (the single-target PDA ratio; 0 for an unseen
    track), the increment of the sequential track score."""

    means: NDArray[np.float64]
    covs: NDArray[np.float64]
    beta: NDArray[np.float64]
    explained: NDArray[np.float64]
    log_lr: NDArray[np.float64]


def jpda_update(
    means: NDArray[np.float64],
    covs: NDArray[np.float64],
    z: NDArray[np.float64],
    r: NDArray[np.float64],
    p_track: NDArray[np.float64],
    p_detect: float,
    clutter_per_m2: float,
    gate_probability: float,
    max_cluster_tracks: int = 8,
    meas_weight: NDArray[np.float64] | None = None,
) -> ScanUpdate:
    """Tracks ``means`` (n, 4), ``covs`` (n, 4, 4) updated by measurements ``z`` (m, 2) with
    covariances ``r`` (m, 2, 2). ``p_track`` (n,) is each track's detection probability this
    scan (0: not visible; at most 1/P_G), ``p_detect`` the sensor's nominal one (any value in
    (0, 1]: the marginals do not depend on it). ``meas_weight`` (m,) in (0, 1] scales each
    measurement's likelihood (a detector's confidence that it is real)."""
    n, m = len(means), len(z)
    beta = np.zeros((n, m + 1))
    beta[:, 0] = 1.0
    if n == 0 or m == 0:
        p0 = np.clip(np.asarray(p_track, dtype=np.float64), 0.0, 1.0)
        return ScanUpdate(means.copy(), covs.copy(), beta, np.zeros(m), np.log1p(-p0 * gate_probability))
    gamma = -2.0 * math.log1p(-gate_probability)
    hph = covs[:, :2, :2]
    s = hph[:, None, :, :] + r[None, :, :, :]  # (n, m, 2, 2)
    det = s[..., 0, 0] * s[..., 1, 1] - s[..., 0, 1] * s[..., 1, 0]
    sinv = np.empty_like(s)
    sinv[..., 0, 0] = s[..., 1, 1] / det
    sinv[..., 1, 1] = s[..., 0, 0] / det
    sinv[..., 0, 1] = -s[..., 0, 1] / det
    sinv[..., 1, 0] = -s[..., 1, 0] / det
    v = z[None, :, :] - means[:, None, :2]  # (n, m, 2)
    v0, v1 = v[..., 0], v[..., 1]
    d2 = v0 * v0 * sinv[..., 0, 0] + 2.0 * v0 * v1 * sinv[..., 0, 1] + v1 * v1 * sinv[..., 1, 1]
    pg = gate_probability
    p_i = np.clip(np.asarray(p_track, dtype=np.float64), 0.0, 1.0)
    scale = np.where(p_i > 0.0, p_i / (1.0 - p_i * pg) * (1.0 - p_detect * pg) / p_detect, 0.0)
    gated = (d2 <= gamma) & (scale[:, None] > 0.0)
    lik = np.where(gated, np.exp(-0.5 * np.minimum(d2, gamma)) / (2.0 * math.pi * np.sqrt(det)), 0.0)
    if meas_weight is not None:
        lik *= np.asarray(meas_weight, dtype=np.float64)[None, :]
    log_lr = np.log(1.0 - p_i * pg + p_i * lik.sum(axis=1) / clutter_per_m2)
    lik *= scale[:, None]
    beta = _marginals(lik, gated, p_detect, clutter_per_m2, pg, max_cluster_tracks)
    new_m, new_p = _combine(means, covs, v, sinv, beta, gated)
    return ScanUpdate(new_m, new_p, beta, beta[:, 1:].sum(axis=0), log_lr)


def _marginals(
    lik: NDArray[np.float64], gated: NDArray[np.bool_], p_detect: float, clutter: float, pg: float,
    max_cluster: int,
) -> NDArray[np.float64]:
    """β (n, m + 1), solved per connected cluster of the gate graph."""
    n = len(lik)
    w = p_detect * lik / clutter
    miss = 1.0 - p_detect * pg
    # one track alone in its cluster (or a cluster too large): PDA, all such rows at once
    beta = np.column_stack((np.full(n, miss), w)) / (miss + w.sum(axis=1))[:, None]
    if not gated.any():
        return beta
    label = _clusters(gated)
    size = np.bincount(label, minlength=n)[label]
    for c in np.unique(label[(size > 1) & (size <= max_cluster)]):
        rows = np.flatnonzero(label == c)
        cols = np.flatnonzero(gated[rows].any(axis=0))
        sub = lik[np.ix_(rows, cols)]
        if len(cols) == 1:  # one measurement: no one, or track i has it (exact)
            odds = w[rows, cols[0]] / miss
            b = np.column_stack((1.0 + odds.sum() - odds, odds)) / (1.0 + odds.sum())
        else:
            b = jpda_marginals(sub, p_detect, clutter, pg)
        beta[rows] = 0.0
        beta[rows, 0] = b[:, 0]
        beta[np.ix_(rows, cols + 1)] = b[:, 1:]
    return beta


def _clusters(gated: NDArray[np.bool_]) -> NDArray[np.intp]:
    """Each track's cluster label (the smallest track index of its connected component of
    the gate graph: tracks linked through a measurement in both gates)."""
    g = gated.astype(np.float64)
    adj = (g @ g.T) > 0.0
    np.fill_diagonal(adj, True)
    n = len(gated)
    label = np.arange(n)
    while True:  # min-label propagation: at most the component's diameter rounds
        new = np.where(adj, label[None, :], n).min(axis=1)
        if np.array_equal(new, label):
            return label
        label = new


def _combine(
    means: NDArray[np.float64], covs: NDArray[np.float64], v: NDArray[np.float64],
    sinv: NDArray[np.float64], beta: NDArray[np.float64], gated: NDArray[np.bool_],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The Gaussian-mixture reduction of the per-hypothesis Kalman posteriors."""
    bm = np.where(gated, beta[:, 1:], 0.0)  # (n, m)
    pht = covs[:, :, :2]  # P Hᵀ (n, 4, 2)
    k = pht[:, None, :, :] @ sinv  # K_ij (n, m, 4, 2)
    dx = (k @ v[..., None])[..., 0]  # x_ij - x_i (n, m, 4)
    shift = (bm[:, None, :] @ dx)[:, 0, :]  # x_new - x_i (n, 4)
    new_m = means + shift
    # Σ_j β_ij P_ij = P - Σ_j β_ij K_ij H P, and K H P = K (P Hᵀ)ᵀ
    k_bar = (bm[:, :, None, None] * k).sum(axis=1)  # Σ_j β_ij K_ij (n, 4, 2)
    p_mix = covs - k_bar @ np.swapaxes(pht, 1, 2)
    # spread: Σ_j β_ij (dx_ij - shift)(...)ᵀ + β_i0 shift shiftᵀ = Σ_j β_ij dx dxᵀ - shift shiftᵀ
    spread = np.swapaxes(dx * bm[:, :, None], 1, 2) @ dx - shift[:, :, None] * shift[:, None, :]
    new_p = p_mix + spread
    new_p = 0.5 * (new_p + np.swapaxes(new_p, 1, 2))
    return new_m, new_p
