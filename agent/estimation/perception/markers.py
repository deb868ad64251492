"""The image side of marker detection: what the marker looks like and how a colour blob scores.

Per frame (≈1 ms at 320×240): HSV threshold → opening/closing → external contours → shape
filters (area, aspect, fill ratio, solidity) → blobs (:class:`Blob`). The scores here use the image
and the marker's known size and height only: the shape (fill, solidity, aspect against the
marker's), the range the apparent size implies, and how well the blob's image row fits the
marker's height at a given range. What the laser says about a blob is in
:mod:`agent.estimation.perception.laser_support`; :mod:`agent.estimation.perception.detector`
combines the two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.types import CameraModel


@dataclass(frozen=True, slots=True)
class MarkerConfig:
    """What the marker looks like and how strictly candidates are filtered.

    HSV bounds use OpenCV's scale (H 0–179, S and V 0–255); the default accepts saturated
    yellow (about 40°–68° hue) and rejects orange. Sizes are metres, pixel sizes at 320 px.
    ``size_tolerance`` is the σ of log(apparent/expected height), ``aspect_tolerance`` that of
    log(apparent/true width-to-height ratio), ``row_tolerance`` the σ of the image-row error in
    marker heights. The laser hits the evader's body, whose centre (where
    the marker is) lies ``body_radius_m`` farther.

    Laser support (:func:`~agent.estimation.perception.laser_support.laser_support`):
    neighbouring returns more than ``jump_min_m`` or ``jump_beams`` beam spacings apart in
    range belong to different objects, unless the step continues a straight line (within
    ``line_tolerance`` × that jump); a robot's cluster is ``robot_width_min_m``–
    ``robot_width_max_m`` wide; the confidence factors for a return on a long surface, a
    narrow free-standing one and one wedged between nearer returns are ``wall_support``,
    ``narrow_support`` and ``wedged_support``; a long cluster still counts as a robot when it
    bulges like one (circle fit within ``bulge_tolerance_m`` RMS). Apparent size: height and
    width agree within ``size_agreement`` (log) or the larger-looking one counts; the range it
    implies has the relative σ ``size_range_sigma`` (≈0.03 measured on the simulator's
    renders; a real camera may need more). A laser return nearer than that range by more than
    ``occluder_margin`` (log) is an occluder
    (:func:`~agent.estimation.perception.laser_support.range_evidence`): a robot hidden
    behind it gets ``hidden_support``, one that the beams past it should see but do not
    ``absent_support``; ``body_core`` is the part of the body's angular width searched.
    """

    hsv_low: tuple[int, int, int] = (20, 110, 80)
    hsv_high: tuple[int, int, int] = (34, 255, 255)
    width_m: float = 0.25
    height_m: float = 0.20
    centre_height_m: float = 0.40
    body_radius_m: float = 0.22
    open_px: int = 3
    close_px: int = 3
    min_area_px: int = 12
    max_area_frac: float = 0.5
    aspect_range: tuple[float, float] = (0.3, 4.0)
    min_fill: float = 0.5
    min_solidity: float = 0.7
    size_tolerance: float = 0.3
    row_tolerance: float = 0.6
    aspect_tolerance: float = 0.5
    min_confidence: float = 0.05
    max_candidates: int = 8
    sigma_pixel: float = 1.0
    sigma_pan_rad: float = math.radians(0.5)
    sigma_range_m: float = 0.05
    max_beam_window_rad: float = math.radians(3.0)
    jump_min_m: float = 0.15
    jump_beams: float = 1.5
    robot_width_min_m: float = 0.2
    robot_width_max_m: float = 0.6
    wall_support: float = 0.3
    narrow_support: float = 0.5
    wedged_support: float = 0.5
    line_tolerance: float = 0.4
    bulge_tolerance_m: float = 0.02
    size_agreement: float = 0.15
    occluder_margin: float = 0.1
    size_range_sigma: float = 0.05
    body_core: float = 0.8
    hidden_support: float = 0.8
    absent_support: float = 0.2


@dataclass(frozen=True, slots=True)
class Blob:
    """A colour region that passed the shape filters (pixel units, image coordinates)."""

    u_px: float
    v_px: float
    x_px: int
    y_px: int
    width_px: int
    height_px: int
    area_px: int
    fill: float
    solidity: float

    @property
    def shape_score(self) -> float:
        """1 for a solid rectangle, lower for ragged or hollow shapes."""
        return min(1.0, self.fill * self.solidity / 0.9)


def for_hue(hue: int, band: int, base: MarkerConfig | None = None) -> MarkerConfig:
    """The marker of OpenCV hue ``hue`` (0-179) within ``band`` either side (several evaders,
    one colour each), the other filters as ``base``'s; hue 27 band 7 is the default yellow."""
    base = base or MarkerConfig()
    low = (max(0, hue - band), base.hsv_low[1], base.hsv_low[2])
    high = (min(179, hue + band), base.hsv_high[1], base.hsv_high[2])
    return replace(base, hsv_low=low, hsv_high=high)


