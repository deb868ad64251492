"""Vectorised planar geometry shared by the FastSLAM modules.

Angle wrapping, pose composition (x ⊕ u), robot-frame points seen from particle poses,
symmetric 2 × 2 inverses, and positions along oriented lines ``x cos(alpha) + y sin(alpha) =
rho`` (see :mod:`agent.estimation.slam_landmarks`). Functions broadcast over particles and
observations. Units: m, rad.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

LOG_2PI = math.log(2.0 * math.pi)  # the constant of a 2-D Gaussian log density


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


def to_world(poses: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Robot-frame points ``pts`` (Z, 2, 2) seen from poses (P, 3) -> (P, Z, 2, 2)."""
    c, s = np.cos(poses[:, 2])[:, None, None], np.sin(poses[:, 2])[:, None, None]
    x, y = pts[None, ..., 0], pts[None, ..., 1]
    return np.stack(
        (poses[:, 0, None, None] + c * x - s * y, poses[:, 1, None, None] + s * x + c * y), -1
    )


def inv2(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Inverse and determinant of symmetric 2 x 2 matrices (..., 2, 2)."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    inv = np.empty_like(a)
    inv[..., 0, 0] = a[..., 1, 1] / det
    inv[..., 1, 1] = a[..., 0, 0] / det
    inv[..., 0, 1] = -a[..., 0, 1] / det
    inv[..., 1, 0] = -a[..., 1, 0] / det
    return inv, det


def along_line(mu: NDArray[np.float64], pts: NDArray[np.float64]) -> NDArray[np.float64]:
    """Position (m) of points ``pts`` (..., n, 2) along lines ``mu`` (..., 2)."""
    a = mu[..., 1][..., None]
    return -pts[..., 0] * np.sin(a) + pts[..., 1] * np.cos(a)


def points_on_line(mu: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points (..., n, 2) at positions ``t`` (..., n) along lines ``mu`` (..., 2)."""
    ca, sa = np.cos(mu[..., 1])[..., None], np.sin(mu[..., 1])[..., None]
    rho = mu[..., 0][..., None]
    return np.stack((rho * ca - t * sa, rho * sa + t * ca), axis=-1)
