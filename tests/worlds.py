"""Small worlds shared by the tests."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.maps.grid import FREE, OCCUPIED, OccupancyGrid
from agent.types import BeamFlag, LaserScan


def box_room(w_m: float = 10.0, h_m: float = 6.0, res: float = 0.05) -> OccupancyGrid:
    """A closed rectangular room, walls one cell thick on the border."""
    data = np.full((round(h_m / res), round(w_m / res)), FREE, dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return OccupancyGrid(data, res, 0.0, 0.0, name="box")


# ---------------------------------------------------------------- ray-cast scans of wall segments

ROOM = np.array([  # x1 y1 x2 y2, metres: an 8 x 6 m room and a slanted board
    [-3, -2, 5, -2], [5, -2, 5, 4], [5, 4, -3, 4], [-3, 4, -3, -2], [1.0, 1.0, 2.0, 1.5],
], dtype=float)


def raycast(walls: NDArray[np.float64], pose: tuple[float, float, float], *, beams: int = 361,
            fov: float = math.pi, max_range: float = 30.0, sigma: float = 0.0,
            rng: np.random.Generator | None = None) -> LaserScan:
    """A SICK-like scan of wall segments from ``pose``: first hit of every beam, plus
    Gaussian range noise; beams that hit nothing are NO_RETURN at ``max_range``."""
    return raycast_walls(walls, pose, beams=beams, fov=fov, max_range=max_range, sigma=sigma,
                         rng=rng)[0]


def raycast_walls(walls: NDArray[np.float64], pose: tuple[float, float, float], *,
                  beams: int = 361, fov: float = math.pi, max_range: float = 30.0,
                  sigma: float = 0.0, rng: np.random.Generator | None = None
                  ) -> tuple[LaserScan, NDArray[np.intp]]:
    """:func:`raycast`, and the index of the wall each beam hit (-1 for none)."""
    step = fov / (beams - 1)
    ang = pose[2] - fov / 2 + step * np.arange(beams)
    d = np.column_stack((np.cos(ang), np.sin(ang)))
    w0, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
    q = w0[None] - np.array(pose[:2])[None, None]
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (q[..., 0] * e[None, :, 1] - q[..., 1] * e[None, :, 0]) / den
        u = (q[..., 0] * d[:, None, 1] - q[..., 1] * d[:, None, 0]) / den
    t = np.where((den != 0) & (t > 0) & (u >= 0) & (u <= 1), t, np.inf)
    which = t.argmin(axis=1) if len(walls) else np.zeros(beams, np.intp)
    t = t.min(axis=1) if len(walls) else np.full(beams, np.inf)
    hit = np.isfinite(t) & (t < max_range)
    r = np.where(hit, t, max_range)
    if rng is not None and sigma > 0:
        r = np.where(hit, r + sigma * rng.standard_normal(beams), r)
    flags = np.where(hit, BeamFlag.OK, BeamFlag.NO_RETURN).astype(np.uint8)
    return LaserScan(0.0, -fov / 2, step, r, max_range, flags), np.where(hit, which, -1)


def raycast_discs(walls: NDArray[np.float64], discs: list[tuple[float, float, float]],
                  pose: tuple[float, float, float], *, beams: int = 361, max_range: float = 30.0
                  ) -> tuple[LaserScan, NDArray[np.float64]]:
    """A noiseless 180° scan of wall segments and discs (x, y, radius) from ``pose``, and its
    ranges with ``inf`` where a beam hits nothing (for the caller's noise and flags)."""
    scan, _ = raycast_walls(walls, pose, beams=beams, max_range=max_range)
    ang = pose[2] + scan.bearings_rad
    d = np.column_stack((np.cos(ang), np.sin(ang)))
    r = np.where(np.asarray(scan.flags) == BeamFlag.OK, scan.ranges_m, np.inf)
    for cx, cy, rad in discs:
        q = np.array([cx - pose[0], cy - pose[1]])
        along = d @ q
        perp2 = q @ q - along**2
        t = along - np.sqrt(np.maximum(rad * rad - perp2, 0.0))
        r = np.where((perp2 <= rad * rad) & (t > 0.0), np.minimum(r, t), r)
    return scan, r


def disc_ahead(stamp_s: float, range_m: float, radius_m: float = 0.22) -> LaserScan:
    """A 181-beam 180° scan that sees one disc centred ``range_m`` straight ahead and nothing
    else within its 8 m range."""
    b = np.linspace(-math.pi / 2, math.pi / 2, 181)
    along, perp = range_m * np.cos(b), range_m * np.sin(b)
    inside = (np.abs(perp) < radius_m) & (along > 0)
    r = np.where(inside, along - np.sqrt(np.maximum(radius_m**2 - perp**2, 0.0)), 8.0)
    return LaserScan(stamp_s, -math.pi / 2, math.pi / 180, r, 8.0, np.where(inside, 0, 1).astype(np.uint8))
