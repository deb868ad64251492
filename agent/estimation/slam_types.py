"""The values the FastSLAM filter passes around: its parameters, the particle set, one
particle's line map and the result of data association.

:class:`SlamState` holds every particle's pose and line landmarks as arrays (particles first),
so that the models in :mod:`agent.estimation.slam_landmarks`,
:mod:`agent.estimation.slam_association` and :mod:`agent.estimation.slam_particles` work on
all particles at once. States are frozen; updates return new ones. Units: m, rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent.estimation.scan_lines import LineConfig
from agent.estimation.scan_match import MatchConfig, ScanRef
from agent.estimation.slam_store import LandmarkStore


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
    # extent along its line; and their boxes this close (m), which lets the association look
    # only at landmarks near what is seen (matches passing the other gates are far closer)
    near_margin_m: float = 3.5
    min_hits: int = 2  # landmarks seen fewer times than this ...
    tentative_steps: int = 5  # ... this many updates after creation are deleted (clutter)
    min_update_trans_m: float = 0.0  # below both, odometry is accumulated and the scan skipped
    min_update_rot_rad: float = 0.0
    resample_fraction: float = 0.5  # resample when N_eff < fraction * n_particles
    keep_trajectory: bool = True  # keep the per-step ancestry for best_trajectory


@dataclass(frozen=True, slots=True)
class History:
    """One node of the ancestry list: poses after this call, and each one's parent index
    in the previous node (the resampling map)."""

    poses: NDArray[np.float64]
    parents: NDArray[np.intp]
    prev: History | None


@dataclass(frozen=True, slots=True)
class SlamState:
    """Particle set. P particles, S landmark slots (see :mod:`agent.estimation.slam_store`).

    ``poses`` (P, 3) x, y, theta; ``log_w`` (P,) normalised log weights; ``score`` (P,)
    accumulated log likelihood that ranks particles (kept through resampling, as GMapping);
    ``lm_row`` (P, S) each particle's row of ``store`` per slot (-1: none); ``n_rows`` and
    ``version`` this state's view of the shared store; ``pending`` (3,) odometry not yet
    applied (robot frame); ``step`` processed updates; ``history`` the ancestry for
    :func:`~agent.estimation.fastslam.best_trajectory` (about 1 kB per call at 30 particles;
    ``keep_trajectory=False`` drops it). The ``lm_*`` properties gather dense (P, S, ...)
    views of the landmarks (for inspection; the filter reads rows).
    """

    config: SlamConfig
    poses: NDArray[np.float64]
    log_w: NDArray[np.float64]
    score: NDArray[np.float64]
    lm_row: NDArray[np.int32]
    store: LandmarkStore
    n_rows: int
    version: int
    pending: NDArray[np.float64]
    step: int
    n_eff: float
    resampled: bool
    history: History | None
    ref: ScanRef | None = None  # points of the last processed scans, for registration

    @property
    def n_particles(self) -> int:
        return len(self.poses)

    @property
    def lm_valid(self) -> NDArray[np.bool_]:
        """(P, S) which slots hold a landmark in each particle."""
        return self.lm_row >= 0

    @property
    def lm_mu(self) -> NDArray[np.float64]:
        """(P, S, 2) rho, alpha (zeros where no landmark)."""
        return self.store.mu[np.maximum(self.lm_row, 0)]

    @property
    def lm_cov(self) -> NDArray[np.float64]:
        """(P, S, 2, 2) covariances of (rho, alpha)."""
        return self.store.cov[np.maximum(self.lm_row, 0)]

    @property
    def lm_ends(self) -> NDArray[np.float64]:
        """(P, S, 2, 2) segment ends in the world, m."""
        return self.store.ends[np.maximum(self.lm_row, 0)]

    @property
    def lm_hits(self) -> NDArray[np.int32]:
        """(P, S) observation counts (0 where no landmark)."""
        return self.store.hits[np.maximum(self.lm_row, 0)]

    def nbytes(self) -> int:
        """Bytes held by the particle arrays and the landmark rows and slots this state sees
        (capacity not counted; the ancestry list not included)."""
        st, n, s = self.store, self.n_rows, self.lm_row.shape[1]
        arrays = (self.poses, self.log_w, self.score, self.lm_row, st.mu[:n], st.cov[:n],
                  st.ends[:n], st.hits[:n], st.slot_box[:s], st.slot_born[:s])
        return sum(a.nbytes for a in arrays)


@dataclass(frozen=True, slots=True)
class LineMap:
    """The landmarks of one particle: ``mu`` (K, 2), ``cov`` (K, 2, 2), ``ends`` (K, 2, 2)."""

    mu: NDArray[np.float64]
    cov: NDArray[np.float64]
    ends: NDArray[np.float64]
    hits: NDArray[np.int32]


@dataclass(frozen=True, slots=True)
class Association:
    """Per particle and observation: ``landmark`` slot (-1 none), ``use`` (matched and the
    best match of its landmark), ``new`` (no landmark within the gate: create one);
    ``row`` (P, Z) the store row of ``landmark`` (0, the dummy, where none).
    ``merge`` (n, 3) rows (particle, kept slot, absorbed slot): landmarks that one
    observation matched together and that agree with each other, i.e. duplicates."""

    landmark: NDArray[np.intp]
    row: NDArray[np.intp]
    use: NDArray[np.bool_]
    new: NDArray[np.bool_]
    merge: NDArray[np.intp]
