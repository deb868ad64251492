"""The tracker's values: measurements, tracks, the track set and the tuning constants.

A track's state is constant-velocity (x, y, vx, vy) in metres and m/s in the team frame, with
its 4x4 covariance. The paper's evader state x^e = [q, v, ω] (eq. 3) maps onto it: q's
position is (x, y), the unicycle's (eq. 2) heading and speed are those of (vx, vy)
(:attr:`Track.heading_rad`, :attr:`Track.speed_mps`); ω is not estimated (ours: a turn rate
is not observable from a few noisy laser centroids, and a white-acceleration model already
lets the velocity turn).

Values are frozen and replaced, never mutated; covariances are tuples (row-major) so that a
track is hashable and cannot be changed through an array view.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
from numpy.typing import NDArray

from agent.types import Point

Cov2 = tuple[float, float, float, float]  # a 2x2 covariance (m^2), row-major
Vec4 = tuple[float, float, float, float]


class MeasurementKind(StrEnum):
    """Which sensor a measurement came from."""

    LASER = "laser"  # a moving-object cluster of the laser (no identity)
    MARKER = "marker"  # the camera's evader marker, ranged by the laser (identity: the evader)


class TrackStatus(StrEnum):
    """A track's standing in the M-of-N confirmation logic."""

    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"


@dataclass(frozen=True, slots=True)
class Measurement:
    """A position measurement (team frame, m) with its 2x2 covariance (m^2, row-major).

    ``confidence`` in [0, 1] is the marker detector's; laser measurements carry 1.
    """

    stamp_s: float
    position: Point
    covariance: Cov2
    kind: MeasurementKind = MeasurementKind.LASER
    confidence: float = 1.0


@dataclass(frozen=True, slots=True)
class Track:
    """One tracked moving object.

    ``score`` is the log-likelihood ratio that the track is a real object rather than clutter
    (the sequential track score; 0 at birth), ``hits`` the scans that detected it (the birth
    included), ``misses`` the consecutive visible laser scans without a detection (only a
    laser scan can miss: people carry no marker). ``evader_llr`` is the log-likelihood ratio,
    from the marker sightings, that this object is the evader rather than anything else
    (0: no evidence either way).
    """

    tid: int
    mean: Vec4
    covariance: tuple[float, ...]  # 16 floats, row-major 4x4
    stamp_s: float
    status: TrackStatus = TrackStatus.TENTATIVE
    hits: int = 1
    score: float = 0.0
    misses: int = 0
    born_s: float = 0.0
    last_hit_s: float = 0.0
    evader_llr: float = 0.0
    marker_hits: int = 0
    last_marker_s: float = -math.inf
    born_at: Point = (math.nan, math.nan)  # where the track started (m): has it moved since?

    @property
    def confirmed(self) -> bool:
        return self.status is TrackStatus.CONFIRMED

    @property
    def position(self) -> Point:
        return self.mean[0], self.mean[1]

    @property
    def velocity(self) -> Point:
        return self.mean[2], self.mean[3]

    @property
    def speed_mps(self) -> float:
        return math.hypot(self.mean[2], self.mean[3])

    @property
    def heading_rad(self) -> float:
        """The unicycle heading (eq. 2's θ) implied by the velocity (0 when standing)."""
        return math.atan2(self.mean[3], self.mean[2])

    @property
    def position_covariance(self) -> Cov2:
        c = self.covariance
        return c[0], c[1], c[4], c[5]

    @property
    def position_sigma_m(self) -> float:
        """The larger standard deviation of the position (m): the major axis of its ellipse."""
        a, b, _, d = self.position_covariance
        return math.sqrt(max(0.5 * (a + d) + math.sqrt(0.25 * (a - d) ** 2 + b * b), 0.0))

    def mean_array(self) -> NDArray[np.float64]:
        return np.array(self.mean, dtype=np.float64)

    def covariance_array(self) -> NDArray[np.float64]:
        return np.array(self.covariance, dtype=np.float64).reshape(4, 4)


