"""CARMEN log parsing and the SLAM accuracy metrics (relations, ATE)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agent.estimation.carmen import CarmenFormatError, CarmenLaser, CarmenOdom, read_carmen
from agent.estimation.slam_eval import (
    Relations,
    align_rigid,
    ate,
    load_relations,
    match_stamps,
    relations_error,
)
from agent.estimation.slam_geometry import compose
from agent.types import BeamFlag

LOG = """\
# a comment line
PARAM robot_frontlaser_offset 0.25 1000.0 host 0.1
ODOM 1.0 2.0 0.5 0.3 -0.1 0.0 1000.5 host 0.6
FLASER 5 1.0 2.0 81.91 3.0 4.0 10.0 20.0 0.1 11.0 21.0 0.2 1001.0 host 1.1
FLASER 4 1.0 1.0 1.0 1.0 0 0 0 0 0 0 1002.0 host 2.1
ROBOTLASER1 0 -1.5 3.0 0.5 50.0 0.01 0 7 1 2 3 4 5 6 7 2 9 9 \
1.0955336 2.0295520 0.3 1.0 2.0 0.3 0.4 0.0 0.5 0.5 0.1 1003.0 host 3.1
SYNC whatever 1004.0 host 4.1
"""


def test_parses_flaser_odom_robotlaser_and_params() -> None:
    log = read_carmen(LOG.splitlines())
    assert log.params["robot_frontlaser_offset"] == "0.25"
    (odom,) = log.odometry
    assert isinstance(odom, CarmenOdom)
    assert (odom.pose.x_m, odom.pose.y_m, odom.pose.theta_rad) == (1.0, 2.0, 0.5)
    assert (odom.v_mps, odom.w_radps, odom.stamp_s, odom.logger_stamp_s) == (0.3, -0.1, 1000.5, 0.6)
    first, even, robot = log.lasers
    assert isinstance(first, CarmenLaser)
    assert first.stamp_s == 1001.0 and first.logger_stamp_s == 1.1
    assert first.pose.x_m == 10.0 and first.odom.x_m == 11.0 and first.odom.theta_rad == 0.2
    s = first.scan
    assert s.angle_min_rad == pytest.approx(-math.pi / 2)
    assert s.angle_increment_rad == pytest.approx(math.pi / 4)  # 5 beams over 180 deg
    assert s.flags is not None and s.flags.tolist() == [0, 0, BeamFlag.NO_RETURN, 0, 0]
    assert s.mount.x_m == 0.25  # from the PARAM line before it
    assert even.scan.angle_increment_rad == pytest.approx(math.pi / 4)  # 4 beams: pi / n
    r = robot.scan
    assert len(r.ranges_m) == 7 and r.angle_min_rad == -1.5 and r.angle_increment_rad == 0.5
    assert r.max_range_m == 50.0
    assert r.mount.x_m == pytest.approx(0.1) and r.mount.y_m == pytest.approx(0.0, abs=1e-6)
    assert robot.odom.x_m == 1.0 and robot.stamp_s == 1003.0


def test_bad_known_message_names_the_line() -> None:
    with pytest.raises(CarmenFormatError, match="line 2"):
        read_carmen(["# ok", "FLASER 3 1.0 2.0"])


def test_reads_the_start_of_real_logs(shared_dir: Path) -> None:
    mit = read_carmen(shared_dir / "data/slam/mit-csail/mit-csail.clf", max_lasers=50)
    assert len(mit.lasers) == 50
    scan = mit.lasers[0].scan
    assert len(scan.ranges_m) == 361
    assert scan.angle_increment_rad == pytest.approx(math.radians(0.5))
    stamps = np.array([m.stamp_s for m in mit.lasers])
    assert np.all(np.diff(stamps) > 0) and stamps[0] > 1.1e9
    assert scan.flags is not None and (scan.flags == BeamFlag.NO_RETURN).any()
    intel = read_carmen(shared_dir / "data/slam/intel/intel.gfs.log", max_lasers=20)
    assert len(intel.lasers[0].scan.ranges_m) == 180
    assert intel.lasers[0].scan.angle_increment_rad == pytest.approx(math.radians(1.0))
    assert len(intel.odometry) > 20


def _relations(rows: list[list[float]]) -> Relations:
    a = np.array(rows, dtype=float)
    return Relations(a[:, 0], a[:, 1], a[:, 2:5])


def test_relations_metric_on_a_hand_made_case() -> None:
    # poses at t = 0, 1, 2; the true motions are 1 m forward then a 90 deg turn in place
    stamps = np.array([0.0, 1.0, 2.0])
    est = np.array([[0.0, 0.0, 0.0], [1.1, 0.0, 0.1], [1.1, 0.0, 0.1 + math.pi / 2]])
    rel = _relations([[0, 1, 1.0, 0.0, 0.0], [1, 2, 0.0, 0.0, math.pi / 2],
                      [0, 2, 1.0, 0.0, math.pi / 2], [5, 6, 0.0, 0.0, 0.0]])
    s = relations_error(stamps, est, rel)
    assert s.n_used == 3 and s.n_total == 4
    # errors: (0.1 m, 0.1 rad), (0, 0), (0.1 m, 0.1 rad)
    assert s.trans_mean_m == pytest.approx(0.2 / 3)
    assert s.rot_mean_deg == pytest.approx(math.degrees(0.2) / 3)
    assert s.trans2_mean_m2 == pytest.approx(0.02 / 3)
    assert s.rot2_mean_deg2 == pytest.approx(2 * math.degrees(0.1) ** 2 / 3)


def test_relation_error_is_expressed_in_the_true_relative_frame() -> None:
    # true relation: turn 90 deg; estimate: the same turn plus 0.1 m forward in frame 1
    stamps = np.array([0.0, 1.0])
    est = np.array([[0.0, 0.0, 0.3], compose(np.array([0.0, 0.0, 0.3]),
                                             np.array([0.1, 0.0, math.pi / 2]))])
    s = relations_error(stamps, est, _relations([[0, 1, 0.0, 0.0, math.pi / 2]]))
    assert s.trans_mean_m == pytest.approx(0.1)
    assert s.rot_mean_deg == pytest.approx(0.0, abs=1e-9)


def test_stamp_matching_tolerance_and_distinct_pairs() -> None:
    stamps = np.array([10.0, 10.5, 11.0])
    assert match_stamps(stamps, np.array([10.004, 10.52, 11.0, 9.0]), 0.006).tolist() == [
        0, -1, 2, -1]
    est = np.zeros((3, 3))
    rel = _relations([[10.0, 10.004, 0.3, 0.0, 0.0], [10.0, 11.0, 0.0, 0.0, 0.0]])
    assert relations_error(stamps, est, rel).n_used == 2
    assert relations_error(stamps, est, rel, distinct=True).n_used == 1


def test_ate_after_rigid_alignment() -> None:
    rng = np.random.default_rng(0)
    ref = rng.uniform(-5, 5, (40, 2))
    c, s = math.cos(0.7), math.sin(0.7)
    moved = ref @ np.array([[c, -s], [s, c]]).T + [3.0, -2.0]
    rot, t = align_rigid(moved, ref)
    assert moved @ rot.T + t == pytest.approx(ref, abs=1e-9)
    assert ate(moved, ref).rmse_m == pytest.approx(0.0, abs=1e-9)
    offset = ref.copy()
    offset[::2, 0] += 0.1
    offset[1::2, 0] -= 0.1
    assert ate(offset, ref).rmse_m == pytest.approx(0.1, rel=0.02)


def test_gmapping_intel_trajectory_scores_as_documented(shared_dir: Path) -> None:
    folder = shared_dir / "data/slam/intel"
    log = read_carmen(folder / "intel.gfs.log")
    stamps = np.array([m.stamp_s for m in log.lasers]) + 976052857.337284
    poses = np.array([[m.pose.x_m, m.pose.y_m, m.pose.theta_rad] for m in log.lasers])
    s = relations_error(stamps, poses, load_relations(folder / "intel.relations"))
    assert s.n_used == 129 and s.n_total == 2984
    assert s.trans_mean_m == pytest.approx(0.074, abs=0.001)
    assert s.rot_mean_deg == pytest.approx(1.55, abs=0.01)
