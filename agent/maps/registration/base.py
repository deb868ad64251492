"""Types shared by the registration methods: the rigid transform, the configuration, the result,
and a grid reduced to what registration looks at (occupied and free masks over the cropped box
of known cells, with their metric placement).

Frames: a :class:`Transform2` maps a point of frame B to frame A, ``p_A = R(theta) p_B + (x, y)``.
Grid cells follow :mod:`agent.maps.grid`: ``[row, col]``, row 0 at ``origin_y_m``, cell centre
``origin + (index + 0.5) * resolution``. Image coordinates are (u = col, v = row) with no flip,
so a rotation of the plane is the same rotation of the image.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.estimation.occupancy import LogOddsGrid


@dataclass(frozen=True, slots=True)
class Transform2:
    """Maps a point in frame B to frame A: ``p_A = R(theta) p_B + (x, y)``."""

    x_m: float
    y_m: float
    theta_rad: float

    def apply(self, x_m: NDArray[np.float64], y_m: NDArray[np.float64]
              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        return c * x - s * y + self.x_m, s * x + c * y + self.y_m

    def compose(self, other: Transform2) -> Transform2:
        """``self ∘ other``: first ``other`` (C -> B), then ``self`` (B -> A)."""
        x, y = self.apply(np.array(other.x_m), np.array(other.y_m))
        return Transform2(float(x), float(y), wrap(self.theta_rad + other.theta_rad))

    def inverse(self) -> Transform2:
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        return Transform2(-(c * self.x_m + s * self.y_m), s * self.x_m - c * self.y_m,
                          wrap(-self.theta_rad))

    def matrix(self) -> NDArray[np.float64]:
        """The 2 x 3 matrix ``[R | t]``."""
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        return np.array([[c, -s, self.x_m], [s, c, self.y_m]])


def wrap(a: float) -> float:
    """An angle in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def transform_error(est: Transform2, truth: Transform2, x_m: float, y_m: float) -> tuple[float, float]:
    """(m, rad) error of ``est`` against ``truth``: the displacement of the point (x_m, y_m) of
    frame B (the centre of B's known cells, so the figure does not grow with how far B's frame
    origin lies from its map) and the absolute heading difference."""
    ex, ey = est.apply(np.array(x_m), np.array(y_m))
    tx, ty = truth.apply(np.array(x_m), np.array(y_m))
    return float(math.hypot(float(ex - tx), float(ey - ty))), abs(wrap(est.theta_rad - truth.theta_rad))


class Method(enum.Enum):
    FEATURES = "features"  # m-explore's baseline: OpenCV features, RANSAC, confidence threshold
    OURS = "spectrum"  # wall-orientation spectrum, FFT correlation, correlative refinement


class Detector(enum.Enum):
    AKAZE = "akaze"  # m-explore's default; absent from OpenCV >= 5 without the contrib modules
    ORB = "orb"  # binary like AKAZE, and in every OpenCV build
    SIFT = "sift"


@dataclass(frozen=True, slots=True)
class RegistrationConfig:
    """Every constant of both methods and of the shared verification."""

    occupied_above: float = 0.5  # log-odds thresholds of the mapper's trinary export
    free_below: float = -0.3
    clear_below: float = -1.1  # "clearly free" (three net beam passes): only this counts against
    # a wall; a wall seen at a grazing angle is crossed by the beams that hit it and often ends
    # barely free (one or two passes) in one map and occupied in the other
    min_known_cells: int = 2000  # 5 m^2 at 0.05 m: less is no map to register
    min_occupied_cells: int = 150  # ~7 m of wall: less carries no shape
    # verification (shared)
    wall_tolerance_m: float = 0.1  # two walls within this agree (two cells: mapping noise)
    # the four thresholds below were set for zero false accepts on calibration pairs (seeds 1
    # and 2 of the benchmark), the area bar raised after seed 0; docs/benchmarks/map_registration.md
    min_overlap_cells: int = 15000  # 37.5 m^2 known by both: repeated offices alias below that
    min_overlap_walls: int = 300  # wall cells of both maps in the overlap (~7 m of wall each)
    min_wall_agreement: float = 0.7  # fraction of overlapping walls that meet a wall of the other map
    max_conflict: float = 0.12  # fraction of overlapping walls on the other's clear free space
    # features (m-explore's baseline)
    detector: Detector = Detector.ORB  # AKAZE where OpenCV has it (see Detector)
    max_features: int = 2000  # ORB / SIFT keypoints per image (AKAZE has no cap)
    match_conf: float = 0.3  # OpenCV BestOf2NearestMatcher: keep m0 < (1 - conf) * m1
    ransac_reproj_px: float = 3.0  # OpenCV's default for estimateAffinePartial2D
    # m-explore's estimation_confidence default is 1.0; its users lower it to 0.3-0.5, and the
    # verification catches most of what a low threshold lets through: 0.5, the lowest with no
    # false accept on the benchmark (a corridor alias at 0.499), benchmarked beside 1.0
    confidence_threshold: float = 0.5
    max_scale_error: float = 0.1  # same resolution: a partial affine far from scale 1 is wrong
    # ours
    coarse_res_m: float = 0.2  # FFT search resolution: 16x fewer cells than the map
    orientation_bins: int = 360  # 0.5 deg bins of wall direction modulo 180 deg
    rotation_peaks: int = 3  # orientation-spectrum peaks tried (each at +0, 90, 180, 270 deg)
    rotation_peak_frac: float = 0.5  # a peak below this fraction of the best is not tried
    rotation_spread_deg: float = 1.0  # rotations tried about each peak: bent real walls blur it
    rotation_step_deg: float = 1.0  # 1 deg moves a point 10 m out by 0.17 m, within a coarse cell
    translation_peaks: int = 4  # correlation peaks kept per rotation
    candidates: int = 8  # distinct coarse hypotheses refined: corridors alias along their length
    coarse_free_penalty: float = 0.5  # coarse score: weight of walls on (deep) free space
    free_penalty: float = 1.0  # fine score: weight of walls on free space against walls on walls
    refine_sigma_m: float = 0.1  # likelihood-field width of the fine search
    refine_points: int = 1500  # wall / free cells sampled from B for the fine search
    # a distinct second hypothesis that verifies makes the pair ambiguous (a symmetric or
    # periodic building) when its search score is nearly as high, or at least half as high
    # with a verification score nearly as good: in a periodic corridor the alias can overlap
    # more than the truth, but it is never as clean (truths ~0.95, verified aliases ~0.8)
    ambiguity_ratio: float = 0.85
    alias_ratio: float = 0.5
    alias_score_margin: float = 0.05
    distinct_m: float = 0.5  # hypotheses farther apart than this, or
    distinct_rad: float = math.radians(5.0)  # this, are different answers


