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
pure: the input state is not modified (arrays are copied where they change). Units: m, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from agent.estimation.scan_lines import (
    LineConfig,
    LineSet,
    MatchConfig,
    ScanRef,
    extend_reference,
    extract_lines,
    register_scans,
    scan_points,
    scan_reference,
)
from agent.types import LaserScan, Pose2

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True, slots=True)
class SlamConfig:
    """Filter parameters (m, rad). Odometry noise is a standard deviation per update step
    that grows with the distance and rotation of that step, as for a Pioneer's encoders.
    The line-noise floors and gates were tuned on the Intel log (``sim_agent.benchmarks.slam``)."""

    n_particles: int = 30
    lines: LineConfig = field(default_factory=LineConfig)
    sigma_long_per_m: float = 0.05  # forward error per metre driven
    sigma_lat_per_m: float = 0.02  # sideways slip per metre driven
    sigma_rot_per_rad: float = 0.05  # heading error per radian turned
    sigma_rot_per_m: float = math.radians(2.0)  # heading drift per metre driven (rad/m)
    sigma_trans_floor_m: float = 0.002
    sigma_rot_floor_rad: float = math.radians(0.2)
    match: MatchConfig | None = field(default_factory=MatchConfig)  # None: odometry only
    match_sigma_m: float = 0.01  # noise of a registered motion (it replaces the odometry) ...
    match_sigma_per_m: float = 0.01  # ... per metre driven
    match_sigma_rad: float = math.radians(0.3)
    match_sigma_per_rad: float = 0.01  # ... per radian turned
    fit_cov_scale: float = 1.5  # the TLS covariance is optimistic for short segments
    sigma_rho_m: float = 0.01  # added to each line's fit covariance: wall roughness, clutter
    sigma_alpha_rad: float = math.radians(0.5)
    view_range_m: float = 20.0  # landmarks further from the robot are not candidates
    coarse_gate_rho_m: float = 1.5  # cheap pre-gates before the Mahalanobis test
    coarse_gate_alpha_rad: float = math.radians(25.0)
    new_landmark_mahal2: float = 9.21  # chi² (2 dof, 99 %): above it for all, a new landmark
    new_landmark_cov_scale: float = 4.0
    overlap_gap_m: float = 2.0  # an observed segment must come this close to the landmark's
    min_hits: int = 2  # landmarks seen fewer times than this ...
    tentative_steps: int = 5  # ... this many updates after creation are deleted (clutter)
    min_update_trans_m: float = 0.0  # below both, odometry is accumulated and the scan skipped
    min_update_rot_rad: float = 0.0
    resample_fraction: float = 0.5  # resample when N_eff < fraction * n_particles
    keep_trajectory: bool = True  # keep the per-step ancestry for best_trajectory


@dataclass(frozen=True, slots=True)
class _History:
    """One node of the ancestry list: poses after this call, and each one's parent index
    in the previous node (the resampling map)."""

    poses: NDArray[np.float64]
    parents: NDArray[np.intp]
    prev: _History | None


@dataclass(frozen=True, slots=True)
class SlamState:
    """Particle set. P particles, M landmark slots per particle (``lm_valid`` marks used ones).

    ``poses`` (P, 3) x, y, theta; ``log_w`` (P,) normalised log weights; ``score`` (P,)
    accumulated log likelihood that ranks particles (kept through resampling, as GMapping);
    ``lm_mu`` (P, M, 2) rho, alpha; ``lm_cov`` (P, M, 2, 2); ``lm_ends`` (P, M, 2, 2) segment
    ends in the world, m; ``lm_hits``/``lm_born`` (P, M) observation count and creation step;
    ``pending`` (3,) odometry not yet applied (robot frame); ``step`` processed updates;
    ``history`` the ancestry for :func:`best_trajectory` (about 1 kB per call at 30
    particles; ``keep_trajectory=False`` drops it).
    """

    config: SlamConfig
    poses: NDArray[np.float64]
    log_w: NDArray[np.float64]
    score: NDArray[np.float64]
    lm_mu: NDArray[np.float64]
    lm_cov: NDArray[np.float64]
    lm_ends: NDArray[np.float64]
    lm_hits: NDArray[np.int32]
    lm_born: NDArray[np.int32]
    lm_valid: NDArray[np.bool_]
    n_slots: NDArray[np.intp]
    pending: NDArray[np.float64]
    step: int
    n_eff: float
    resampled: bool
    history: _History | None
    ref: ScanRef | None = None  # points of the last processed scans, for registration

    @property
    def n_particles(self) -> int:
        return len(self.poses)

    def nbytes(self) -> int:
        """Bytes held by the particle arrays (the ancestry list not included)."""
        arrays = (self.poses, self.log_w, self.score, self.lm_mu, self.lm_cov, self.lm_ends,
                  self.lm_hits, self.lm_born, self.lm_valid, self.n_slots)
        return sum(a.nbytes for a in arrays)


