"""Evader belief: mass-conserving, wall-respecting prediction; footprint and detection updates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.estimation import belief as bel
from agent.estimation import evader
from agent.estimation.belief import Frame
from agent.estimation.evader import EvaderEstimate
from agent.maps.loader import load_map
from agent.maps.planning import build_planning_grid

GRID = load_map("corridor")
PLANNER = build_planning_grid(GRID, 0.26, 0.12, 0.2, seeds=[(1.5, 6.5)])
CELLS = bel.build_belief_grid(GRID, PLANNER, 0.4)


def at(p: np.ndarray, x: float, y: float) -> float:
    return float(p[CELLS.node_at(x, y)])


def point_mass(x: float, y: float) -> np.ndarray:
    p = np.zeros(CELLS.n_nodes)
    p[CELLS.node_at(x, y)] = 1.0
    return p


def test_prediction_conserves_mass_and_stays_on_free_cells() -> None:
    """A point mass spread for 30 s keeps total mass 1, never goes negative, and the uniform
    belief is stationary (the walk has no bias toward open space)."""
    p = point_mass(12.0, 7.0)
    for _ in range(150):
        p = bel.predict(CELLS, p, 0.2)
    assert p.sum() == pytest.approx(1.0, abs=1e-12)
    assert p.min() >= 0.0
    assert (p > 0).sum() > 100
    img = bel.as_image(CELLS, p)
    assert img[CELLS.node_of_cell < 0].sum() == 0.0
    u = bel.uniform(CELLS).p
    assert np.allclose(bel.predict(CELLS, u, 1.0), u, rtol=0, atol=1e-15)


def test_prediction_never_crosses_a_wall() -> None:
    """Mass next to the wall between the top-left room and the corridor reaches the cell just
    across the wall only through the door, never straight through it."""
    p = point_mass(1.0, 8.6)
    for _ in range(6):  # six steps: at most six cell links
        p = bel.predict(CELLS, p, 0.2)
    assert at(p, 1.0, 9.4) > 0.0  # 0.8 m away in the same room
    assert at(p, 1.0, 7.4) == 0.0  # 1.2 m away across the wall (the door is ~5 m round)


def test_non_detection_clears_the_footprint_but_not_behind_walls() -> None:
    """A frame looking down the corridor without the evader lowers the corridor cells ahead,
    not the room cells behind the wall inside the same cone, nor the cells behind the camera."""
    u = bel.uniform(CELLS).p
    seen = bel.footprint(CELLS, 3.0, 7.0, 0.0, math.radians(60.0), 8.0)
    after = bel.observe_empty(CELLS, u, seen)
    ratio = after / u
    assert ratio[CELLS.node_at(7.0, 7.0)] < 0.2
    assert ratio[CELLS.node_at(9.0, 7.3)] < 0.2
    behind_wall = CELLS.node_at(8.0, 5.0)  # bearing -22 deg, 5.4 m: in the cone, beyond the wall
    assert behind_wall not in set(seen.tolist())
    assert ratio[behind_wall] > 1.0
    assert ratio[CELLS.node_at(1.0, 7.0)] > 1.0  # behind the camera
    assert after.sum() == pytest.approx(1.0)


def test_detection_concentrates_the_belief() -> None:
    """One detection puts most of the mass within r_s of the reported position."""
    p = bel.observe_detection(CELLS, bel.uniform(CELLS).p, (10.0, 7.0), (0.0025, 0.0, 0.0, 0.0025))
    near = np.hypot(CELLS.node_x_m - 10.0, CELLS.node_y_m - 7.0) < 0.8
    assert p[near].sum() > 0.9
    assert bel.most_likely(CELLS, p) == pytest.approx((10.0, 7.0), abs=0.15)


def test_fold_is_independent_of_arrival_order_and_of_who_cast_the_footprint() -> None:
    """Pursuers that hear the same frames in another order, one with the footprint already
    cast, hold bit-for-bit the same belief; the latest detection is remembered."""
    f1 = Frame(0.2, (3.0, 7.0, 0.0), 0.0, math.radians(60.0), 8.0)
    f2 = Frame(0.2, (20.0, 7.0, math.pi), 0.3, math.radians(60.0), 8.0)
    f3 = Frame(0.4, (20.0, 7.0, math.pi), 0.0, math.radians(60.0), 8.0, (15.0, 7.0))
    cast = Frame(0.2, (3.0, 7.0, 0.0), 0.0, math.radians(60.0), 8.0, seen=bel.frame_footprint(CELLS, f1))
    start = bel.uniform(CELLS)
    a = bel.fold(CELLS, start, [f1, f2, f3])
    b = bel.fold(CELLS, start, [f3, f2, cast])
    assert np.array_equal(a.p, b.p)
    assert a.stamp_s == 0.4 and not a.p.flags.writeable
    order = [(f.stamp_s, f.position) for f in bel.in_order([f3, f2, cast]) if f.position is not None]
    est = evader.track(EvaderEstimate(), order)
    assert est.detected_s == 0.4 and est.detected_at == (15.0, 7.0)


def test_velocity_from_successive_detections() -> None:
    """Detections 0.2 s apart moving 0.08 m each give a velocity of about 0.4 m/s; a long gap
    resets it."""
    est = EvaderEstimate()
    for k in range(20):
        est = evader.track(est, [(0.2 * (k + 1), (6.0 + 0.08 * k, 7.0))])
    assert est.velocity[0] == pytest.approx(0.4, abs=0.02) and abs(est.velocity[1]) < 1e-9
    est = evader.track(est, [(10.0, (9.0, 7.0))])
    assert est.velocity == (0.0, 0.0)
    assert evader.track(est, [(9.0, (1.0, 1.0))]) is est  # an older detection changes nothing


def test_modes_are_spread_apart() -> None:
    """The search modes of a belief with two bumps are the two bumps, best first."""
    p = 0.6 * point_mass(3.0, 3.0) + 0.4 * point_mass(20.0, 11.0)
    found = bel.modes(CELLS, bel.smoothed(CELLS, p, 1.2), 3, 4.0)
    assert [CELLS.node_at(3.0, 3.0), CELLS.node_at(20.0, 11.0)] == found[:2]