def threshold_marker(bgr: NDArray[np.uint8], cfg: MarkerConfig) -> NDArray[np.uint8]:
    """Binary mask (0/255) of marker-coloured pixels after opening and closing."""
    hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(cfg.hsv_low, np.uint8), np.array(cfg.hsv_high, np.uint8))
    if cfg.open_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (cfg.open_px, cfg.open_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, k)
    if cfg.close_px > 1:
        k = cv2.getStructuringElement(cv2.MORPH_RECT, (cfg.close_px, cfg.close_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    return np.asarray(mask, dtype=np.uint8)


def find_blobs(mask: NDArray[np.uint8], cfg: MarkerConfig) -> list[Blob]:
    """Contours of the mask that pass the area, aspect, fill and solidity filters."""
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    max_area = cfg.max_area_frac * mask.shape[0] * mask.shape[1]
    lo_aspect, hi_aspect = cfg.aspect_range
    blobs: list[Blob] = []
    for c in contours:
        x, y, w, h = cv2.boundingRect(c)
        if w * h < cfg.min_area_px or not lo_aspect <= w / h <= hi_aspect:
            continue
        roi = mask[y : y + h, x : x + w]
        m = cv2.moments(roi, binaryImage=True)
        area = m["m00"]
        if not cfg.min_area_px <= area <= max_area:
            continue
        fill = area / (w * h)
        hull_area = cv2.contourArea(cv2.convexHull(c))
        solidity = cv2.contourArea(c) / hull_area if hull_area > 0 else 1.0
        if fill < cfg.min_fill or solidity < cfg.min_solidity:
            continue
        blobs.append(
            Blob(
                u_px=x + m["m10"] / area,
                v_px=y + m["m01"] / area,
                x_px=x,
                y_px=y,
                width_px=w,
                height_px=h,
                area_px=int(area),
                fill=fill,
                solidity=solidity,
            )
        )
    return blobs



def gauss(x: float, sigma: float) -> float:
    """Unnormalised Gaussian score exp(−x²/2σ²), in (0, 1]."""
    return math.exp(-0.5 * (x / sigma) ** 2)


def size_range_m(blob: Blob, focal_px: float, cfg: MarkerConfig) -> float:
    """Camera distance (m) implied by the blob's apparent size: the geometric mean of the
    height's and the width's, or the nearer of the two when they disagree by more than
    ``size_agreement`` (log): a partly hidden or cut-off marker only looks smaller."""
    by_h = focal_px * cfg.height_m / max(blob.height_px, 1)
    by_w = focal_px * cfg.width_m / max(blob.width_px, 1)
    if abs(math.log(by_h / by_w)) > cfg.size_agreement:
        return min(by_h, by_w)
    return math.sqrt(by_h * by_w)


def blob_shape_score(blob: Blob, cfg: MarkerConfig) -> float:
    """Shape score in [0, 1]: fill and solidity (:attr:`Blob.shape_score`) times how well the
    width-to-height ratio fits the marker's (σ ``aspect_tolerance`` in log)."""
    aspect_err = math.log((blob.width_px / blob.height_px) / (cfg.width_m / cfg.height_m))
    return blob.shape_score * gauss(aspect_err, cfg.aspect_tolerance)


def expected_row_px(
    camera: CameraModel, cfg: MarkerConfig, dist_m: float, tilt_rad: float, focal_px: float
) -> float:
    """Image row (px) where the marker's centre shows at ``dist_m`` from the camera."""
    rel = cfg.centre_height_m - camera.height_m
    return camera.cy_px - focal_px * math.tan(math.atan2(rel, dist_m) - tilt_rad)


def row_score(
    blob: Blob, camera: CameraModel, cfg: MarkerConfig, dist_m: float, tilt_rad: float,
    focal_px: float,
) -> float:
    """How well the blob's row fits the marker at ``dist_m``: the row error in apparent marker
    heights (at least 2 px), scored with σ ``row_tolerance``."""
    expected_h = focal_px * cfg.height_m / dist_m
    row_err = (blob.v_px - expected_row_px(camera, cfg, dist_m, tilt_rad, focal_px)) / max(
        expected_h, 2.0
    )
    return gauss(row_err, cfg.row_tolerance)
