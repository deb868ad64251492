"""Log-odds occupancy integration: values stay values, and one scan's increments per cell."""

from __future__ import annotations

import numpy as np

from agent.estimation.occupancy import GridConfig, LogOddsGrid, empty_grid, integrate_scan
from agent.types import Pose2
from tests.worlds import ROOM, raycast


def _cell(grid: LogOddsGrid, x: float, y: float) -> tuple[int, int]:
    return (int((y - grid.origin_y_m) / grid.resolution_m),
            int((x - grid.origin_x_m) / grid.resolution_m))


def test_integration_leaves_the_input_grid_unchanged() -> None:
    # the agent's step explains static laser returns with the map as it was before the scan
    cfg = GridConfig()
    pose = Pose2(2.0, 2.0, 0.3)
    scan = raycast(ROOM, (pose.x_m, pose.y_m, pose.theta_rad), beams=181)
    g0 = integrate_scan(empty_grid(cfg, pose, 30.0), scan, pose, cfg)
    before = g0.logodds.copy()
    g1 = integrate_scan(g0, scan, pose, cfg)
    assert np.array_equal(g0.logodds, before)
    assert not np.array_equal(g1.logodds, before)
    assert not g1.logodds.flags.writeable


def test_one_scan_adds_free_and_hit_increments_and_repeats_clamp() -> None:
    cfg = GridConfig()
    pose = Pose2(2.0, 2.0, 0.0)
    scan = raycast(ROOM, (pose.x_m, pose.y_m, pose.theta_rad), beams=361)
    g = integrate_scan(empty_grid(cfg, pose, 30.0), scan, pose, cfg)
    vals = set(np.unique(g.logodds).tolist())
    assert vals <= {0.0, np.float32(cfg.l_free), np.float32(cfg.l_hit)}
    b = scan.bearings_rad[0]
    r = float(scan.ranges_m[0])
    end = _cell(g, pose.x_m + r * np.cos(b), pose.y_m + r * np.sin(b))
    mid = _cell(g, pose.x_m + 0.5 * r * np.cos(b), pose.y_m + 0.5 * r * np.sin(b))
    assert g.logodds[end] == np.float32(cfg.l_hit)
    assert g.logodds[mid] == np.float32(cfg.l_free)
    assert g.logodds[_cell(g, pose.x_m - 12.0, pose.y_m - 12.0)] == 0.0  # outside the room
    for _ in range(12):
        g = integrate_scan(g, scan, pose, cfg)
    assert g.logodds[end] == np.float32(cfg.l_max)
    assert g.logodds[mid] == np.float32(cfg.l_min)
