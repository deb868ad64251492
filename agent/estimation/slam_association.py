"""Data association for FastSLAM: which landmark each observed line is, per particle.

Maximum likelihood with gates (:func:`associate`): cheap dense pre-gates (facing the robot,
within view range, innovation within coarse bounds), then the Mahalanobis test under the
innovation covariance with the pose uncertainty, and an overlap test of the observed segment
with the landmark's extent. Landmarks that one observation matched together and that agree
with each other are reported as duplicates to merge.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.estimation.slam_geometry import LOG_2PI, along_line, inv2, to_world, wrap
from agent.estimation.slam_landmarks import line_jacobians
from agent.estimation.slam_types import Association, SlamState


def associate(
    state: SlamState, poses: NDArray[np.float64], pose_cov: NDArray[np.float64],
    z: NDArray[np.float64], r: NDArray[np.float64], ends: NDArray[np.float64],
) -> Association:
    """Maximum-likelihood correspondence for every particle and observation at once.

    A landmark is a candidate when it is valid, faces the robot and lies within view range;
    it matches an observation when the Mahalanobis distance under L = H Σ Hᵀ + G P Gᵀ + R
    is below ``new_landmark_mahal2`` *and* the observed segment comes within
    ``overlap_gap_m`` of the landmark's extent (so parallel, collinear walls of different
    rooms stay apart). The most likely match wins; when two observations pick the same
    landmark only the more likely one updates it.
    """
    cfg = state.config
    p = state.n_particles
    nz = len(z)
    # cheap dense pass over the used slots: facing the robot, segment within view range
    m = int(state.n_slots.max()) if p else 0
    mu = state.lm_mu[:, :m]
    ca, sa = np.cos(mu[..., 1]), np.sin(mu[..., 1])
    x, y = poses[:, 0, None], poses[:, 1, None]
    rho_r = mu[..., 0] - x * ca - y * sa  # (P, m)
    t_rob = -x * sa + y * ca
    seg = state.lm_ends[:, :m]
    t0 = -seg[..., 0, 0] * sa + seg[..., 0, 1] * ca
    t1 = -seg[..., 1, 0] * sa + seg[..., 1, 1] * ca
    t_lo, t_hi = np.minimum(t0, t1), np.maximum(t0, t1)
    off = np.maximum(np.maximum(t_lo - t_rob, t_rob - t_hi), 0.0)
    near = state.lm_valid[:, :m] & (rho_r > -0.2) & (rho_r**2 + off**2 < cfg.view_range_m**2)
    pc, mc = np.nonzero(near)
    landmark = np.full((p, nz), -1, dtype=np.intp)
    matched = np.zeros((p, nz), dtype=bool)
    merge = np.zeros((0, 3), dtype=np.intp)
    if len(pc) and nz:
        nu_r = z[None, :, 0] - rho_r[pc, mc][:, None]
        nu_a = wrap(z[None, :, 1] - (mu[pc, mc, 1] - poses[pc, 2])[:, None])
        ci, ki = np.nonzero(
            (np.abs(nu_r) < cfg.coarse_gate_rho_m) & (np.abs(nu_a) < cfg.coarse_gate_alpha_rad)
        )
        if len(ci):
            tp, tm = pc[ci], mc[ci]
            mu_c = state.lm_mu[tp, tm]
            h, g = line_jacobians(mu_c, poses[tp])
            cov_l = (h @ state.lm_cov[tp, tm] @ h.transpose(0, 2, 1)
                     + g @ pose_cov[tp] @ g.transpose(0, 2, 1) + r[ki])
            nu = np.stack((nu_r[ci, ki], nu_a[ci, ki]), -1)
            inv, det = inv2(cov_l)
            d2 = np.einsum("ni,nij,nj->n", nu, inv, nu)
            ll = -0.5 * d2 - 0.5 * np.log(det) - LOG_2PI
            obs_t = along_line(mu_c, to_world(poses, ends)[tp, ki])  # (n, 2)
            gap = np.maximum(obs_t.min(-1) - t_hi[tp, tm], t_lo[tp, tm] - obs_t.max(-1))
            ok = (d2 < cfg.new_landmark_mahal2) & (gap < cfg.overlap_gap_m)
            tp, tm, ki, ll = tp[ok], tm[ok], ki[ok], ll[ok]
            # best landmark per (particle, observation), then best observation per landmark
            order = np.lexsort((-ll, ki, tp))
            first = np.ones(len(order), dtype=bool)
            first[1:] = (tp[order][1:] != tp[order][:-1]) | (ki[order][1:] != ki[order][:-1])
            sel = order[first]
            landmark[tp[sel], ki[sel]] = tm[sel]
            matched[tp[sel], ki[sel]] = True
            order = np.lexsort((-ll[sel], tm[sel], tp[sel]))
            keep = np.ones(len(order), dtype=bool)
            s_tp, s_tm = tp[sel][order], tm[sel][order]
            keep[1:] = (s_tp[1:] != s_tp[:-1]) | (s_tm[1:] != s_tm[:-1])
            dropped = sel[order[~keep]]
            landmark[tp[dropped], ki[dropped]] = -1
            merge = _duplicates(state, tp, tm, ki, landmark)
    use = landmark >= 0
    return Association(landmark, use, ~matched, merge)


def _duplicates(
    state: SlamState, tp: NDArray[np.intp], tm: NDArray[np.intp], ki: NDArray[np.intp],
    landmark: NDArray[np.intp],
) -> NDArray[np.intp]:
    """(particle, keep, absorb) for every other landmark an observation matched besides its
    chosen one, when the two landmarks agree within the gate and the absorbed one is not
    itself being updated this step."""
    best = landmark[tp, ki]
    other = (best >= 0) & (tm != best)
    tp, tm, best = tp[other], tm[other], best[other]
    busy = np.zeros(state.lm_valid.shape, dtype=bool)
    busy[np.nonzero(landmark >= 0)[0], landmark[landmark >= 0]] = True
    free = ~busy[tp, tm]
    tp, tm, best = tp[free], tm[free], best[free]
    d = state.lm_mu[tp, tm] - state.lm_mu[tp, best]
    d[:, 1] = wrap(d[:, 1])
    inv, _ = inv2(state.lm_cov[tp, tm] + state.lm_cov[tp, best])
    same = np.einsum("ni,nij,nj->n", d, inv, d) < state.config.new_landmark_mahal2
    rows = np.column_stack((tp[same], best[same], tm[same]))
    _, first = np.unique(rows[:, [0, 2]], axis=0, return_index=True)
    return rows[np.sort(first)]
