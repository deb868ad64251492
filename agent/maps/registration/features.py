"""Baseline registration: m-explore's ``multirobot_map_merge`` method, rebuilt with OpenCV.

As there (``../shared/reference/algorithms.md`` section 6): each grid becomes an 8-bit image
the way the ROS node makes one (the int8 cells read as bytes: free 0, occupied 100, unknown
255); AKAZE features (m-explore's default; OpenCV 5, the project's, moved AKAZE to the contrib
modules, so ORB is the default here and SIFT the other option) are matched best-of-two-nearest
with OpenCV's ratio test (``match_conf`` 0.3: keep a match nearer than 0.7 of the second), in
both directions; a partial affine transform (rotation, uniform scale, translation) is fitted with RANSAC
(``cv2.estimateAffinePartial2D``); the pair's confidence is OpenCV's
``inliers / (8 + 0.3 * matches)`` and a pair below ``confidence_threshold`` (m-explore's
``estimation_confidence``, 1.0 by default) is not merged. The bundle adjustment of the ROS node
refines a multi-map graph and changes nothing for one pair. Then, unlike m-explore, the shared
:mod:`~agent.maps.registration.verify` test decides, as for our method.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.maps.registration.base import (
    Detector,
    Prepared,
    Registration,
    RegistrationConfig,
    Transform2,
    wrap,
)
from agent.maps.registration.verify import verify

_FREE_BYTE, _OCC_BYTE, _UNKNOWN_BYTE = 0, 100, 255  # ROS int8 cells 0, 100, -1 read as uint8


def ros_image(p: Prepared) -> NDArray[np.uint8]:
    """The grid as m-explore's node sees it: the ROS cell values as bytes."""
    img = np.full(p.occ.shape, _UNKNOWN_BYTE, dtype=np.uint8)
    img[p.free] = _FREE_BYTE
    img[p.occ] = _OCC_BYTE
    return img


def _detector(config: RegistrationConfig) -> Any:
    """The OpenCV detector; AKAZE only where the OpenCV build has it (OpenCV 5 moved it to
    the contrib modules)."""
    if config.detector is Detector.AKAZE:
        create = getattr(cv2, "AKAZE_create", None)
        if create is None:
            raise RuntimeError("this OpenCV build has no AKAZE (OpenCV >= 5: opencv-contrib); "
                               "use Detector.ORB or Detector.SIFT")
        return create()
    if config.detector is Detector.SIFT:
        return cv2.SIFT.create(nfeatures=config.max_features)
    return cv2.ORB.create(nfeatures=config.max_features)


def _detect(img: NDArray[np.uint8], config: RegistrationConfig
            ) -> tuple[NDArray[np.float32], NDArray[Any] | None]:
    kps, desc = _detector(config).detectAndCompute(img, None)
    pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
    return pts, desc


def _ratio_matches(d1: NDArray[Any], d2: NDArray[Any], ratio: float) -> set[tuple[int, int]]:
    """(i in d1, j in d2) pairs passing the best-of-two-nearest ratio test."""
    out: set[tuple[int, int]] = set()
    if len(d2) < 2:
        return out
    matcher = cv2.BFMatcher(cv2.NORM_L2 if d1.dtype == np.float32 else cv2.NORM_HAMMING)
    for pair in matcher.knnMatch(d1, d2, k=2):
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            out.add((pair[0].queryIdx, pair[0].trainIdx))
    return out


def register_features(a: Prepared, b: Prepared, config: RegistrationConfig) -> Registration:
    """Transform B -> A by feature matching, confidence-gated, then verified."""
    pa, da = _detect(ros_image(a), config)
    pb, db = _detect(ros_image(b), config)
    if da is None or db is None or len(da) < 3 or len(db) < 3:
        return Registration(None, 0.0, 0, False, "too few features")
    ratio = 1.0 - config.match_conf
    pairs = _ratio_matches(db, da, ratio) | {(j, i) for i, j in _ratio_matches(da, db, ratio)}
    if len(pairs) < 3:
        return Registration(None, 0.0, 0, False, "too few matches")
    idx = np.array(sorted(pairs), dtype=np.int64)
    src, dst = pb[idx[:, 0]], pa[idx[:, 1]]
    m, inliers = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC,
                                             ransacReprojThreshold=config.ransac_reproj_px)
    if m is None or inliers is None:
        return Registration(None, 0.0, 0, False, "no affine estimate")
    n_in = int(inliers.sum())
    confidence = n_in / (8.0 + 0.3 * len(pairs))
    if confidence < config.confidence_threshold:
        return Registration(None, 0.0, 0, False, f"low confidence {confidence:.2f}")
    scale = math.hypot(float(m[0, 0]), float(m[1, 0]))
    if abs(scale - 1.0) > config.max_scale_error:
        return Registration(None, 0.0, 0, False, f"scale {scale:.2f}")
    keep = inliers.ravel() > 0
    t = _metric(a, b, m, src[keep], dst[keep])
    v = verify(a, b, t, config)
    return Registration(t if v.accepted else None, v.score, v.overlap_cells, v.accepted, v.reason)


def _metric(a: Prepared, b: Prepared, m: NDArray[Any], src: NDArray[np.float32],
            dst: NDArray[np.float32]) -> Transform2:
    """The rigid metric transform of a pixel-space partial affine: its rotation, and the
    translation that maps the inliers' centroid of B onto theirs in A (the scale dropped)."""
    theta = wrap(math.atan2(float(m[1, 0]), float(m[0, 0])))
    cb = np.array([b.origin_x_m, b.origin_y_m]) + (src.mean(axis=0) + 0.5) * b.resolution_m
    ca = np.array([a.origin_x_m, a.origin_y_m]) + (dst.mean(axis=0) + 0.5) * a.resolution_m
    c, s = math.cos(theta), math.sin(theta)
    t = ca - np.array([c * cb[0] - s * cb[1], s * cb[0] + c * cb[1]])
    return Transform2(float(t[0]), float(t[1]), theta)
