"""The world's explored fraction: the team's map scored against the true map."""

from __future__ import annotations

import numpy as np
import pytest

from agent.estimation.occupancy import GridConfig, LogOddsGrid
from agent.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from agent.protocol.messages import MAP_LOGODDS_SCALE, MapUpdate
from agent.types import RobotId, Role
from sim_agent.world.coverage import (
    CoverageScorer,
    explored_fraction,
    free_area,
    reachable_free,
    team_free,
)

RES = 0.05
RADIUS_M = 0.25
START = (1.0, 1.0)


def room(w_cells: int = 80, h_cells: int = 40) -> OccupancyGrid:
    """A closed room (walls one cell thick on the border), 4 m x 2 m at 5 cm."""
    data = np.full((h_cells, w_cells), FREE, dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    return OccupancyGrid(data, RES, 0.0, 0.0, name="room")


def logodds_of(grid: OccupancyGrid) -> LogOddsGrid:
    """A mapper's log-odds grid that thresholds back to ``grid`` (free -2, occupied +2)."""
    lo = np.where(grid.data == FREE, -2.0, np.where(grid.data == OCCUPIED, 2.0, 0.0)).astype(np.float32)
    return LogOddsGrid(lo, grid.resolution_m, grid.origin_x_m, grid.origin_y_m)


def update(lo: LogOddsGrid, sender: int, stamp_s: float) -> MapUpdate:
    q = np.clip(np.round(lo.logodds * MAP_LOGODDS_SCALE), -127, 127).astype(np.int8)
    return MapUpdate(RobotId(Role.PURSUER, sender), stamp_s, lo.resolution_m, lo.origin_x_m, lo.origin_y_m, q)


def test_empty_team_map_scores_zero() -> None:
    truth = free_area(room(), [START], RADIUS_M)
    assert truth.cells > 0
    assert explored_fraction(truth, None) == 0.0
    unknown = OccupancyGrid(np.full((40, 80), UNKNOWN, dtype=np.int8), RES, 0.0, 0.0)
    assert explored_fraction(truth, unknown) == 0.0
    assert CoverageScorer(truth).fraction() == 0.0


def test_team_map_equal_to_the_truth_scores_one() -> None:
    world = room()
    truth = free_area(world, [START], RADIUS_M)
    assert explored_fraction(truth, world) == 1.0
    # through the messages, the merge and the mapper's threshold, as the referee scores it
    scorer = CoverageScorer(truth)
    scorer.update(update(logodds_of(world), 1, 1.0))
    assert scorer.fraction() == 1.0


def test_half_known_map_scores_its_share() -> None:
    """The left half of the room known free (the right half unknown): the left half's share."""
    world = room()
    truth = free_area(world, [START], RADIUS_M)
    data = np.array(world.data)
    data[:, 40:] = UNKNOWN
    half = OccupancyGrid(data, RES, 0.0, 0.0)
    left = int(np.count_nonzero(reachable_free(world, [START], RADIUS_M)[:, :40]))
    assert explored_fraction(truth, half) == pytest.approx(left / truth.cells)
    assert 0.45 < explored_fraction(truth, half) < 0.55


def test_two_pursuers_maps_are_merged() -> None:
    """Each pursuer knows one half; the team knows the room; the latest map of each counts."""
    world = room()
    truth = free_area(world, [START], RADIUS_M)
    left, right = np.array(world.data), np.array(world.data)
    left[:, 40:] = UNKNOWN
    right[:, :40] = UNKNOWN
    scorer = CoverageScorer(truth)
    scorer.update(update(logodds_of(OccupancyGrid(left, RES, 0.0, 0.0)), 1, 1.0))
    one = scorer.fraction()
    scorer.update(update(logodds_of(OccupancyGrid(right, RES, 0.0, 0.0)), 2, 1.0))
    assert scorer.fraction() == 1.0 > one
    # an older map of pursuer 1 does not replace its newer one
    blank = OccupancyGrid(np.full((40, 80), UNKNOWN, dtype=np.int8), RES, 0.0, 0.0)
    scorer.update(update(logodds_of(blank), 1, 0.5))
    assert scorer.fraction() == 1.0


def test_scored_only_when_a_new_map_arrived() -> None:
    world = room()
    scorer = CoverageScorer(free_area(world, [START], RADIUS_M))
    scorer.update(update(logodds_of(world), 1, 1.0))
    for _ in range(5):
        scorer.fraction()
    assert scorer.scores == 1
    scorer.update(update(logodds_of(world), 1, 2.0))
    scorer.fraction()
    assert scorer.scores == 2


def test_unreachable_free_cells_are_excluded() -> None:
    """A sealed room and a free outside behind a wall with a gap narrower than a robot do not
    count; knowing them adds nothing, and not knowing them costs nothing."""
    data = np.full((60, 120), FREE, dtype=np.int8)  # 6 m x 3 m, the outer 10 cells are "outside"
    data[10, 10:110] = data[50, 10:110] = OCCUPIED  # the building: 10..110 x 10..50
    data[10:51, 10] = data[10:51, 109] = OCCUPIED
    data[10:51, 80] = OCCUPIED  # a sealed room at cols 81..108
    data[10, 40:44] = FREE  # a 20 cm gap in the outline: the laser sees out, no robot gets out
    world = OccupancyGrid(data, RES, 0.0, 0.0)
    start = (2.0, 1.5)
    mask = reachable_free(world, [start], RADIUS_M)
    assert mask[30, 30] and not mask[30, 95] and not mask[5, 60] and not mask[55, 5]
    # outside the room only the gap and a few cells just beyond it (a robot there sees them)
    rows, cols = np.nonzero(mask)
    out = (rows < 11) | (rows > 49) | (cols < 11) | (cols > 79)
    assert out.any() and rows[out].min() >= 10 - 5
    assert cols[out].min() >= 40 - 10 and cols[out].max() <= 43 + 10
    truth = free_area(world, [start], RADIUS_M)
    inside_only = np.full(data.shape, UNKNOWN, dtype=np.int8)
    inside_only[11:50, 11:80] = FREE
    assert explored_fraction(truth, OccupancyGrid(inside_only, RES, 0.0, 0.0)) > 0.97
    # the 4-connected free region alone would let the outside in through the gap
    assert truth.cells < 0.5 * np.count_nonzero(data == FREE)
    # a start without room for a robot (on a wall) adds nothing
    assert not reachable_free(world, [(0.5, 0.52)], RADIUS_M).any()


def test_maps_at_an_offset_origin_on_the_same_lattice() -> None:
    """The world's grid starts at (-3.0, -2.0); the team map covers the world's left half
    from another origin on the same 5 cm lattice (its cell (0, 0) is the world's cell (10, 20))
    and runs past the world's edges: the left half's share."""
    data = np.full((40, 80), FREE, dtype=np.int8)
    data[0, :] = data[-1, :] = data[:, 0] = data[:, -1] = OCCUPIED
    world = OccupancyGrid(data, RES, -3.0, -2.0)
    start = (-2.0, -1.0)
    truth = free_area(world, [start], RADIUS_M)
    team = np.full((60, 40), UNKNOWN, dtype=np.int8)  # rows 10..69, cols 20..59 of the world's lattice
    team[:, :20] = FREE  # world cols 20..39, all rows of the world from row 10 up
    ox, oy = -3.0 + 20 * RES, -2.0 + 10 * RES
    lo = logodds_of(OccupancyGrid(team, RES, ox, oy))
    got = explored_fraction(truth, team_free([lo], GridConfig()))
    mask = reachable_free(world, [start], RADIUS_M)
    want = np.count_nonzero(mask[10:40, 20:40]) / truth.cells
    assert got == pytest.approx(want)
    assert 0.1 < got < 0.3
