"""Line extraction (Hough + gap splitting + TLS) and scan registration on ray-cast scans."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from agent.estimation.carmen import read_carmen
from agent.estimation.scan_lines import (
    LineConfig,
    _Scan,
    _split_runs,
    extract_lines,
    fit_line_tls,
    scan_points,
)
from agent.types import LaserScan, Pose2
from tests.worlds import ROOM, raycast, raycast_walls


def true_line(wall: NDArray[np.float64], pose: tuple[float, float, float]) -> tuple[float, float]:
    """(rho, alpha) of a wall's infinite line in the robot frame, alpha towards the wall."""
    p0, p1 = wall[:2] - pose[:2], wall[2:] - pose[:2]
    t = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-t[1], t[0]])
    rho = float(n @ p0)
    if rho < 0:
        n, rho = -n, -rho
    return rho, (math.atan2(n[1], n[0]) - pose[2] + math.pi) % (2 * math.pi) - math.pi


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


@pytest.mark.parametrize("pose", [(0.5, 0.3, 0.4), (-1.0, 1.0, 2.5), (3.0, -1.0, -1.2)])
def test_recovers_known_walls_within_1cm_and_half_degree(pose: tuple[float, float, float]) -> None:
    rng = np.random.default_rng(7)
    scan, which = raycast_walls(ROOM, pose, sigma=0.005, rng=rng)
    lines = extract_lines(scan)
    seen = [w for w in range(len(ROOM)) if np.count_nonzero(which == w) >= 20]
    assert len(lines) == len(seen) >= 2
    for w in seen:
        rho, alpha = true_line(ROOM[w], pose)
        (i,) = [i for i in range(len(lines))
                if angle_diff(lines.alpha[i], alpha) < math.radians(5)
                and abs(lines.rho[i] - rho) < 0.2]
        assert abs(lines.rho[i] - rho) < 0.01
        assert angle_diff(lines.alpha[i], alpha) < math.radians(0.5)
        assert lines.rho[i] >= 0


def test_splits_a_wall_at_a_wide_gap_and_keeps_endpoints() -> None:
    walls = np.array([[-4, 2, -1, 2], [2, 2, 5, 2]], dtype=float)  # a 3 m opening
    lines = extract_lines(raycast(walls, (0.0, 0.0, math.pi / 2), sigma=0.003,
                                  rng=np.random.default_rng(1)))
    assert len(lines) == 2
    # robot faces +y, so robot x = world y (2 m ahead) and robot y = -world x
    assert np.abs(lines.endpoints[..., 0] - 2.0).max() < 0.02
    ends = sorted(sorted(-lines.endpoints[i, :, 1]) for i in range(2))
    # inner ends within a beam spacing; far ends at grazing incidence within 0.1 m
    assert ends[0] == pytest.approx([-4, -1], abs=0.1)
    assert ends[1] == pytest.approx([2, 5], abs=0.1)
    assert ends[0][1] == pytest.approx(-1, abs=0.03) and ends[1][0] == pytest.approx(2, abs=0.03)


def test_merges_collinear_pieces_across_a_door() -> None:
    walls = np.array([[-3, 2, -0.4, 2], [0.4, 2, 3, 2]], dtype=float)  # 0.8 m door
    lines = extract_lines(raycast(walls, (0.0, 0.0, 0.0), sigma=0.003,
                                  rng=np.random.default_rng(2)))
    assert len(lines) == 1
    assert lines.rho[0] == pytest.approx(2.0, abs=0.01)


def test_tls_covariance_matches_monte_carlo() -> None:
    rng = np.random.default_rng(3)
    x = np.linspace(-1.0, 2.0, 60)
    sigma = 0.01
    fits = [fit_line_tls(np.column_stack((x, 3.0 + sigma * rng.standard_normal(60))), 1e-4)
            for _ in range(2000)]
    est = np.array([[f.rho, f.alpha] for f in fits])
    emp = np.cov(est.T)
    pred = np.mean([f.cov for f in fits], axis=0)
    assert np.sqrt(np.diag(emp)) == pytest.approx(np.sqrt(np.diag(pred)), rel=0.1)
    corr_emp = emp[0, 1] / math.sqrt(emp[0, 0] * emp[1, 1])
    corr_pred = pred[0, 1] / math.sqrt(pred[0, 0] * pred[1, 1])
    assert corr_emp == pytest.approx(corr_pred, abs=0.1)


