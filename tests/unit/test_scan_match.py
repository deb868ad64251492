"""Scan registration (point-to-line ICP, the SLAM's laser-odometry front end) on ray-cast scans."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.estimation.scan_lines import LineConfig, scan_points
from agent.estimation.scan_match import MatchConfig, register_scans, scan_reference
from tests.worlds import ROOM, raycast


def test_registration_recovers_motion_from_a_poor_odometry_guess() -> None:
    cfg = MatchConfig()
    rng = np.random.default_rng(5)
    a, motion = (0.0, 0.0, 0.3), np.array([0.6, 0.1, math.radians(20.0)])
    c, s = math.cos(a[2]), math.sin(a[2])
    b = (a[0] + c * motion[0] - s * motion[1], a[1] + s * motion[0] + c * motion[1],
         a[2] + motion[2])
    lc = LineConfig()
    ref = scan_reference(scan_points(raycast(ROOM, a, sigma=0.005, rng=rng), lc), cfg)
    pts = scan_points(raycast(ROOM, b, sigma=0.005, rng=rng), lc)
    guess = motion + np.array([0.08, -0.05, math.radians(4.0)])
    prior = np.diag([0.1**2, 0.1**2, math.radians(5.0) ** 2])
    est, info = register_scans(ref, pts, guess, prior, cfg)
    assert info is not None and np.all(np.linalg.eigvalsh(info) > 0)
    assert est[:2] == pytest.approx(motion[:2], abs=0.01)
    assert est[2] == pytest.approx(motion[2], abs=math.radians(0.2))


def test_registration_information_is_small_along_a_corridor() -> None:
    corridor = np.array([[-20, 1, 20, 1], [-20, -1, 20, -1]], dtype=float)
    cfg, lc = MatchConfig(), LineConfig()
    ref = scan_reference(scan_points(raycast(corridor, (0.0, 0.0, 0.0)), lc), cfg)
    pts = scan_points(raycast(corridor, (0.5, 0.0, 0.0)), lc)
    prior = np.diag([0.05**2, 0.05**2, math.radians(2.0) ** 2])
    est, info = register_scans(ref, pts, np.array([0.45, 0.02, 0.01]), prior, cfg)
    assert info is not None
    assert est[1] == pytest.approx(0.0, abs=0.003) and est[2] == pytest.approx(0.0, abs=1e-3)
    assert info[0, 0] < 1e-3 * info[1, 1]  # x (along the corridor) is not observed
    assert est[0] == pytest.approx(0.45, abs=0.01)  # so the odometry prior keeps it