@dataclass(frozen=True, slots=True)
class Registration:
    """The verified result of registering B into A."""

    transform: Transform2 | None  # None: no accepted transform
    score: float  # the verification score in [0, 1]
    overlap_cells: int
    accepted: bool
    reason: str  # "accepted", or why not ("too little overlap", "inconsistent", ...)


@dataclass(frozen=True, slots=True)
class Prepared:
    """A grid cropped to its known cells: masks, placement and derived fields (read-only)."""

    occ: NDArray[np.bool_]
    free: NDArray[np.bool_]
    clear: NDArray[np.bool_]  # clearly free cells (a subset of ``free``)
    resolution_m: float
    origin_x_m: float  # metric corner of cell (0, 0) of the crop
    origin_y_m: float
    wall_dist_m: NDArray[np.float32]  # distance to the nearest occupied cell

    @property
    def known(self) -> NDArray[np.bool_]:
        return self.occ | self.free

    def cell_xy(self, rows: NDArray[np.int64], cols: NDArray[np.int64]
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Metric centres of cells."""
        r = self.resolution_m
        x = self.origin_x_m + (cols.astype(np.float64) + 0.5) * r
        y = self.origin_y_m + (rows.astype(np.float64) + 0.5) * r
        return x, y

    def centroid(self) -> tuple[float, float]:
        """Centre (m) of the known cells (the origin when there are none)."""
        rows, cols = np.nonzero(self.known)
        if not len(rows):
            return self.origin_x_m, self.origin_y_m
        x, y = self.cell_xy(rows, cols)
        return float(x.mean()), float(y.mean())


def prepare(grid: LogOddsGrid, config: RegistrationConfig, margin_cells: int = 2) -> Prepared:
    """Masks of ``grid`` cropped to the bounding box of its known cells (plus a margin)."""
    import cv2  # local: keeps the types importable without OpenCV's start-up cost

    lo = grid.logodds
    occ = lo > config.occupied_above
    free = lo < config.free_below
    rows = np.flatnonzero((occ | free).any(axis=1))
    cols = np.flatnonzero((occ | free).any(axis=0))
    if not len(rows):
        empty = np.zeros((1, 1), dtype=bool)
        return Prepared(empty, empty, empty, grid.resolution_m, grid.origin_x_m, grid.origin_y_m,
                        np.full((1, 1), np.inf, dtype=np.float32))
    r0, r1 = max(0, rows[0] - margin_cells), min(lo.shape[0], rows[-1] + 1 + margin_cells)
    c0, c1 = max(0, cols[0] - margin_cells), min(lo.shape[1], cols[-1] + 1 + margin_cells)
    occ = np.ascontiguousarray(occ[r0:r1, c0:c1])
    free = np.ascontiguousarray(free[r0:r1, c0:c1])
    clear = np.ascontiguousarray(lo[r0:r1, c0:c1] < config.clear_below)
    if occ.any():
        dist = cv2.distanceTransform((~occ).astype(np.uint8), cv2.DIST_L2, 5) * grid.resolution_m
    else:
        dist = np.full(occ.shape, np.inf, dtype=np.float32)
    for a in (occ, free, clear, dist):
        a.flags.writeable = False
    return Prepared(occ, free, clear, grid.resolution_m, grid.origin_x_m + c0 * grid.resolution_m,
                    grid.origin_y_m + r0 * grid.resolution_m, dist)


def cell_warp(a: Prepared, b: Prepared, t: Transform2) -> NDArray[np.float64]:
    """The 2 x 3 matrix taking B's (col, row) image coordinates to A's, for cv2.warpAffine."""
    ra, rb = a.resolution_m, b.resolution_m
    # cell centre u of B -> metric p_B = o_B + (u + 0.5) rb -> p_A = R p_B + t -> u_A = p_A/ra - o_A/ra - 0.5
    m = t.matrix()
    rot = m[:, :2] * (rb / ra)
    pb0 = np.array([b.origin_x_m + 0.5 * rb, b.origin_y_m + 0.5 * rb])
    off = (m[:, :2] @ pb0 + m[:, 2] - np.array([a.origin_x_m, a.origin_y_m])) / ra - 0.5
    return np.column_stack((rot, off))