def test_mount_offset_moves_lines_into_the_robot_frame() -> None:
    scan = raycast(ROOM, (0.7, 0.3, 0.0), sigma=0.0)  # the sensor is at x = 0.7
    mounted = LaserScan(0.0, scan.angle_min_rad, scan.angle_increment_rad, scan.ranges_m,
                        scan.max_range_m, scan.flags, Pose2(-0.2, 0.0, 0.0))
    lines = extract_lines(mounted)
    (front,) = [i for i in range(len(lines)) if angle_diff(lines.alpha[i], 0.0) < 0.01]
    # the robot centre is 0.2 m ahead of the sensor, so 0.2 m closer to the wall x = 5
    assert lines.rho[front] == pytest.approx(5.0 - 0.7 - 0.2, abs=0.005)


def test_no_returns_and_clutter_give_no_lines() -> None:
    empty = raycast(np.zeros((0, 4)), (0.0, 0.0, 0.0))
    assert len(extract_lines(empty)) == 0
    rng = np.random.default_rng(4)
    noise = LaserScan(0.0, -math.pi / 2, math.pi / 180, rng.uniform(0.5, 6.0, 181), 30.0)
    assert len(extract_lines(noise)) <= 1


def _plain_runs(pts: NDArray[np.float64], r: NDArray[np.float64], bearing: NDArray[np.float64],
                dphi: float, idx: list[int], alpha: float, cfg: LineConfig) -> list[list[int]]:
    """The gap split as a plain loop, keeping runs of min_points spanning min_length_m."""
    runs: list[list[int]] = [[idx[0]]] if idx else []
    for a, b in itertools.pairwise(idx):
        incid = max(abs(math.cos(bearing[a] - alpha)), 0.2)
        limit = min(max(cfg.gap_factor * dphi * r[a] / incid, cfg.min_gap_m), cfg.max_gap_m)
        if math.dist(pts[a], pts[b]) > limit:
            runs.append([])
        runs[-1].append(b)
    return [run for run in runs if len(run) >= cfg.min_points
            and math.dist(pts[run[0]], pts[run[-1]]) >= cfg.min_length_m]


@pytest.mark.parametrize("seed", range(4))
def test_split_runs_keeps_exactly_the_runs_a_plain_loop_keeps(seed: int) -> None:
    rng = np.random.default_rng(seed)
    walls = np.array([[-4, 2, -1, 2], [-0.8, 2.1, 3, 2.1], [3.5, 2, 6, 2], [2, -3, 2, -1]],
                     dtype=float)
    scan = raycast(walls, (0.0, 0.0, math.pi / 2), sigma=0.005, rng=rng)
    cfg = LineConfig()
    pts = scan_points(scan, cfg)
    sc = _Scan.of(pts, abs(scan.angle_increment_rad), cfg)
    idx = np.flatnonzero(rng.random(len(pts)) < 0.8)  # support with holes, as claimed points
    alpha = float(rng.uniform(-math.pi, math.pi))
    got = [run.tolist() for run in _split_runs(sc, idx, alpha, cfg)]
    expect = _plain_runs(pts, sc.r, sc.bearing, sc.dphi, idx.tolist(), alpha, cfg)
    assert got == expect and len(expect) >= 2


@pytest.mark.parametrize(("log", "count", "rho_sum", "ends_sum", "points"), [
    ("mit-csail/mit-csail.clf", 238, 894.0110505624069, 2849.3872578204396, 7257),
    ("intel/intel.gfs.log", 270, 719.2763945563198, 2648.2179156148736, 8123),
])
def test_lines_of_real_scans_are_those_of_the_reference_extractor(
        shared_dir: Path, log: str, count: int, rho_sum: float, ends_sum: float,
        points: int) -> None:
    """Pinned to the output of the extractor before its loop was restructured (the first 60
    scans of each log): the restructuring changed the cost, not the lines."""
    scans = [m.scan for m in read_carmen(shared_dir / "data/slam" / log, max_lasers=60).lasers]
    lines = [extract_lines(s) for s in scans]
    assert sum(len(x) for x in lines) == count
    assert sum(float(x.rho.sum()) for x in lines) == pytest.approx(rho_sum, rel=1e-12)
    assert sum(float(np.abs(x.endpoints).sum()) for x in lines) == pytest.approx(ends_sum,
                                                                                 rel=1e-12)
    assert sum(int(x.n_points.sum()) for x in lines) == points
