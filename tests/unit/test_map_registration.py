"""Map registration (agent.maps.registration): transform algebra, registration of a map against
itself moved, rejection of different buildings, of wrong transforms and of empty maps."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from agent.estimation.occupancy import LogOddsGrid
from agent.maps.registration import (
    Method,
    Registration,
    Transform2,
    check,
    register,
    transform_error,
)

RES = 0.05

# an asymmetric floor: outer walls of an L with rooms, door gaps (metric segments)
BUILDING_1 = [
    ((0, 0), (20, 0)), ((20, 0), (20, 8)), ((20, 8), (9, 8)), ((9, 8), (9, 16)), ((9, 16), (0, 16)),
    ((0, 16), (0, 0)), ((0, 5), (4, 5)), ((5.2, 5), (9, 5)), ((9, 0), (9, 3.5)), ((9, 4.7), (9, 5)),
    ((14, 0), (14, 2.5)), ((14, 3.7), (14, 8)), ((3, 5), (3, 11)), ((3, 12.2), (3, 16)),
    ((17, 5.5), (20, 5.5)), ((0, 11), (1.8, 11)),
]
# another building: a corridor with rooms on one side and a hall
BUILDING_2 = [
    ((0, 0), (24, 0)), ((24, 0), (24, 14)), ((24, 14), (0, 14)), ((0, 14), (0, 0)),
    ((0, 3), (10, 3)), ((11.2, 3), (24, 3)), ((6, 3), (6, 0)), ((12, 3), (12, 0)), ((18, 3), (18, 0)),
    ((0, 9), (15, 9)), ((16.2, 9), (24, 9)), ((8, 9), (8, 14)),
]
# a 180-deg symmetric rectangle with two symmetric inner walls
SYMMETRIC = [
    ((0, 0), (16, 0)), ((16, 0), (16, 6)), ((16, 6), (0, 6)), ((0, 6), (0, 0)),
    ((5, 0), (5, 2)), ((11, 6), (11, 4)),
]


def render(walls: list[tuple[tuple[float, float], tuple[float, float]]], frame: Transform2,
           keep: tuple[float, float, float, float] | None = None) -> LogOddsGrid:
    """A fully explored log-odds grid of ``walls`` expressed in ``frame`` (p_map = frame(p_world)):
    free inside the outer walls' hull, walls occupied; ``keep`` (world x0, y0, x1, y1) leaves
    only that box known (a partial map)."""
    pts = np.array([p for seg in walls for p in seg], dtype=np.float64)
    x, y = frame.apply(pts[:, 0], pts[:, 1])
    ox, oy = x.min() - 2.0, y.min() - 2.0
    w = math.ceil((x.max() - ox + 2.0) / RES)
    h = math.ceil((y.max() - oy + 2.0) / RES)
    cells = np.column_stack(((x - ox) / RES, (y - oy) / RES))
    img = np.zeros((h, w), dtype=np.float32)
    hull = cv2.convexHull(np.round(cells).astype(np.int32))
    if walls is BUILDING_1:  # the L is not convex: fill its outline
        hull = np.round(cells[[0, 1, 3, 5, 7, 9]]).astype(np.int32)
    cv2.fillPoly(img, [hull.reshape(-1, 1, 2)], -2.0)
    for i in range(0, len(cells), 2):
        a, b = np.round(cells[i]).astype(int), np.round(cells[i + 1]).astype(int)
        cv2.line(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), 2.0, 2)
    if keep is not None:
        rows, cols = np.mgrid[0:h, 0:w]
        wx, wy = frame.inverse().apply(ox + (cols + 0.5) * RES, oy + (rows + 0.5) * RES)
        inside = (wx >= keep[0]) & (wx <= keep[2]) & (wy >= keep[1]) & (wy <= keep[3])
        img[~inside] = 0.0
    img.flags.writeable = False
    return LogOddsGrid(img, RES, float(ox), float(oy))


FRAME_B = Transform2(7.3, -4.1, math.radians(-117.0))


def _error(r: Registration, truth: Transform2, b: LogOddsGrid) -> tuple[float, float]:
    assert r.transform is not None, r.reason
    known = np.argwhere(b.logodds != 0)
    cy, cx = known.mean(axis=0) * RES + 0.5 * RES
    return transform_error(r.transform, truth, b.origin_x_m + float(cx), b.origin_y_m + float(cy))


def test_transform_algebra() -> None:
    t = Transform2(1.0, -2.0, 0.7)
    u = Transform2(-3.0, 0.5, -2.9)
    pts = np.array([0.0, 1.5, -4.0]), np.array([2.0, -1.0, 3.0])
    x, y = t.compose(u).apply(*pts)
    ex, ey = t.apply(*u.apply(*pts))
    np.testing.assert_allclose(x, ex, atol=1e-12)
    np.testing.assert_allclose(y, ey, atol=1e-12)
    ident = t.compose(t.inverse())
    assert abs(ident.x_m) < 1e-12 and abs(ident.y_m) < 1e-12 and abs(ident.theta_rad) < 1e-12
    back = t.inverse().apply(*t.apply(*pts))
    np.testing.assert_allclose(back[0], pts[0], atol=1e-12)
    np.testing.assert_allclose(back[1], pts[1], atol=1e-12)
    # chain A<-B<-C composes, and its inverse is the reversed chain of inverses
    chain = t.compose(u).inverse()
    rev = u.inverse().compose(t.inverse())
    assert transform_error(chain, rev, 3.0, 4.0)[0] < 1e-9
    assert t.compose(u).theta_rad == pytest.approx(math.remainder(0.7 - 2.9, 2 * math.pi))


@pytest.mark.parametrize("method", [Method.OURS, Method.FEATURES])
def test_map_against_itself_rotated_and_shifted(method: Method) -> None:
    a = render(BUILDING_1, Transform2(0.0, 0.0, 0.0))
    b = render(BUILDING_1, FRAME_B)
    r = register(a, b, method)
    assert r.accepted, r.reason
    err_m, err_rad = _error(r, FRAME_B.inverse(), b)
    assert err_m < 0.1 and math.degrees(err_rad) < 1.0
    assert 0.5 < r.score <= 1.0 and r.overlap_cells > 10000


def test_partial_overlap_registers() -> None:
    a = render(BUILDING_1, Transform2(0.0, 0.0, 0.0), keep=(0.0, 0.0, 14.0, 16.0))
    b = render(BUILDING_1, FRAME_B, keep=(4.0, 0.0, 20.0, 9.0))
    r = register(a, b)
    assert r.accepted, r.reason
    err_m, err_rad = _error(r, FRAME_B.inverse(), b)
    assert err_m < 0.1 and math.degrees(err_rad) < 1.0


@pytest.mark.parametrize("method", [Method.OURS, Method.FEATURES])
def test_two_buildings_are_not_merged(method: Method) -> None:
    a = render(BUILDING_1, Transform2(0.0, 0.0, 0.0))
    b = render(BUILDING_2, FRAME_B)
    r = register(a, b, method)
    assert not r.accepted and r.transform is None
    assert r.reason


def test_symmetric_alias_is_not_accepted_as_a_guess() -> None:
    """A 180-deg symmetric room has two equally good answers: refuse rather than pick one."""
    a = render(SYMMETRIC, Transform2(0.0, 0.0, 0.0))
    b = render(SYMMETRIC, FRAME_B)
    r = register(a, b)
    assert not r.accepted and r.reason == "ambiguous"


def test_verification_rejects_a_wrong_transform() -> None:
    a = render(BUILDING_1, Transform2(0.0, 0.0, 0.0))
    b = render(BUILDING_1, FRAME_B)
    truth = FRAME_B.inverse()
    assert check(a, b, truth).accepted

    def about_centre(dx: float, dy: float, dth: float) -> Transform2:
        """A move of the map in A's frame about the building's centre (10, 8)."""
        c = Transform2(10.0, 8.0, 0.0)
        return c.compose(Transform2(dx, dy, dth)).compose(c.inverse()).compose(truth)

    for wrong in (about_centre(1.0, 0.0, 0.0), about_centre(0.0, 0.4, 0.0),
                  about_centre(0.0, 0.0, math.radians(6.0)), about_centre(0.0, 0.0, math.pi)):
        v = check(a, b, wrong)
        assert not v.accepted and v.reason in ("inconsistent", "walls disagree"), v
        assert v.overlap_cells > 20000 and v.conflict > 0.1


def test_empty_and_tiny_maps_are_rejected_clearly() -> None:
    a = render(BUILDING_1, Transform2(0.0, 0.0, 0.0))
    empty = LogOddsGrid(np.zeros((40, 40), dtype=np.float32), RES, 0.0, 0.0)
    tiny_data = np.zeros((10, 10), dtype=np.float32)
    tiny_data[2:8, 2:8] = -2.0
    tiny_data[2, 2:8] = 2.0
    tiny = LogOddsGrid(tiny_data, RES, 1.0, 1.0)
    one = LogOddsGrid(np.zeros((1, 1), dtype=np.float32), RES, 0.0, 0.0)
    for method in (Method.OURS, Method.FEATURES):
        for other, why in ((empty, "map too small"), (tiny, "map too small"), (one, "map too small")):
            r = register(a, other, method)
            assert not r.accepted and r.transform is None and r.reason == f"b: {why}"
            r = register(other, a, method)
            assert not r.accepted and r.reason == f"a: {why}"