@dataclass(frozen=True, slots=True)
class LineMap:
    """The landmarks of one particle: ``mu`` (K, 2), ``cov`` (K, 2, 2), ``ends`` (K, 2, 2)."""

    mu: NDArray[np.float64]
    cov: NDArray[np.float64]
    ends: NDArray[np.float64]
    hits: NDArray[np.int32]


def init_slam(config: SlamConfig | None = None, pose: Pose2 | None = None) -> SlamState:
    """A filter with all particles at ``pose`` (default the origin) and an empty map."""
    cfg = config or SlamConfig()
    p = cfg.n_particles
    start = pose or Pose2(0.0, 0.0, 0.0)
    poses = np.tile([start.x_m, start.y_m, start.theta_rad], (p, 1))
    m = 16
    return SlamState(
        config=cfg, poses=poses, log_w=np.full(p, -math.log(p)), score=np.zeros(p),
        lm_mu=np.zeros((p, m, 2)), lm_cov=np.tile(np.eye(2), (p, m, 1, 1)),
        lm_ends=np.zeros((p, m, 2, 2)), lm_hits=np.zeros((p, m), np.int32),
        lm_born=np.zeros((p, m), np.int32), lm_valid=np.zeros((p, m), bool),
        n_slots=np.zeros(p, np.intp), pending=np.zeros(3), step=0, n_eff=float(p),
        resampled=False,
        history=_History(poses.copy(), np.arange(p), None) if cfg.keep_trajectory else None,
    )


# ---------------------------------------------------------------- geometry and models