@dataclass(frozen=True, slots=True)
class Tracks:
    """All tracks (in tid order), the next tid to give, and which track is the evader."""

    tracks: tuple[Track, ...] = ()
    next_id: int = 1
    evader_id: int | None = None
    stamp_s: float = -math.inf

    def get(self, tid: int) -> Track | None:
        for t in self.tracks:
            if t.tid == tid:
                return t
        return None

    @property
    def confirmed(self) -> tuple[Track, ...]:
        return tuple(t for t in self.tracks if t.confirmed)


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """Tuning of the tracker (SI units); each constant says why it has its value."""

    accel_sigma_mps2: float = 0.5  # white acceleration: walkers and robots change pace over ~1 s
    gate_probability: float = 0.99  # χ² (2 dof) gate 9.21: a wider gate costs little with clusters
    laser_p_detect: float = 0.9  # a visible walker yields a cluster in most scans
    marker_p_detect: float = 0.5  # the camera finds a visible marker about every other frame
    marker_false_rate: float = 0.02  # a non-evader in view yields a sure marker detection this rarely
    marker_min_confidence: float = 0.5  # the project's min_detection_confidence: less is noise
    laser_clutter_per_m2: float = 0.02  # spurious moving-object clusters (chair legs, glass), per m^2
    marker_clutter_per_m2: float = 0.005  # marker detections on no object at all, per m^2
    confirm_score: float = 9.0  # track score confirming a track: two close detections after birth
    confirm_hits: int = 3  # and at least this many detections (the birth included)
    # and it moved this far from where it was born, or a marker saw it: what never moves is
    # structure the map lacks yet (a wall piece, a door jamb), not a walker (ours)
    confirm_moved_m: float = 0.3
    tentative_delete_score: float = -3.0  # a tentative track this far below its birth is clutter
    tentative_max_age_s: float = 3.0  # a tentative track not confirmed by then is dropped
    max_score: float = 50.0  # the score saturates: an old track can still be overturned
    max_misses: int = 5  # consecutive visible laser misses delete a confirmed track (1 s at 5 Hz)
    max_position_sigma_m: float = 1.0  # beyond, a track says little of where its body is
    evader_max_position_sigma_m: float = 2.5  # the evader is kept longer: the marker re-finds it
    max_speed_mps: float = 1.5  # fastest walker or robot: a new track's velocity σ is half of it
    init_max_explained: float = 0.5  # a measurement less associated than this starts a track
    merge_distance_m: float = 0.35  # two tracks this near are one body (bodies are >= 0.4 m apart)
    max_tracks: int = 40  # no initiation beyond: bounds the cost of a cluttered scene
    max_cluster_tracks: int = 8  # a larger gate cluster falls back to per-track PDA
    evader_llr_threshold: float = 3.0  # about one sure marker hit makes a confirmed track the evader
    evader_llr_min: float = -6.0  # clamps: evidence can always be overturned by a few frames
    evader_llr_max: float = 10.0
    evader_switch_margin: float = 1.0  # another track must beat the evader by this to take over
    marker_prior: float = 0.2  # floor of P(evader) in a marker's association: any track can be it
    body_radius_m: float = 0.3  # largest body radius: angular window of the visibility test
    occlusion_margin_m: float = 0.25  # a return this much in front of a body's surface hides it
    visible_core: float = 0.6  # share of a body's angular half-width whose beams decide visibility
    visible_clear: float = 0.5  # share of those beams that must pass for the body to be seen
    miss_visibility: float = 0.8  # a track less visible than this (occluded, at an edge) cannot miss
    view_edge_rad: float = math.radians(3.0)  # a body this near a view's edge counts as unseen
    min_init_range_m: float = 0.15  # no track from a return on the scanner itself

    def __post_init__(self) -> None:
        if not 0.0 < self.gate_probability < 1.0:
            raise ValueError("gate_probability must be in (0, 1)")
        if not 0.0 < self.laser_p_detect <= 1.0:
            raise ValueError("laser_p_detect must be in (0, 1]")
        if not 0.0 < self.marker_p_detect < 1.0:  # a miss must stay possible (its LLR is finite)
            raise ValueError("marker_p_detect must be in (0, 1)")
        if not 0.0 < self.marker_false_rate < self.marker_p_detect:
            raise ValueError("marker_false_rate must be in (0, marker_p_detect)")
        if self.laser_clutter_per_m2 <= 0.0 or self.marker_clutter_per_m2 <= 0.0:
            raise ValueError("clutter densities must be positive")
        if self.confirm_hits < 1 or self.max_misses < 1:
            raise ValueError("confirm_hits and max_misses must be at least 1")

    @property
    def gate_chi2(self) -> float:
        """The χ² 2-dof quantile of the gate probability: -2 ln(1 - P_G)."""
        return -2.0 * math.log1p(-self.gate_probability)

    @property
    def init_velocity_sigma_mps(self) -> float:
        return 0.5 * self.max_speed_mps

    @property
    def marker_hit_llr(self) -> float:
        return math.log(self.marker_p_detect / self.marker_false_rate)
