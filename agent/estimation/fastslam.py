"""FastSLAM 2.0 with oriented line landmarks, vectorised over particles.

Each particle carries a pose and one 2-D EKF per wall line. A landmark is an *oriented*
line (rho, alpha) in the world frame: ``x cos(alpha) + y sin(alpha) = rho``, where alpha is
the direction from the observing robot towards the wall, so rho may be negative. Seen from
pose (x, y, theta) it is measured as

    rho_r = rho - x cos(alpha) - y sin(alpha),    alpha_r = alpha - theta,

the same model as the usual rho >= 0 form, minus the sign flip: the two faces of a wall (and
the two walls of a corridor) have opposite alpha and can never be confused, and the model
is smooth. It is linear in the pose, so the FastSLAM 2.0 proposal and the importance weight
are exact Gaussian results (see :func:`slam_update_lines`).

FastSLAM 2.0 rather than 1.0: with laser lines the measurement is far more precise than
odometry, so sampling from the motion model alone wastes most particles.

Odometry front end (``SlamConfig.match``, on by default): each scan is first registered on
the points of the last few processed scans (point-to-line ICP with the odometry as prior). With sparse
scans and Pioneer-grade heading noise (degrees per step) a wrong wall a few degrees off is
otherwise accepted as a match and the map bends; with registered motion the association
gates can be tight. Set ``match=None`` for the plain odometry motion model.

Use: ``state = init_slam(SlamConfig())`` then per scan
``state = slam_update(state, odom_delta, scan, rng)``; read :func:`best_pose`. Updates are
pure: the input state is not modified. The landmarks live in a copy-on-write store shared by
the particles (:mod:`agent.estimation.slam_store`): a scan writes rows only for the landmarks
it sees and the association looks only at landmarks near what is seen, so the cost of a scan
does not grow with the map. Units: m, rad.

This module is the filter's step; its parts sit below it, split along the math: the values
(:mod:`agent.estimation.slam_types`), the line landmark model and its EKFs
(:mod:`agent.estimation.slam_landmarks`), data association
(:mod:`agent.estimation.slam_association`), the pose proposal, weights and resampling
(:mod:`agent.estimation.slam_particles`), the landmark store
(:mod:`agent.estimation.slam_store`) and the array geometry they share
(:mod:`agent.estimation.slam_geometry`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import NDArray

from agent.estimation.scan_lines import LineSet, extract_lines, scan_points
from agent.estimation.scan_match import extend_reference, register_scans, scan_reference
from agent.estimation.slam_association import associate
from agent.estimation.slam_geometry import LOG_2PI, compose, inv2, wrap
from agent.estimation.slam_landmarks import add_landmarks, merge_landmarks, update_landmarks
from agent.estimation.slam_particles import (
    consistent,
    logsumexp,
    low_variance_resample,
    matched_covariance,
    motion_covariance,
    pose_proposal,
    push_history,
    select_particles,
    world_motion_cov,
)
from agent.estimation.slam_store import LandmarkStore, empty_store, writable
from agent.estimation.slam_types import History, LineMap, SlamConfig, SlamState
from agent.types import LaserScan, Pose2


def init_slam(config: SlamConfig | None = None, pose: Pose2 | None = None) -> SlamState:
    """A filter with all particles at ``pose`` (default the origin) and an empty map."""
    cfg = config or SlamConfig()
    p = cfg.n_particles
    start = pose or Pose2(0.0, 0.0, 0.0)
    poses = np.tile([start.x_m, start.y_m, start.theta_rad], (p, 1))
    store = empty_store()
    return SlamState(
        config=cfg, poses=poses, log_w=np.full(p, -math.log(p)), score=np.zeros(p),
        lm_row=np.zeros((p, 0), np.int32), store=store, n_rows=store.n_rows,
        version=store.version, pending=np.zeros(3), step=0, n_eff=float(p),
        resampled=False,
        history=History(poses.copy(), np.arange(p), None) if cfg.keep_trajectory else None,
    )


# ---------------------------------------------------------------- the update


def slam_update(
    state: SlamState, odom_delta: Pose2, scan: LaserScan, rng: np.random.Generator
) -> SlamState:
    """One filter step from an odometry increment (robot frame of the previous call) and a
    scan. Lines are extracted with ``config.lines``; with ``config.match`` set, the
    odometry is first refined by registering the scan on the points of the last processed
    scans, and the motion noise becomes the (much smaller) registration noise."""
    cfg = state.config
    if cfg.match is None:
        return slam_update_lines(state, odom_delta, extract_lines(scan, cfg.lines), rng)
    delta = _pending_delta(state, odom_delta)
    if _skip(state, delta):
        return _skipped(state, delta)
    pts = scan_points(scan, cfg.lines)
    lines = extract_lines(scan, cfg.lines, pts)
    cov_u = motion_covariance(delta, cfg)
    if state.ref is not None:
        refined, info = register_scans(state.ref, pts, delta, cov_u, cfg.match)
        if info is not None:
            # a fixed registration noise: using the scan's information instead (odometry
            # noise along corridors) spreads the particles where lines cannot pull them
            # back, and scored worse on the Intel log
            delta, cov_u = refined, matched_covariance(refined, cfg)
    out = _filter_step(state, delta, cov_u, lines, rng)
    return replace(out, ref=extend_reference(state.ref, scan_reference(pts, cfg.match), delta,
                                             cfg.match))


def slam_update_lines(
    state: SlamState, odom_delta: Pose2, lines: LineSet, rng: np.random.Generator
) -> SlamState:
    """One filter step from an odometry increment and already extracted lines, with the
    odometry motion model (no scan registration)."""
    delta = _pending_delta(state, odom_delta)
    if _skip(state, delta):
        return _skipped(state, delta)
    return _filter_step(state, delta, motion_covariance(delta, state.config), lines, rng)


def _pending_delta(state: SlamState, odom_delta: Pose2) -> NDArray[np.float64]:
    return compose(state.pending, np.array([odom_delta.x_m, odom_delta.y_m, odom_delta.theta_rad]))


def _skip(state: SlamState, delta: NDArray[np.float64]) -> bool:
    """Too little motion since the last processed scan: keep accumulating odometry."""
    cfg = state.config
    return state.step > 0 and (
        math.hypot(delta[0], delta[1]) < cfg.min_update_trans_m
        and abs(delta[2]) < cfg.min_update_rot_rad
    )


def _skipped(state: SlamState, delta: NDArray[np.float64]) -> SlamState:
    return replace(state, pending=delta, history=push_history(
        state, compose(state.poses, delta), np.arange(state.n_particles)))


def _filter_step(
    state: SlamState, delta: NDArray[np.float64], cov_u: NDArray[np.float64],
    lines: LineSet, rng: np.random.Generator,
) -> SlamState:
    """Motion ``delta`` (covariance ``cov_u``, robot frame) then the line update.

    Per particle, with associated observations k (innovation nu_k at the predicted pose,
    Q_k = H Σ Hᵀ + R, pose Jacobian G_k, motion covariance P):
    proposal information Λ = P⁻¹ + Σ G_kᵀ Q_k⁻¹ G_k, mean x̂ + Λ⁻¹ Σ G_kᵀ Q_k⁻¹ nu_k; the
    weight is the exact joint likelihood N(nu; 0, blockdiag(Q) + G P Gᵀ) (via the matrix
    determinant lemma), times a fixed new-landmark likelihood per unmatched observation.
    """
    cfg = state.config
    p = state.n_particles
    pred = compose(state.poses, delta)
    pcov = world_motion_cov(state.poses, cov_u)
    nz = len(lines)
    z = np.column_stack((lines.rho, lines.alpha)) if nz else np.zeros((0, 2))
    r = cfg.fit_cov_scale**2 * lines.cov + np.diag([cfg.sigma_rho_m**2, cfg.sigma_alpha_rad**2])
    # room for this scan's rows (update, merge and new: at most P each per observation);
    # lm_row is this step's own copy, repointed in place below
    store, lm_row = writable(state.store, state.version, state.lm_row, state.n_rows,
                             3 * p * nz, nz)
    state = replace(state, store=store, lm_row=lm_row)
    assoc = associate(state, pred, pcov, z, r, lines.endpoints)

    # FastSLAM 2.0 proposal from the confirmed matches; matches that still disagree with
    # the proposal (clutter, a wrong correspondence) are dropped and the proposal redone
    safe = np.where(assoc.use, assoc.row, 0)
    mu, sig = store.mu[safe], store.cov[safe]  # (P, Z, ...)
    confirmed = assoc.use & (store.hits[safe] >= cfg.min_hits)
    prop = pose_proposal(pred, pcov, mu, sig, z, r, confirmed)
    bad = assoc.use & ~consistent(prop, mu, sig, z, r, cfg.new_landmark_mahal2)
    if (bad & confirmed).any():
        prop = pose_proposal(pred, pcov, mu, sig, z, r, confirmed & ~bad)
        bad = assoc.use & ~consistent(prop, mu, sig, z, r, cfg.new_landmark_mahal2)
    used = assoc.use & ~bad
    weighted = confirmed & ~bad
    assoc = replace(assoc, landmark=np.where(used, assoc.landmark, -1), use=used)
    poses = prop.mean + np.einsum("pij,pj->pi", np.linalg.cholesky(prop.cov),
                                  rng.standard_normal((p, 3)))
    poses[:, 2] = wrap(poses[:, 2])
    _, rdet = inv2(r)
    # an unmatched observation weighs as a match at the gate would, with a typical
    # innovation covariance of new_landmark_cov_scale * R
    ll_new = (-0.5 * cfg.new_landmark_mahal2 - LOG_2PI
              - 0.5 * np.log(rdet * cfg.new_landmark_cov_scale**2))  # (Z,)
    inc = prop.log_lik + (ll_new[None, :] * ~weighted).sum(axis=1)

    update_landmarks(store, lm_row, poses, assoc, z, r, lines.endpoints)
    merge_landmarks(store, lm_row, assoc.merge)
    lm_row = add_landmarks(store, lm_row, poses, assoc, z, r, lines.endpoints, state.step)
    _drop_stale(store, lm_row, state.step - cfg.tentative_steps, cfg.min_hits)
    store.version += 1

    log_w = state.log_w + inc
    log_w -= logsumexp(log_w)
    score = state.score + inc
    score -= score.max()
    n_eff = float(1.0 / np.exp(2.0 * log_w).sum())
    out = replace(state, poses=poses, log_w=log_w, score=score, lm_row=lm_row,
                  n_rows=store.n_rows, version=store.version, pending=np.zeros(3),
                  step=state.step + 1, n_eff=n_eff, resampled=False)
    parents = np.arange(p)
    if n_eff < cfg.resample_fraction * p:
        parents = low_variance_resample(np.exp(log_w), rng)
        out = select_particles(out, parents)
    return replace(out, history=push_history(state, out.poses, parents))


def _drop_stale(store: LandmarkStore, lm_row: NDArray[np.int32], born: int, min_hits: int
                ) -> None:
    """Delete the tentative landmarks created at step ``born`` that were seen fewer than
    ``min_hits`` times: exactly the ones reaching the tentative age now (hits only grow, so
    older ones were decided before). Slots are in creation order, so they are one range."""
    b = store.slot_born[:lm_row.shape[1]]
    lo, hi = np.searchsorted(b, born, side="left"), np.searchsorted(b, born, side="right")
    if hi > lo:
        rows = lm_row[:, lo:hi]
        rows[(rows >= 0) & (store.hits[np.maximum(rows, 0)] < min_hits)] = -1


# ---------------------------------------------------------------- read-out


def best_index(state: SlamState) -> int:
    """The particle with the highest accumulated likelihood."""
    return int(np.argmax(state.score))


def best_pose(state: SlamState) -> Pose2:
    """Pose estimate now: the best particle, plus odometry not yet applied."""
    x = compose(state.poses[best_index(state)], state.pending)
    return Pose2(float(x[0]), float(x[1]), float(x[2]))


def mean_pose(state: SlamState) -> Pose2:
    """Pose estimate now for control: the particles' weighted mean (circular in heading),
    plus odometry not yet applied. The minimum-mean-square estimate of a unimodal cloud; it
    does not jump between particles as the best one (``best_pose``) does from scan to scan,
    and in simulated corridors it had a third of the best particle's error."""
    w = np.exp(state.log_w - state.log_w.max())
    w /= w.sum()
    x, y = w @ state.poses[:, 0], w @ state.poses[:, 1]
    th = math.atan2(float(w @ np.sin(state.poses[:, 2])), float(w @ np.cos(state.poses[:, 2])))
    m = compose(np.array([[x, y, th]]), state.pending)[0]
    return Pose2(float(m[0]), float(m[1]), float(m[2]))


def best_trajectory(state: SlamState) -> NDArray[np.float64]:
    """(T, 3) poses of the best particle's ancestry, one per update call (the first row is
    the start pose). Needs ``keep_trajectory``."""
    if state.history is None:
        raise ValueError("trajectory not kept (SlamConfig.keep_trajectory is False)")
    i = best_index(state)
    rows: list[NDArray[np.float64]] = []
    node: History | None = state.history
    while node is not None:
        rows.append(node.poses[i])
        i = int(node.parents[i])
        node = node.prev
    return np.array(rows[::-1])


def best_map(state: SlamState) -> LineMap:
    """Confirmed landmarks (seen at least ``min_hits`` times) of the best particle."""
    st = state.store
    rows = state.lm_row[best_index(state)]
    rows = rows[rows >= 0]
    rows = rows[st.hits[rows] >= state.config.min_hits]
    return LineMap(st.mu[rows], st.cov[rows], st.ends[rows], st.hits[rows])