def wrap(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def compose(poses: NDArray[np.float64], delta: NDArray[np.float64]) -> NDArray[np.float64]:
    """Poses (..., 3) followed by a motion ``delta`` (..., 3) given in each pose's frame."""
    c, s = np.cos(poses[..., 2]), np.sin(poses[..., 2])
    return np.stack(
        (poses[..., 0] + c * delta[..., 0] - s * delta[..., 1],
         poses[..., 1] + s * delta[..., 0] + c * delta[..., 1],
         wrap(poses[..., 2] + delta[..., 2])), axis=-1,
    )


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


def _world_motion_cov(poses: NDArray[np.float64], cov_u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-particle (P, 3, 3) covariance of x ⊕ (u + e), e ~ N(0, cov_u): rotate by theta."""
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    j = np.zeros((len(poses), 3, 3))
    j[:, 0, 0], j[:, 0, 1], j[:, 1, 0], j[:, 1, 1], j[:, 2, 2] = c, -s, s, c, 1.0
    return j @ cov_u @ j.transpose(0, 2, 1)


def _inv2(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse and determinant of symmetric 2 x 2 matrices (..., 2, 2)."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    inv = np.empty_like(a)
    inv[..., 0, 0] = a[..., 1, 1] / det
    inv[..., 1, 1] = a[..., 0, 0] / det
    inv[..., 0, 1] = -a[..., 0, 1] / det
    inv[..., 1, 0] = -a[..., 1, 0] / det
    return inv, det


def _along(mu: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Position (m) of points ``pts`` (..., n, 2) along lines ``mu`` (..., 2)."""
    a = mu[..., 1][..., None]
    return -pts[..., 0] * np.sin(a) + pts[..., 1] * np.cos(a)


def _on_line(mu: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points (..., n, 2) at positions ``t`` (..., n) along lines ``mu`` (..., 2)."""
    ca, sa = np.cos(mu[..., 1])[..., None], np.sin(mu[..., 1])[..., None]
    rho = mu[..., 0][..., None]
    return np.stack((rho * ca - t * sa, rho * sa + t * ca), axis=-1)


def _to_world(poses: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Robot-frame points ``pts`` (Z, 2, 2) seen from poses (P, 3) -> (P, Z, 2, 2)."""
    c, s = np.cos(poses[:, 2])[:, None, None], np.sin(poses[:, 2])[:, None, None]
    x, y = pts[None, ..., 0], pts[None, ..., 1]
    return np.stack(
        (poses[:, 0, None, None] + c * x - s * y, poses[:, 1, None, None] + s * x + c * y), -1
    )


# ---------------------------------------------------------------- data association


@dataclass(frozen=True, slots=True)
class Association:
    """Per particle and observation: ``landmark`` slot (-1 none), ``use`` (matched and the
    best match of its landmark), ``new`` (no landmark within the gate: create one).
    ``merge`` (n, 3) rows (particle, kept slot, absorbed slot): landmarks that one
    observation matched together and that agree with each other, i.e. duplicates."""

    landmark: NDArray[np.intp]
    use: NDArray[np.bool_]
    new: NDArray[np.bool_]
    merge: NDArray[np.intp]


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
            inv, det = _inv2(cov_l)
            d2 = np.einsum("ni,nij,nj->n", nu, inv, nu)
            ll = -0.5 * d2 - 0.5 * np.log(det) - _LOG_2PI
            obs_t = _along(mu_c, _to_world(poses, ends)[tp, ki])  # (n, 2)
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
    inv, _ = _inv2(state.lm_cov[tp, tm] + state.lm_cov[tp, best])
    same = np.einsum("ni,nij,nj->n", d, inv, d) < state.config.new_landmark_mahal2
    rows = np.column_stack((tp[same], best[same], tm[same]))
    _, first = np.unique(rows[:, [0, 2]], axis=0, return_index=True)
    return rows[np.sort(first)]


# ---------------------------------------------------------------- the update


def slam_update(
    state: SlamState, odom_delta: Pose2, scan: LaserScan, rng: np.random.Generator
) -> SlamState:
    """One filter step from an odometry increment (robot frame of the previous call) and a
    scan. Lines are extracted with ``config.lines``; with ``config.match`` set, the
    odometry is first refined by registering the scan on the points of the last processed
    scans, and the motion noise becomes the (much smaller) registration noise."""
    cfg = state.config
    lines = extract_lines(scan, cfg.lines)
    if cfg.match is None:
        return slam_update_lines(state, odom_delta, lines, rng)
    delta = _pending_delta(state, odom_delta)
    if _skip(state, delta):
        return _skipped(state, delta)
    pts = scan_points(scan, cfg.lines)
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
    return replace(state, pending=delta, history=_push(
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
    pcov = _world_motion_cov(state.poses, cov_u)
    nz = len(lines)
    z = np.column_stack((lines.rho, lines.alpha)) if nz else np.zeros((0, 2))
    r = cfg.fit_cov_scale**2 * lines.cov + np.diag([cfg.sigma_rho_m**2, cfg.sigma_alpha_rad**2])
    assoc = associate(state, pred, pcov, z, r, lines.endpoints)

    # FastSLAM 2.0 proposal from the confirmed matches; matches that still disagree with
    # the proposal (clutter, a wrong correspondence) are dropped and the proposal redone
    rows = np.arange(p)[:, None]
    safe = np.where(assoc.use, assoc.landmark, 0)
    mu, sig = state.lm_mu[rows, safe], state.lm_cov[rows, safe]  # (P, Z, ...)
    confirmed = assoc.use & (state.lm_hits[rows, safe] >= cfg.min_hits)
    prop = pose_proposal(pred, pcov, mu, sig, z, r, confirmed)
    bad = assoc.use & ~_consistent(prop, mu, sig, z, r, cfg.new_landmark_mahal2)
    if (bad & confirmed).any():
        prop = pose_proposal(pred, pcov, mu, sig, z, r, confirmed & ~bad)
        bad = assoc.use & ~_consistent(prop, mu, sig, z, r, cfg.new_landmark_mahal2)
    used = assoc.use & ~bad
    weighted = confirmed & ~bad
    assoc = replace(assoc, landmark=np.where(used, assoc.landmark, -1), use=used)
    poses = prop.mean + np.einsum("pij,pj->pi", np.linalg.cholesky(prop.cov),
                                  rng.standard_normal((p, 3)))
    poses[:, 2] = wrap(poses[:, 2])
    _, rdet = _inv2(r)
    # an unmatched observation weighs as a match at the gate would, with a typical
    # innovation covariance of new_landmark_cov_scale * R
    ll_new = (-0.5 * cfg.new_landmark_mahal2 - _LOG_2PI
              - 0.5 * np.log(rdet * cfg.new_landmark_cov_scale**2))  # (Z,)
    inc = prop.log_lik + (ll_new[None, :] * ~weighted).sum(axis=1)

    out = _update_landmarks(state, poses, assoc, z, r, lines.endpoints)
    out = _add_landmarks(out, poses, assoc, z, r, lines.endpoints)
    out = _merge_landmarks(out, assoc.merge)
    stale = (out.lm_hits < cfg.min_hits) & (state.step - out.lm_born >= cfg.tentative_steps)
    valid = out.lm_valid & ~stale

    log_w = state.log_w + inc
    log_w -= _logsumexp(log_w)
    score = state.score + inc
    score -= score.max()
    n_eff = float(1.0 / np.exp(2.0 * log_w).sum())
    out = replace(out, poses=poses, log_w=log_w, score=score, lm_valid=valid,
                  pending=np.zeros(3), step=state.step + 1, n_eff=n_eff, resampled=False)
    parents = np.arange(p)
    if n_eff < cfg.resample_fraction * p:
        parents = low_variance_resample(np.exp(log_w), rng)
        out = _select(out, parents)
    return replace(out, history=_push(state, out.poses, parents))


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
    h, g = line_jacobians(mu, pred[:, None, :])
    qinv, qdet = _inv2(h @ sig @ h.transpose(0, 1, 3, 2) + r[None])
    w = mask.astype(np.float64)
    qinv = qinv * w[..., None, None]
    zhat = predict_line(mu, pred[:, None, :])
    nu = np.stack((z[None, :, 0] - zhat[..., 0], wrap(z[None, :, 1] - zhat[..., 1])), -1)
    nu = nu * w[..., None]
    gtq = g.transpose(0, 1, 3, 2) @ qinv  # (P, Z, 3, 2)
    lam = np.linalg.inv(pcov) + (gtq @ g).sum(axis=1)
    b = np.einsum("pzij,pzj->pi", gtq, nu)
    cov = np.linalg.inv(lam)
    cov = 0.5 * (cov + cov.transpose(0, 2, 1))
    shift = np.einsum("pij,pj->pi", cov, b)
    mean = pred + shift
    mean[:, 2] = wrap(mean[:, 2])
    maha = np.einsum("pzi,pzij,pzj->p", nu, qinv, nu) - np.einsum("pi,pi->p", b, shift)
    logdet = ((np.log(qdet) + 2.0 * _LOG_2PI) * w).sum(axis=1)
    logdet += np.linalg.slogdet(pcov)[1] + np.linalg.slogdet(lam)[1]
    return Proposal(mean, cov, -0.5 * (maha + logdet))


def _consistent(
    prop: Proposal, mu: NDArray[np.float64], sig: NDArray[np.float64],
    z: NDArray[np.float64], r: NDArray[np.float64], gate: float,
) -> NDArray[np.bool_]:
    """(P, Z): does each observation agree with its landmark at the proposal (within
    ``gate``, Mahalanobis² under H Σ Hᵀ + G Σx Gᵀ + R)?"""
    h, g = line_jacobians(mu, prop.mean[:, None, :])
    cov = (h @ sig @ h.transpose(0, 1, 3, 2) + r[None]
           + g @ prop.cov[:, None] @ g.transpose(0, 1, 3, 2))
    zhat = predict_line(mu, prop.mean[:, None, :])
    nu = np.stack((z[None, :, 0] - zhat[..., 0], wrap(z[None, :, 1] - zhat[..., 1])), -1)
    inv, _ = _inv2(cov)
    return np.einsum("pzi,pzij,pzj->pz", nu, inv, nu) < gate


def _push(state: SlamState, poses: NDArray[np.float64], parents: NDArray[np.intp]) -> _History | None:
    if not state.config.keep_trajectory:
        return None
    return _History(poses, parents, state.history)


def _logsumexp(a: NDArray[np.float64]) -> float:
    top = float(a.max())
    return top + math.log(float(np.exp(a - top).sum()))


def _update_landmarks(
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
    qinv, _ = _inv2(h @ sig @ ht + r[ki])
    k = sig @ ht @ qinv
    mu_new = mu + np.einsum("nij,nj->ni", k, nu)
    mu_new[:, 1] = wrap(mu_new[:, 1])
    ikh = np.eye(2) - k @ h
    sig_new = ikh @ sig @ ikh.transpose(0, 2, 1) + k @ r[ki] @ k.transpose(0, 2, 1)
    obs = _to_world(poses, ends)[pi, ki]  # (n, 2, 2)
    t = np.concatenate((_along(mu_new, state.lm_ends[pi, mi]), _along(mu_new, obs)), axis=1)
    ends_new = _on_line(mu_new, np.stack((t.min(1), t.max(1)), 1))
    lm_mu, lm_cov, lm_ends = state.lm_mu.copy(), state.lm_cov.copy(), state.lm_ends.copy()
    lm_hits = state.lm_hits.copy()
    lm_mu[pi, mi], lm_cov[pi, mi], lm_ends[pi, mi] = mu_new, sig_new, ends_new
    lm_hits[pi, mi] += 1
    return replace(state, lm_mu=lm_mu, lm_cov=lm_cov, lm_ends=lm_ends, lm_hits=lm_hits)


def _add_landmarks(
    state: SlamState, poses: NDArray[np.float64], assoc: Association,
    z: NDArray[np.float64], r: NDArray[np.float64], ends: NDArray[np.float64],
) -> SlamState:
    """Start an EKF for every unmatched observation: mean from the inverse model at the
    sampled pose, covariance H⁻¹ R H⁻ᵀ (the pose is given in FastSLAM)."""
    pi, ki = np.nonzero(assoc.new)
    if len(pi) == 0:
        return state
    count = np.bincount(pi, minlength=state.n_particles)
    state = _reserve(state, count)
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
    lm_ends[pi, slot] = _to_world(poses, ends)[pi, ki]
    lm_hits[pi, slot], lm_born[pi, slot], lm_valid[pi, slot] = 1, state.step, True
    return replace(state, lm_mu=lm_mu, lm_cov=lm_cov, lm_ends=lm_ends, lm_hits=lm_hits,
                   lm_born=lm_born, lm_valid=lm_valid, n_slots=state.n_slots + count)


def _merge_landmarks(state: SlamState, merge: NDArray[np.intp]) -> SlamState:
    """Delete absorbed duplicates; the kept landmark inherits their extent and hits."""
    if len(merge) == 0:
        return state
    pi, keep, gone = merge.T
    mu = state.lm_mu[pi, keep]
    t = np.concatenate(
        (_along(mu, state.lm_ends[pi, keep]), _along(mu, state.lm_ends[pi, gone])), axis=1)
    lm_ends, lm_hits, lm_valid = state.lm_ends.copy(), state.lm_hits.copy(), state.lm_valid.copy()
    lm_ends[pi, keep] = _on_line(mu, np.stack((t.min(1), t.max(1)), 1))
    np.add.at(lm_hits, (pi, keep), state.lm_hits[pi, gone])
    lm_valid[pi, gone] = False
    return replace(state, lm_ends=lm_ends, lm_hits=lm_hits, lm_valid=lm_valid)


def _reserve(state: SlamState, count: NDArray[np.intp]) -> SlamState:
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

    def take(a: NDArray[np.generic]) -> NDArray[np.generic]:
        a = a[rows, order]
        return np.pad(a, [(0, 0), (0, grow)] + [(0, 0)] * (a.ndim - 2)) if grow else a

    cov = take(state.lm_cov)
    cov[:, cap:] = np.eye(2)
    return replace(
        state, lm_mu=take(state.lm_mu), lm_cov=cov, lm_ends=take(state.lm_ends),
        lm_hits=take(state.lm_hits), lm_born=take(state.lm_born),
        lm_valid=take(state.lm_valid), n_slots=n_valid,
    )


def low_variance_resample(weights: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.intp]:
    """Systematic (low-variance) resampling: indices of the survivors, one draw of rng."""
    n = len(weights)
    c = np.cumsum(weights / weights.sum())
    c[-1] = 1.0
    u = (rng.random() + np.arange(n)) / n
    return np.searchsorted(c, u, side="right").astype(np.intp)


def _select(state: SlamState, idx: NDArray[np.intp]) -> SlamState:
    """The particle set made of copies of particles ``idx``, with uniform weights."""
    n = len(idx)
    return replace(
        state, poses=state.poses[idx], log_w=np.full(n, -math.log(n)), score=state.score[idx],
        lm_mu=state.lm_mu[idx], lm_cov=state.lm_cov[idx], lm_ends=state.lm_ends[idx],
        lm_hits=state.lm_hits[idx], lm_born=state.lm_born[idx], lm_valid=state.lm_valid[idx],
        n_slots=state.n_slots[idx], resampled=True,
    )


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
    node: _History | None = state.history
    while node is not None:
        rows.append(node.poses[i])
        i = int(node.parents[i])
        node = node.prev
    return np.array(rows[::-1])


def best_map(state: SlamState) -> LineMap:
    """Confirmed landmarks (seen at least ``min_hits`` times) of the best particle."""
    i = best_index(state)
    keep = state.lm_valid[i] & (state.lm_hits[i] >= state.config.min_hits)
    return LineMap(state.lm_mu[i, keep], state.lm_cov[i, keep], state.lm_ends[i, keep],
                   state.lm_hits[i, keep])
