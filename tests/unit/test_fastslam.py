"""FastSLAM with line landmarks: models, Jacobians, weights, association, a synthetic run."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.stats import multivariate_normal
from test_scan_lines import raycast

from agent.estimation.fastslam import (
    best_map,
    best_pose,
    best_trajectory,
    init_slam,
    slam_update,
    slam_update_lines,
)
from agent.estimation.occupancy import GridConfig, build_grid, grid_image, to_occupancy_grid
from agent.estimation.scan_lines import LineSet
from agent.estimation.slam_association import associate
from agent.estimation.slam_eval import ate, relative
from agent.estimation.slam_geometry import compose, wrap
from agent.estimation.slam_landmarks import (
    init_line,
    line_jacobians,
    predict_line,
    with_landmarks,
)
from agent.estimation.slam_particles import low_variance_resample, motion_covariance, pose_proposal
from agent.estimation.slam_types import SlamConfig, SlamState
from agent.maps.grid import FREE, OCCUPIED, UNKNOWN
from agent.maps.ros import load_ros_map, save_ros_map
from agent.types import Pose2


def numeric_jacobian(f: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                     x: NDArray[np.float64], eps: float = 1e-6) -> NDArray[np.float64]:
    cols = []
    for i in range(len(x)):
        dx = np.zeros_like(x)
        dx[i] = eps
        d = f(x + dx) - f(x - dx)
        d[1] = wrap(d[1])
        cols.append(d / (2 * eps))
    return np.array(cols).T


@pytest.mark.parametrize("seed", range(5))
def test_measurement_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mu = np.array([rng.uniform(-5, 5), rng.uniform(-math.pi, math.pi)])
    pose = np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-math.pi, math.pi)])
    h, g = line_jacobians(mu, pose)
    assert h == pytest.approx(numeric_jacobian(lambda m: predict_line(m, pose), mu), abs=1e-6)
    assert g == pytest.approx(numeric_jacobian(lambda x: predict_line(mu, x), pose), abs=1e-6)


def test_init_line_inverts_the_measurement_model() -> None:
    rng = np.random.default_rng(1)
    z = np.column_stack((rng.uniform(0.2, 8, 50), rng.uniform(-math.pi, math.pi, 50)))
    poses = rng.uniform(-4, 4, (50, 3))
    back = predict_line(init_line(z, poses), poses)
    assert back[:, 0] == pytest.approx(z[:, 0], abs=1e-12)
    assert wrap(back[:, 1] - z[:, 1]) == pytest.approx(np.zeros(50), abs=1e-12)


def test_oriented_lines_tell_the_faces_of_a_wall_apart() -> None:
    # wall x = 2 seen from x = 0 and from x = 4: the same infinite line, opposite alpha
    a = init_line(np.array([2.0, 0.0]), np.array([0.0, 0.0, 0.0]))
    b = init_line(np.array([2.0, math.pi]), np.array([4.0, 0.0, 0.0]))
    assert abs(wrap(a[1] - b[1])) == pytest.approx(math.pi)
    assert predict_line(a, np.array([4.0, 0.0, 0.0]))[0] < 0  # faces away from x = 4


def _random_problem(rng: np.random.Generator, p: int, z: int) -> tuple[NDArray[np.float64], ...]:
    pred = rng.uniform(-2, 2, (p, 3))
    a = rng.normal(size=(p, 3, 3))
    pcov = a @ a.transpose(0, 2, 1) * 1e-3 + np.eye(3) * 1e-4
    mu = np.column_stack((rng.uniform(1, 6, z), rng.uniform(-math.pi, math.pi, z)))
    mu = np.broadcast_to(mu, (p, z, 2)).copy()
    b = rng.normal(size=(p, z, 2, 2))
    sig = b @ b.transpose(0, 1, 3, 2) * 1e-3 + np.eye(2) * 1e-5
    c = rng.normal(size=(z, 2, 2))
    r = c @ c.transpose(0, 2, 1) * 1e-3 + np.eye(2) * 1e-5
    zs = predict_line(mu[0], pred[0]) + rng.normal(scale=0.03, size=(z, 2))
    return pred, pcov, mu, sig, zs, r


def test_weight_is_the_joint_likelihood_with_innovation_covariance() -> None:
    rng = np.random.default_rng(2)
    pred, pcov, mu, sig, z, r = _random_problem(rng, 4, 3)
    mask = np.array([[1, 1, 1], [1, 0, 1], [0, 0, 1], [0, 0, 0]], dtype=bool)
    prop = pose_proposal(pred, pcov, mu, sig, z, r, mask)
    for p in range(4):
        ks = np.flatnonzero(mask[p])
        if not len(ks):
            assert prop.log_lik[p] == pytest.approx(0.0, abs=1e-9)
            continue
        h, g = line_jacobians(mu[p, ks], pred[p])
        zhat = predict_line(mu[p, ks], pred[p])
        nu = z[ks] - zhat
        nu[:, 1] = wrap(nu[:, 1])
        n = len(ks)
        full = np.zeros((2 * n, 2 * n))
        gs = np.zeros((2 * n, 3))
        for j, k in enumerate(ks):
            full[2 * j:2 * j + 2, 2 * j:2 * j + 2] = h[j] @ sig[p, k] @ h[j].T + r[k]
            gs[2 * j:2 * j + 2] = g[j]
        full += gs @ pcov[p] @ gs.T
        expect = multivariate_normal(np.zeros(2 * n), full).logpdf(nu.ravel())
        assert prop.log_lik[p] == pytest.approx(expect, rel=1e-9, abs=1e-9)
        # proposal = Gaussian posterior of the pose given those observations (Kalman form)
        gain = pcov[p] @ gs.T @ np.linalg.inv(full)
        mean = pred[p] + gain @ nu.ravel()
        assert wrap(prop.mean[p] - mean) == pytest.approx(np.zeros(3), abs=1e-9)
        assert prop.cov[p] == pytest.approx(pcov[p] - gain @ gs @ pcov[p], abs=1e-12)


def test_weight_without_pose_noise_is_N_of_H_sigma_Ht_plus_R_not_landmark_cov() -> None:
    mu = np.array([[[3.0, 0.3]]])
    sig = np.array([[[[0.04, 0.01], [0.01, 0.02]]]])
    r = np.array([[[0.01, 0.0], [0.0, 0.003]]])
    pred = np.array([[0.5, -0.4, 0.2]])
    z = predict_line(mu[0], pred[0]) + np.array([[0.1, -0.05]])
    prop = pose_proposal(pred, np.eye(3)[None] * 1e-12, mu, sig, z, r, np.ones((1, 1), bool))
    h, _ = line_jacobians(mu[0, 0], pred[0])
    q = h @ sig[0, 0] @ h.T + r[0]  # hand computation: H = [[1, x sin a - y cos a], [0, 1]]
    assert h == pytest.approx(np.array([[1, 0.5 * math.sin(0.3) + 0.4 * math.cos(0.3)], [0, 1]]))
    nu = np.array([0.1, -0.05])
    hand = -0.5 * nu @ np.linalg.solve(q, nu) - 0.5 * math.log(np.linalg.det(2 * math.pi * q))
    assert prop.log_lik[0] == pytest.approx(hand, abs=1e-6)
    wrong = multivariate_normal(np.zeros(2), sig[0, 0]).logpdf(nu)  # PythonRobotics #138
    assert abs(prop.log_lik[0] - wrong) > 0.1


def _state_with(landmarks: list[tuple[float, float, float, float, float, float]],
                sigma: float = 0.02) -> SlamState:
    """A one-particle state holding landmarks (rho, alpha, x0, y0, x1, y1), seen twice."""
    st = init_slam(SlamConfig(n_particles=1, match=None))
    arr = np.array(landmarks, dtype=float)
    m = len(arr)
    return with_landmarks(st, arr[:, :2], np.tile(np.eye(2) * sigma**2, (m, 1, 1)),
                          arr[:, 2:].reshape(m, 2, 2), np.full(m, 2))


def _obs(rho: float, alpha: float, ends: list[list[float]]
         ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    z = np.array([[rho, alpha]])
    r = np.eye(2)[None] * 1e-4
    return z, r, np.array([ends], dtype=float)


def test_association_keeps_collinear_parallel_walls_of_different_rooms_apart() -> None:
    # two walls facing the robot side (alpha = +90 deg), 0.3 m apart, far apart along x
    st = _state_with([(2.0, math.pi / 2, 0, 2, 4, 2), (2.3, math.pi / 2, 8, 2.3, 12, 2.3)])
    pose = np.array([[10.0, 0.0, 0.0]])
    pcov = np.diag([0.3**2, 0.3**2, 0.01**2])[None]  # large: Mahalanobis alone is ambiguous
    z, r, ends = _obs(2.05, math.pi / 2, [[-1.5, 2.05], [1.5, 2.05]])  # truly wall 2, seen low
    a = associate(st, pose, pcov, z, r, ends)
    assert a.landmark[0, 0] == 1
    # only the far wall in the map: the observation does not overlap it -> new landmark
    only_far = _state_with([(2.0, math.pi / 2, 0, 2, 4, 2)])
    a = associate(only_far, pose, pcov, z, r, ends)
    assert a.landmark[0, 0] == -1 and a.new[0, 0]


def test_association_tells_corridor_walls_by_orientation() -> None:
    # corridor y in [-1, 1]: left wall faces +y from inside, right wall faces -y
    st = _state_with([(1.0, math.pi / 2, 0, 1, 10, 1), (1.0, -math.pi / 2, 0, -1, 10, -1)])
    pose = np.array([[5.0, 0.0, 0.0]])
    pcov = np.diag([0.05**2, 0.05**2, 0.01**2])[None]
    z = np.array([[1.0, -math.pi / 2], [1.0, math.pi / 2]])
    r = np.tile(np.eye(2) * 1e-4, (2, 1, 1))
    ends = np.array([[[-2, -1], [2, -1]], [[-2, 1], [2, 1]]], dtype=float)
    a = associate(st, pose, pcov, z, r, ends)
    assert a.landmark[0].tolist() == [1, 0]


@pytest.mark.parametrize("seed", range(10))
def test_low_variance_resampling_keeps_floor_or_ceil_of_n_w(seed: int) -> None:
    w = np.array([0.05, 0.2, 0.3, 0.45, 0.0])
    idx = low_variance_resample(w, np.random.default_rng(seed))
    counts = np.bincount(idx, minlength=5)
    expect = len(w) * w
    assert counts.sum() == 5 and counts[4] == 0
    assert np.all((counts == np.floor(expect)) | (counts == np.ceil(expect)))
    assert np.array_equal(idx, low_variance_resample(w, np.random.default_rng(seed)))


def test_uniform_weights_resample_to_every_particle_once() -> None:
    idx = low_variance_resample(np.full(1000, 1e-3), np.random.default_rng(1))
    assert idx.tolist() == list(range(1000))


def test_update_is_pure_and_deterministic() -> None:
    st = init_slam(SlamConfig(n_particles=8))
    scan = raycast(ROOM_T, (1.0, 1.0, 0.2))
    a = slam_update(st, Pose2(0, 0, 0), scan, np.random.default_rng(3))
    b = slam_update(a, Pose2(0.2, 0.0, 0.05), raycast(ROOM_T, (1.2, 1.0, 0.25)),
                    np.random.default_rng(4))
    before = a.lm_mu.copy(), a.poses.copy()
    again = slam_update(a, Pose2(0.2, 0.0, 0.05), raycast(ROOM_T, (1.2, 1.0, 0.25)),
                        np.random.default_rng(4))
    assert np.array_equal(a.lm_mu, before[0]) and np.array_equal(a.poses, before[1])
    assert np.array_equal(b.poses, again.poses) and np.array_equal(b.lm_mu, again.lm_mu)
    assert len(best_map(b).mu) >= 3


def test_small_motions_are_accumulated_not_processed() -> None:
    cfg = SlamConfig(n_particles=4, min_update_trans_m=0.1, min_update_rot_rad=0.1, match=None)
    st = slam_update_lines(init_slam(cfg), Pose2(0, 0, 0), LineSet.empty(),
                           np.random.default_rng(0))
    for _ in range(3):
        st = slam_update_lines(st, Pose2(0.02, 0.0, 0.0), LineSet.empty(),
                               np.random.default_rng(0))
    assert st.step == 1
    first = st.poses[0, 0]  # the processed first scan sampled the noise floor once
    assert best_pose(st).x_m == pytest.approx(first + 0.06, abs=1e-3)
    assert best_trajectory(st)[-1][0] == pytest.approx(best_pose(st).x_m)
    assert len(best_trajectory(st)) == 5  # start + one row per call


# --------------------------------------------------------------------- synthetic run

ROOM_T = np.array([  # a 14 x 9 m office loop around a central block, with some furniture
    [0, 0, 14, 0], [14, 0, 14, 9], [14, 9, 0, 9], [0, 9, 0, 0],
    [3, 3, 11, 3], [11, 3, 11, 6], [11, 6, 3, 6], [3, 6, 3, 3],
    [6, 0, 6, 1.0], [9, 9, 9, 8.0], [0, 4.5, 1.0, 4.5], [13, 4.0, 14, 4.0],
    [12.5, 7.0, 13.2, 7.6],
], dtype=float)


def _loop_path(laps: int = 2) -> NDArray[np.float64]:
    corners = np.array([[1.5, 1.5], [12.5, 1.5], [12.5, 7.5], [1.5, 7.5], [1.5, 1.5]])
    pts = []
    for a, b in itertools.pairwise(corners):
        k = int(np.linalg.norm(b - a) / 0.25)
        pts += [a + (b - a) * i / k for i in range(k)]
    xy = np.array(pts * laps)
    d = np.diff(np.vstack((xy, xy[:1])), axis=0)
    return np.column_stack((xy, np.arctan2(d[:, 1], d[:, 0])))


def _drive(config: SlamConfig, seed: int) -> tuple[NDArray[np.float64], ...]:
    truth = _loop_path()
    rng = np.random.default_rng(seed)
    u = relative(truth[:-1], truth[1:])
    d = np.hypot(u[:, 0], u[:, 1])
    noisy = u + rng.standard_normal(u.shape) * np.column_stack(
        (0.03 * d, 0.01 * d, 0.03 * np.abs(u[:, 2]) + math.radians(1.5) * d))
    noisy[:, 2] += math.radians(1.0) * d  # systematic heading drift
    odom = [truth[0]]
    for step in noisy:
        odom.append(compose(odom[-1], step))
    st = init_slam(config, Pose2(*truth[0]))
    srng = np.random.default_rng(seed + 1)
    for i in range(len(truth)):
        scan = raycast(ROOM_T, tuple(truth[i]), beams=181, sigma=0.01, rng=rng)
        delta = Pose2(*noisy[i - 1]) if i else Pose2(0.0, 0.0, 0.0)
        st = slam_update(st, delta, scan, srng)
    return truth, np.array(odom), best_trajectory(st)[1:]


@pytest.mark.parametrize("match", [True, False], ids=["registered", "odometry-only"])
def test_slam_beats_odometry_in_a_synthetic_office(match: bool) -> None:
    cfg = SlamConfig(n_particles=20) if match else SlamConfig(n_particles=20, match=None)
    truth, odom, est = _drive(cfg, seed=11)
    odo_ate = ate(odom[:, :2], truth[:, :2]).rmse_m
    slam_ate = ate(est[:, :2], truth[:, :2]).rmse_m
    final = np.hypot(*(est[-1, :2] - truth[-1, :2]))
    assert odo_ate > 0.3
    assert slam_ate < 0.1 * odo_ate and slam_ate < 0.08
    assert final < 0.1
    assert np.degrees(np.abs(wrap(est[:, 2] - truth[:, 2]))).max() < 2.0


def test_motion_covariance_grows_with_the_step() -> None:
    cfg = SlamConfig()
    small = motion_covariance(np.array([0.1, 0.0, 0.0]), cfg)
    big = motion_covariance(np.array([1.0, 0.0, 0.5]), cfg)
    assert np.all(np.diag(big) > np.diag(small))


# --------------------------------------------------------------------- occupancy grid


def test_occupancy_grid_marks_walls_and_free_space_in_grid_orientation(tmp_path: Path) -> None:
    poses = np.array([[2.0, 2.0, 0.0], [4.0, 2.0, 1.5], [12.0, 7.5, -1.6]])
    scans = [raycast(ROOM_T, tuple(p), beams=361) for p in poses]
    grid = build_grid(scans, poses, GridConfig(resolution_m=0.05))
    occ = to_occupancy_grid(grid)
    ends, mids = [], []
    for p, scan in zip(poses, scans, strict=True):
        b = p[2] + scan.bearings_rad
        d = np.column_stack((np.cos(b), np.sin(b)))
        ends.append(p[:2] + scan.ranges_m[:, None] * d)
        mids.append(p[:2] + 0.5 * scan.ranges_m[:, None] * d)
    r, c = occ.to_cell(*np.vstack(ends).T)
    assert np.mean(occ.data[r, c] == OCCUPIED) > 0.9  # a few ends share a cell with a pass
    r, c = occ.to_cell(*np.vstack(mids).T)
    assert np.all(occ.data[r, c] == FREE)
    r, c = occ.to_cell(np.array([7.0]), np.array([4.5]))  # inside the block: never seen
    assert occ.data[r, c].tolist() == [UNKNOWN]
    # row 0 is the bottom (y = origin): the floor wall y = 0 is near row 0, not the top
    r, _ = occ.to_cell(np.array([2.0]), np.array([0.0]))
    assert occ.data[r[0], :].max() == OCCUPIED and r[0] < occ.shape[0] // 2
    yaml = save_ros_map(occ, tmp_path / "m.yaml")
    back = load_ros_map(yaml)
    assert np.array_equal(back.data, occ.data)
    assert (back.origin_x_m, back.origin_y_m) == pytest.approx((occ.origin_x_m, occ.origin_y_m))
    img = grid_image(grid)  # image row 0 is the top of the map
    assert img.shape == grid.logodds.shape
    assert img[-1 - r[0]].min() < 100 and img[0].mean() == pytest.approx(127.5, abs=1)
