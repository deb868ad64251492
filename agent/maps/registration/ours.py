"""Our registration: wall-orientation spectrum for the rotation, FFT correlation for the
translation, a correlative search at full resolution, then the shared verification.

Why this method for our maps: they are built from line-rich indoor laser scans, where a few
wall directions dominate. The histogram of wall directions (the gradient orientation of the
occupied cells, modulo 180 deg: a Hough spectrum in all but name, Carpin 2008) turns rotation
into a 1-D circular correlation, translation-free; its few peaks, each tried at +0, 90, 180
and 270 deg (a wall has two sides, and a rectangular building two directions that swap roles
between partial maps), leave a handful of rotations. For each, one FFT
cross-correlation of coarse (0.2 m) images gives every translation at once, scored by walls on
walls minus walls on free space and free space on walls: the same consistency the verification
asks for, so the peaks it finds are the ones verification would accept. The best few
hypotheses are refined by a correlative search of B's sampled wall and free cells in A's
likelihood field (Olson 2009's correlative matching, at full resolution about the B centroid),
and a distinct second hypothesis that also verifies and is nearly as good (a symmetric or
periodic alias: a corridor seen from both ends, a row of identical offices) rejects the pair:
a wrong merge is far worse than a late one. Features on binary grid images (the baseline)
repeat along straight walls and at identical door frames; the spectrum and the correlation use
all the walls instead of a few corners.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft
from numpy.typing import NDArray

from agent.maps.registration.base import (
    Prepared,
    Registration,
    RegistrationConfig,
    Transform2,
    transform_error,
    wrap,
)
from agent.maps.registration.verify import verify

_COARSE_FREE_FRAC = 0.5  # a coarse cell is free when at least half its cells are free
_SPECTRUM_POINTS = 4000  # wall cells in the Hough spectrum (evenly strided)
_NMS_CELLS = 5  # correlation peaks closer than this many coarse cells are one peak
# fine search grids: (half-width, step) in rotation (deg) and translation (m)
_STAGE_1 = ((1.0, 0.5), (0.2, 0.1))  # covers a coarse cell and half a rotation step of error
_STAGE_2 = ((0.5, 0.25), (0.075, 0.025))
_STAGE_1_POINTS = 600  # wall cells sampled in stage 1 (free cells: half that)
_SAME_M, _SAME_RAD = 0.4, math.radians(2.5)  # coarse hypotheses this close are one


@dataclass(frozen=True, slots=True)
class _Hypothesis:
    theta_rad: float
    mx_m: float  # where B's wall centroid lands in A
    my_m: float
    score: float


def _coarse(p: Prepared, k: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Occupied (any cell) and free (mostly free, no wall) images at k times the cell size."""
    h, w = p.occ.shape
    hh, ww = -(-h // k), -(-w // k)
    occ = np.zeros((hh * k, ww * k), dtype=bool)
    free = np.zeros_like(occ)
    occ[:h, :w], free[:h, :w] = p.occ, p.free
    occ_c = occ.reshape(hh, k, ww, k).any(axis=(1, 3))
    free_c = (free.reshape(hh, k, ww, k).mean(axis=(1, 3)) >= _COARSE_FREE_FRAC) & ~occ_c
    return np.asarray(occ_c, dtype=np.float32), np.asarray(free_c, dtype=np.float32)


def _deep_free(occ: NDArray[np.float32], free: NDArray[np.float32]) -> NDArray[np.float32]:
    """Free coarse cells with no wall in their 3 x 3 neighbourhood."""
    near = cv2.dilate(occ, np.ones((3, 3), np.uint8))
    return np.asarray(free * (near == 0), dtype=np.float32)


def orientation_histogram(p: Prepared, bins: int) -> NDArray[np.float64]:
    """Hough spectrum of the walls (Carpin 2008): for each line direction over 180 deg, the sum
    of squares of the Hough accumulator over the line offset, so long straight walls dominate.
    Translation-invariant, and a rotation of the map shifts it circularly; unlike gradient
    directions, it is not drawn to 0 and 90 deg by the staircase of a rasterised oblique wall."""
    rows, cols = np.nonzero(p.occ)
    step = max(1, len(rows) // _SPECTRUM_POINTS)
    x = cols[::step].astype(np.float64)
    y = rows[::step].astype(np.float64)
    phi = np.arange(bins) * (math.pi / bins)
    # offset of each point along each line normal, in cells (one accumulator bin per cell)
    # offsets are >= -(width) since x, y >= 0: shift by the width + height to index from 0
    n_rho = 2 * (p.occ.shape[0] + p.occ.shape[1]) + 2
    base = (np.arange(bins, dtype=np.int32) * n_rho + (n_rho // 2))[:, None]
    rho = (np.cos(phi)[:, None].astype(np.float32) * x.astype(np.float32)
           + np.sin(phi)[:, None].astype(np.float32) * y.astype(np.float32))
    idx = base + np.rint(rho).astype(np.int32)
    acc = np.bincount(idx.ravel(), minlength=bins * n_rho).reshape(bins, n_rho).astype(np.float64)
    spectrum = (acc**2).sum(axis=1)
    return spectrum - spectrum.mean() if len(spectrum) else spectrum


def rotation_candidates(a: Prepared, b: Prepared, config: RegistrationConfig) -> list[float]:
    """Rotations (rad) B -> A at the peaks of the circular correlation of the two spectra,
    each also turned by 90, 180 and 270 deg: the spectrum cannot tell a wall's two sides apart,
    and in a rectangular building the two wall directions swap roles when the parts of it the
    two maps saw differ (one peak may then be missing from the correlation altogether)."""
    n = config.orientation_bins
    ha, hb = orientation_histogram(a, n), orientation_histogram(b, n)
    corr = np.fft.irfft(np.fft.rfft(ha) * np.conj(np.fft.rfft(hb)), n)
    left, right = np.roll(corr, 1), np.roll(corr, -1)
    peaks = np.flatnonzero((corr >= left) & (corr > right))
    peaks = peaks[np.argsort(-corr[peaks], kind="stable")]
    top = float(corr[peaks[0]]) if len(peaks) else 0.0
    out: list[float] = []
    for i in peaks[: config.rotation_peaks]:
        if corr[i] < config.rotation_peak_frac * top:
            break
        den = left[i] - 2.0 * corr[i] + right[i]  # parabolic sub-bin peak
        off = 0.5 * (left[i] - right[i]) / den if den < 0 else 0.0
        phi = (i + off) * math.pi / n
        for k in range(4):
            theta = wrap(phi + k * 0.5 * math.pi)
            if all(abs(wrap(theta - t)) > _SAME_RAD for t in out):
                out.append(theta)
    return out


class _CoarseSearch:
    """A's coarse score images in the frequency domain, and B's coarse images, so each
    rotation costs two forward FFTs and one inverse."""

    def __init__(self, a: Prepared, b: Prepared, config: RegistrationConfig) -> None:
        self.k = max(1, round(config.coarse_res_m / a.resolution_m))
        self.res = self.k * a.resolution_m
        a_occ, a_free = _coarse(a, self.k)
        self.b_occ, b_free = _coarse(b, self.k)
        # free space only away from walls counts against walls: coarse blocks of a rotated
        # map straddle walls, and a wall beside free space is the normal case, not a conflict
        a_free = _deep_free(a_occ, a_free)
        self.b_free = _deep_free(self.b_occ, b_free)
        self.a_shape = a_occ.shape
        hb, wb = self.b_occ.shape
        self.side = math.ceil(math.hypot(hb, wb)) + 2  # B's canvas fits every rotation
        self.fft_shape = (scipy.fft.next_fast_len(a_occ.shape[0] + self.side - 1, real=True),
                          scipy.fft.next_fast_len(a_occ.shape[1] + self.side - 1, real=True))
        lam = config.coarse_free_penalty
        attract = np.minimum(1.0, 3.0 * cv2.GaussianBlur(a_occ, (0, 0), 1.0))
        self.fa_occ = scipy.fft.rfft2(attract - lam * a_free, self.fft_shape)
        self.fa_wall = scipy.fft.rfft2(-lam * a_occ, self.fft_shape)
        self.a_origin = np.array([a.origin_x_m, a.origin_y_m])
        self.b_origin = np.array([b.origin_x_m, b.origin_y_m])
        self.b_centre = self.b_origin + 0.5 * self.res * np.array([wb, hb])

    def peaks(self, theta: float, n: int) -> list[tuple[float, Transform2]]:
        """The ``n`` best translations for rotation ``theta``: (coarse score, transform)."""
        c, s = math.cos(theta), math.sin(theta)
        rot = np.array([[c, -s], [s, c]])
        side, res = self.side, self.res
        o_canvas = rot @ self.b_centre - 0.5 * side * res
        off = rot @ (self.b_origin / res + 0.5) - o_canvas / res - 0.5
        m = np.column_stack((rot, off))
        b_occ = cv2.warpAffine(self.b_occ, m, (side, side), flags=cv2.INTER_LINEAR)
        b_free = cv2.warpAffine(self.b_free, m, (side, side), flags=cv2.INTER_LINEAR)
        spec = (self.fa_occ * np.conj(scipy.fft.rfft2(b_occ, self.fft_shape))
                + self.fa_wall * np.conj(scipy.fft.rfft2(b_free, self.fft_shape)))
        score = scipy.fft.irfft2(spec, self.fft_shape)
        local = cv2.dilate(score.astype(np.float32), np.ones((_NMS_CELLS, _NMS_CELLS), np.uint8))
        cand = np.flatnonzero(((score.astype(np.float32) >= local) & (score > 0.0)).ravel())
        cand = cand[np.argsort(-score.ravel()[cand], kind="stable")[:n]]
        n0, n1 = self.fft_shape
        out = []
        for flat in cand:
            kv, ku = divmod(int(flat), n1)
            sv = kv if kv < self.a_shape[0] else kv - n0
            su = ku if ku < self.a_shape[1] else ku - n1
            t = self.a_origin - o_canvas + np.array([su, sv]) * res
            out.append((float(score.ravel()[flat]), Transform2(float(t[0]), float(t[1]), theta)))
        return out


class _Field:
    """A's fine score fields (zero outside A) and B's sampled wall and free cells."""

    def __init__(self, a: Prepared, b: Prepared, config: RegistrationConfig) -> None:
        lam = config.free_penalty
        sigma = config.refine_sigma_m
        d = a.wall_dist_m
        occ_field = np.exp(-0.5 * (d / sigma) ** 2) - lam * (a.clear & (d > config.wall_tolerance_m))
        self.occ_field = np.pad(occ_field.astype(np.float32), 1)
        self.free_field = np.pad(-lam * a.occ.astype(np.float32), 1)
        self.a = a
        self.occ_pts = _sample(b, b.occ, config.refine_points)
        self.free_pts = _sample(b, b.free, config.refine_points)
        self.centre = self.occ_pts.mean(axis=0)

    def _lookup(self, field: NDArray[np.float32], pts: NDArray[np.float64],
                poses: NDArray[np.float64]) -> NDArray[np.float64]:
        """Mean field value of ``pts`` (about the centre) under each (theta, mx, my)."""
        p = pts - self.centre
        c, s = np.cos(poses[:, 0:1]), np.sin(poses[:, 0:1])
        x = c * p[:, 0] - s * p[:, 1] + poses[:, 1:2]
        y = s * p[:, 0] + c * p[:, 1] + poses[:, 2:3]
        a = self.a
        col = np.floor((x - a.origin_x_m) / a.resolution_m).astype(np.int64) + 1
        row = np.floor((y - a.origin_y_m) / a.resolution_m).astype(np.int64) + 1
        h, w = field.shape
        np.clip(col, 0, w - 1, out=col)
        np.clip(row, 0, h - 1, out=row)
        return field.ravel()[row * w + col].mean(axis=1)

    def score(self, poses: NDArray[np.float64], n_occ: int) -> NDArray[np.float64]:
        occ = self.occ_pts[:: max(1, len(self.occ_pts) // n_occ)]
        free = self.free_pts[:: max(1, len(self.free_pts) // max(1, n_occ // 2))]
        total = self._lookup(self.occ_field, occ, poses)
        if len(free):
            total = total + self._lookup(self.free_field, free, poses)
        return total

    def refine(self, t: Transform2, config: RegistrationConfig) -> _Hypothesis:
        """Correlative search about ``t`` in two stages, coarse then fine."""
        mx, my = t.apply(np.array(self.centre[0]), np.array(self.centre[1]))
        best = _Hypothesis(t.theta_rad, float(mx), float(my), -math.inf)
        for (rot_half, rot_step), (xy_half, xy_step), n in ((*_STAGE_1, _STAGE_1_POINTS),
                                                            (*_STAGE_2, config.refine_points)):
            dth = np.radians(np.arange(-rot_half, rot_half + 1e-9, rot_step))
            dxy = np.arange(-xy_half, xy_half + 1e-9, xy_step)
            g = np.stack(np.meshgrid(dth, dxy, dxy, indexing="ij"), axis=-1).reshape(-1, 3)
            poses = g + np.array([best.theta_rad, best.mx_m, best.my_m])
            scores = self.score(poses, n)
            i = int(np.argmax(scores))
            best = _Hypothesis(float(poses[i, 0]), float(poses[i, 1]), float(poses[i, 2]),
                               float(scores[i]))
        return best

    def transform(self, h: _Hypothesis) -> Transform2:
        c, s = math.cos(h.theta_rad), math.sin(h.theta_rad)
        cx, cy = float(self.centre[0]), float(self.centre[1])
        return Transform2(h.mx_m - (c * cx - s * cy), h.my_m - (s * cx + c * cy), wrap(h.theta_rad))


def _sample(p: Prepared, mask: NDArray[np.bool_], n: int) -> NDArray[np.float64]:
    """Metric centres of at most about ``n`` cells of ``mask``, evenly strided (deterministic)."""
    rows, cols = np.nonzero(mask)
    step = max(1, len(rows) // n)
    x, y = p.cell_xy(rows[::step], cols[::step])
    return np.column_stack((x, y))


def register_ours(a: Prepared, b: Prepared, config: RegistrationConfig) -> Registration:
    """Transform B -> A by spectrum + FFT correlation + correlative refinement, verified."""
    coarse = _CoarseSearch(a, b, config)
    hyps: list[tuple[float, Transform2]] = []
    spread = np.radians(np.arange(-config.rotation_spread_deg, config.rotation_spread_deg + 1e-9,
                                  config.rotation_step_deg))
    for theta in rotation_candidates(a, b, config):
        for d in spread:
            hyps += coarse.peaks(wrap(theta + float(d)), config.translation_peaks)
    if not hyps:
        return Registration(None, 0.0, 0, False, "no hypothesis")
    hyps.sort(key=lambda h: -h[0])
    field = _Field(a, b, config)
    cx, cy = float(field.centre[0]), float(field.centre[1])
    kept: list[Transform2] = []
    for _, t in hyps:
        if len(kept) == config.candidates:
            break
        if all(max(e / _SAME_M, r / _SAME_RAD) > 1.0
               for e, r in (transform_error(t, k, cx, cy) for k in kept)):
            kept.append(t)
    refined = sorted((field.refine(t, config) for t in kept), key=lambda h: -h.score)
    best = field.transform(refined[0])
    v = verify(a, b, best, config)
    if not v.accepted:
        return Registration(None, v.score, v.overlap_cells, False, v.reason)
    top = refined[0].score
    for h in refined[1:]:
        if top <= 0.0 or h.score < config.alias_ratio * top:
            break
        other = field.transform(h)
        dm, dth = transform_error(other, best, cx, cy)
        if dm <= config.distinct_m and dth <= config.distinct_rad:
            continue
        w = verify(a, b, other, config)
        if w.accepted and (h.score >= config.ambiguity_ratio * top
                           or w.score >= v.score - config.alias_score_margin):
            return Registration(None, v.score, v.overlap_cells, False, "ambiguous")
    return Registration(best, v.score, v.overlap_cells, True, "accepted")
