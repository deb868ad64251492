"""Data association for FastSLAM: which landmark each observed line is, per particle.

Maximum likelihood with gates (:func:`associate`): only landmarks whose slot boxes lie near an
observed segment are looked at (:func:`~agent.estimation.slam_store.near_pairs`, so the cost
follows what is in view, not the size of the map); then cheap pre-gates (near in each
particle's own extent, facing the robot, within view range, innovation within coarse
bounds), the Mahalanobis test under the innovation covariance with the pose uncertainty, and
an overlap test of the observed segment with the landmark's extent. Landmarks that one
observation matched together and that agree with each other are reported as duplicates to
merge.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.estimation.slam_geometry import LOG_2PI, along_line, inv2, to_world, wrap
from agent.estimation.slam_landmarks import innovation_cov, mahalanobis2
from agent.estimation.slam_store import near_pairs
from agent.estimation.slam_types import Association, SlamState


def associate(
    state: SlamState, poses: NDArray[np.float64], pose_cov: NDArray[np.float64],
    z: NDArray[np.float64], r: NDArray[np.float64], ends: NDArray[np.float64],
) -> Association:
    """Maximum-likelihood correspondence for every particle and observation at once.

    A landmark is a candidate when its box and the observed segment's box come within
    ``near_margin_m``, it faces the robot and lies within view range; it matches an
    observation when the Mahalanobis distance under L = H Σ Hᵀ + G P Gᵀ + R is below
    ``new_landmark_mahal2`` *and* the observed segment comes within ``overlap_gap_m`` of the
    landmark's extent (so parallel, collinear walls of different rooms stay apart). The most
    likely match wins; when two observations pick the same landmark only the more likely one
    updates it.
    """
    cfg = state.config
    p = state.n_particles
    nz = len(z)
    landmark = np.full((p, nz), -1, dtype=np.intp)
    row = np.zeros((p, nz), dtype=np.intp)
    matched = np.zeros((p, nz), dtype=bool)
    merge = np.zeros((0, 3), dtype=np.intp)
    if nz == 0 or state.lm_row.shape[1] == 0:
        return Association(landmark, row, landmark >= 0, ~matched, merge)
    store, margin = state.store, cfg.near_margin_m
    obs_w = to_world(poses, ends)  # (P, Z, 2, 2)
    # boxes of the segments (minimum/maximum of the two ends: numpy reductions over an
    # axis of length 2 are several times slower)
    obs_lo = np.minimum(obs_w[:, :, 0], obs_w[:, :, 1]) - margin  # (P, Z, 2)
    obs_hi = np.maximum(obs_w[:, :, 0], obs_w[:, :, 1]) + margin
    # slots near an observation in some particle, then the particles holding them: triples
    # (particle, slot, observation) in that order, as a dense scan over slots would give.
    # A landmark within the heading gate in some particle lies within the gate plus the
    # particles' heading spread of the observation's world heading seen from particle 0.
    spread = float(np.abs(wrap(poses[:, 2] - poses[0, 2])).max())
    sc, kc = near_pairs(store, state.lm_row.shape[1], obs_lo.min(axis=0), obs_hi.max(axis=0),
                        wrap(z[:, 1] + poses[0, 2]), cfg.coarse_gate_alpha_rad + spread + 1e-9)
    rows = state.lm_row[:, sc]
    tp, j = np.nonzero(rows >= 0)
    tm, ki, tr = sc[j], kc[j], rows[tp, j].astype(np.intp)
    # the gates, cheapest and most selective first: heading, then distance (the landmark
    # faces the robot), then the extents (boxes near, within view range)
    mu_c = store.mu[tr]
    nu_a = wrap(z[ki, 1] - (mu_c[:, 1] - poses[tp, 2]))
    ok = np.abs(nu_a) < cfg.coarse_gate_alpha_rad
    tp, tm, ki, tr, mu_c, nu_a = tp[ok], tm[ok], ki[ok], tr[ok], mu_c[ok], nu_a[ok]
    ca, sa = np.cos(mu_c[:, 1]), np.sin(mu_c[:, 1])
    x, y = poses[tp, 0], poses[tp, 1]
    rho_r = mu_c[:, 0] - x * ca - y * sa
    nu_r = z[ki, 0] - rho_r
    ok = (rho_r > -0.2) & (np.abs(nu_r) < cfg.coarse_gate_rho_m)
    tp, tm, ki, tr, mu_c, nu_a, nu_r = tp[ok], tm[ok], ki[ok], tr[ok], mu_c[ok], nu_a[ok], nu_r[ok]
    ca, sa, x, y, rho_r = ca[ok], sa[ok], x[ok], y[ok], rho_r[ok]
    seg = store.ends[tr]
    lo, hi = np.minimum(seg[:, 0], seg[:, 1]), np.maximum(seg[:, 0], seg[:, 1])
    o_lo, o_hi = obs_lo[tp, ki], obs_hi[tp, ki]
    t_rob = -x * sa + y * ca
    t0 = -seg[:, 0, 0] * sa + seg[:, 0, 1] * ca
    t1 = -seg[:, 1, 0] * sa + seg[:, 1, 1] * ca
    t_lo, t_hi = np.minimum(t0, t1), np.maximum(t0, t1)
    off = np.maximum(np.maximum(t_lo - t_rob, t_rob - t_hi), 0.0)
    ok = ((lo[:, 0] <= o_hi[:, 0]) & (hi[:, 0] >= o_lo[:, 0])
          & (lo[:, 1] <= o_hi[:, 1]) & (hi[:, 1] >= o_lo[:, 1])
          & (rho_r**2 + off**2 < cfg.view_range_m**2))
    ci = np.flatnonzero(ok)
    if len(ci):
        tp, tm, ki, tr = tp[ci], tm[ci], ki[ci], tr[ci]
        mu_c, ca, sa = mu_c[ci], ca[ci], sa[ci]
        nu_r, nu_a = nu_r[ci], nu_a[ci]
        d2, det = mahalanobis2(nu_r, nu_a, *innovation_cov(ca, sa, poses[tp], store.cov[tr],
                                                          r[ki], pose_cov[tp]))
        ll = -0.5 * d2 - 0.5 * np.log(det) - LOG_2PI
        obs_t = along_line(mu_c, obs_w[tp, ki])  # (n, 2)
        gap = np.maximum(np.minimum(obs_t[:, 0], obs_t[:, 1]) - t_hi[ci],
                         t_lo[ci] - np.maximum(obs_t[:, 0], obs_t[:, 1]))
        ok = (d2 < cfg.new_landmark_mahal2) & (gap < cfg.overlap_gap_m)
        tp, tm, ki, tr, ll = tp[ok], tm[ok], ki[ok], tr[ok], ll[ok]
        # best landmark per (particle, observation), then best observation per landmark
        order = np.lexsort((-ll, ki, tp))
        first = np.ones(len(order), dtype=bool)
        first[1:] = (tp[order][1:] != tp[order][:-1]) | (ki[order][1:] != ki[order][:-1])
        sel = order[first]
        landmark[tp[sel], ki[sel]] = tm[sel]
        row[tp[sel], ki[sel]] = tr[sel]
        matched[tp[sel], ki[sel]] = True
        order = np.lexsort((-ll[sel], tm[sel], tp[sel]))
        keep = np.ones(len(order), dtype=bool)
        s_tp, s_tm = tp[sel][order], tm[sel][order]
        keep[1:] = (s_tp[1:] != s_tp[:-1]) | (s_tm[1:] != s_tm[:-1])
        dropped = sel[order[~keep]]
        landmark[tp[dropped], ki[dropped]] = -1
        row[tp[dropped], ki[dropped]] = 0
        merge = _duplicates(state, tp, tm, tr, ki, landmark, row)
    use = landmark >= 0
    return Association(landmark, row, use, ~matched, merge)


def _duplicates(
    state: SlamState, tp: NDArray[np.intp], tm: NDArray[np.intp], tr: NDArray[np.intp],
    ki: NDArray[np.intp], landmark: NDArray[np.intp], row: NDArray[np.intp],
) -> NDArray[np.intp]:
    """(particle, keep, absorb) for every other landmark an observation matched besides its
    chosen one, when the two landmarks agree within the gate and the absorbed one is not
    itself being updated this step."""
    best, best_row = landmark[tp, ki], row[tp, ki]
    other = (best >= 0) & (tm != best)
    tp, tm, tr, best, best_row = tp[other], tm[other], tr[other], best[other], best_row[other]
    if len(tp) == 0:
        return np.zeros((0, 3), dtype=np.intp)
    busy = np.zeros(state.lm_row.shape, dtype=bool)
    busy[np.nonzero(landmark >= 0)[0], landmark[landmark >= 0]] = True
    free = ~busy[tp, tm]
    tp, tm, tr, best, best_row = tp[free], tm[free], tr[free], best[free], best_row[free]
    mu, cov = state.store.mu, state.store.cov
    d = mu[tr] - mu[best_row]
    d[:, 1] = wrap(d[:, 1])
    inv, _ = inv2(cov[tr] + cov[best_row])
    same = np.einsum("ni,nij,nj->n", d, inv, d) < state.config.new_landmark_mahal2
    rows = np.column_stack((tp[same], best[same], tm[same]))
    _, first = np.unique(rows[:, 0] * state.lm_row.shape[1] + rows[:, 2], return_index=True)
    return rows[np.sort(first)]
