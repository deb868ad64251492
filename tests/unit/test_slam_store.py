"""The copy-on-write landmark store and the association's spatial query."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

import agent.estimation.slam_association as slam_association
import agent.estimation.slam_store as slam_store
from agent.estimation.carmen import read_carmen
from agent.estimation.fastslam import best_map, init_slam, slam_update
from agent.estimation.slam_eval import relative
from agent.estimation.slam_geometry import wrap
from agent.estimation.slam_store import LandmarkStore, near_pairs, new_store
from agent.estimation.slam_types import SlamConfig, SlamState
from agent.types import Pose2
from tests.worlds import raycast

OFFICE = np.array([  # x1 y1 x2 y2, m: a 14 x 9 m loop around a block, some furniture
    [0, 0, 14, 0], [14, 0, 14, 9], [14, 9, 0, 9], [0, 9, 0, 0],
    [3, 3, 11, 3], [11, 3, 11, 6], [11, 6, 3, 6], [3, 6, 3, 3],
    [6, 0, 6, 1.0], [0, 4.5, 1.0, 4.5], [12.5, 7.0, 13.2, 7.6],
], dtype=float)


def _path(n: int) -> NDArray[np.float64]:
    """Poses (n, 3) every 0.25 m along the corridor south of the block, then up its east."""
    pts = [np.array([1.5 + 0.25 * i, 1.5]) for i in range(44)]
    pts += [np.array([12.5, 1.5 + 0.25 * i]) for i in range(1, 24)]
    xy = np.array(pts[:n])
    d = np.diff(np.vstack((xy, xy[-1:] + (xy[-1:] - xy[-2:-1]))), axis=0)
    return np.column_stack((xy, np.arctan2(d[:, 1], d[:, 0])))


def _run(n: int, particles: int = 6, seed: int = 3) -> list[SlamState]:
    truth = _path(n)
    rng = np.random.default_rng(seed)
    u = relative(truth[:-1], truth[1:])
    noisy = u + rng.normal(scale=[0.01, 0.005, 0.01], size=u.shape)
    st = init_slam(SlamConfig(n_particles=particles), Pose2(*truth[0]))
    srng = np.random.default_rng(seed + 1)
    states = []
    for i in range(n):
        scan = raycast(OFFICE, tuple(truth[i]), beams=181, sigma=0.01, rng=rng)
        st = slam_update(st, Pose2(*noisy[i - 1]) if i else Pose2(0.0, 0.0, 0.0), scan, srng)
        states.append(st)
    return states


def _same_map(a: SlamState, b: SlamState) -> None:
    assert np.array_equal(a.poses, b.poses) and np.array_equal(a.score, b.score)
    ma, mb = best_map(a), best_map(b)
    assert np.array_equal(ma.mu, mb.mu) and np.array_equal(ma.ends, mb.ends)
    assert np.array_equal(ma.hits, mb.hits)
    # every particle's landmarks, in slot order (compaction drops dead slots, keeps order)
    assert np.array_equal(a.lm_valid.sum(axis=1), b.lm_valid.sum(axis=1))
    assert np.array_equal(a.lm_mu[a.lm_valid], b.lm_mu[b.lm_valid])
    assert np.array_equal(a.lm_cov[a.lm_valid], b.lm_cov[b.lm_valid])


@pytest.mark.parametrize("seed", range(5))
def test_near_pairs_returns_exactly_the_pairs_a_brute_force_search_finds(seed: int) -> None:
    rng = np.random.default_rng(seed)
    store = new_store(cap_rows=4, cap_slots=64)
    n = 50
    store.add_slots(n, 0)
    lo = rng.uniform(-20, 20, (n, 2))
    store.slot_box[:n] = np.hstack((lo, lo + rng.uniform(0, 6, (n, 2))))
    store.slot_ref[:n] = rng.uniform(-math.pi, math.pi, n)
    store.slot_dev[:n] = rng.uniform(0, 0.1, n)
    z = 12
    o_lo = rng.uniform(-20, 20, (z, 2))
    o_hi = o_lo + rng.uniform(0, 8, (z, 2))
    heading = rng.uniform(-math.pi, math.pi, z)
    tol = 0.5
    s, k = near_pairs(store, n, o_lo, o_hi, heading, tol)
    expect = []
    for i, j in itertools.product(range(n), range(z)):
        x0, y0, x1, y1 = store.slot_box[i]
        boxes = x0 <= o_hi[j, 0] and x1 >= o_lo[j, 0] and y0 <= o_hi[j, 1] and y1 >= o_lo[j, 1]
        turn = abs(float(wrap(np.array(heading[j] - store.slot_ref[i]))))
        if boxes and turn <= tol + store.slot_dev[i]:
            expect.append((i, j))
    assert list(zip(s.tolist(), k.tolist(), strict=True)) == expect
    assert 0 < len(expect) < n * z  # the query is selective, and not empty


def test_slot_boxes_and_headings_cover_every_row_written_for_the_slot() -> None:
    store = new_store(cap_rows=16, cap_slots=4)
    slots = store.add_slots(2, born=0)
    ends = np.array([[[0, 0], [1, 0]], [[5, 5], [5, 6]], [[-1, 0.1], [0.5, 0.1]]], dtype=float)
    mu = np.array([[0.0, math.pi - 0.01], [5.0, 0.0], [0.1, -math.pi + 0.02]])
    store.add_rows(mu, np.tile(np.eye(2), (3, 1, 1)), ends, np.ones(3, np.int32),
                   slots[[0, 1, 0]])
    assert store.slot_box[0].tolist() == [-1, 0, 1, 0.1]
    assert store.slot_box[1].tolist() == [5, 5, 5, 6]
    # the reference is one row's heading; the two are 0.03 rad apart across the ±pi seam
    assert store.slot_ref[0] in (mu[0, 1], mu[2, 1])
    assert store.slot_dev[0] == pytest.approx(0.03)
    assert store.slot_dev[1] == 0.0


def test_association_with_the_spatial_query_equals_a_search_of_every_slot(
        monkeypatch: pytest.MonkeyPatch) -> None:
    states = _run(24)
    rng = np.random.default_rng(0)
    scan = raycast(OFFICE, (7.4, 1.5, 0.02), beams=181, sigma=0.01, rng=rng)
    st = states[-1]
    from agent.estimation.fastslam import extract_lines
    lines = extract_lines(scan, st.config.lines)
    z = np.column_stack((lines.rho, lines.alpha))
    r = np.tile(np.eye(2) * 1e-4, (len(z), 1, 1))
    pose_cov = np.tile(np.diag([0.05, 0.05, 0.01]) ** 2, (st.n_particles, 1, 1))
    poses = st.poses.copy()
    fast = slam_association.associate(st, poses, pose_cov, z, r, lines.endpoints)

    def every_pair(store: LandmarkStore, n_slots: int, *args: object
                   ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        s, k = np.nonzero(np.ones((n_slots, len(z)), bool))
        return s.astype(np.intp), k.astype(np.intp)

    monkeypatch.setattr(slam_association, "near_pairs", every_pair)
    slow = slam_association.associate(st, poses, pose_cov, z, r, lines.endpoints)
    assert fast.use.sum() >= len(z)  # the walls in view are matched, in every particle
    for field in ("landmark", "row", "use", "new", "merge"):
        assert np.array_equal(getattr(fast, field), getattr(slow, field)), field


def test_compacting_the_store_often_changes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    roomy = _run(30)
    monkeypatch.setattr(slam_store, "ROOM_FACTOR", 1)  # no spare room: compact every scan
    monkeypatch.setattr("agent.estimation.fastslam.empty_store",
                        lambda: new_store(cap_rows=2, cap_slots=1))
    tight = _run(30)
    for a, b in zip(roomy, tight, strict=True):
        _same_map(a, b)
    assert tight[-1].store.n_rows < roomy[-1].store.n_rows  # dead rows were dropped


def test_updating_an_older_state_forks_the_store_and_leaves_newer_states_intact() -> None:
    states = _run(12)
    old, newer = states[5], states[6]
    snapshot = newer.lm_mu.copy(), best_map(newer).ends.copy()
    scan = raycast(OFFICE, (3.0, 1.5, 0.0), beams=181, sigma=0.01,
                   rng=np.random.default_rng(9))
    a = slam_update(old, Pose2(0.25, 0.0, 0.0), scan, np.random.default_rng(5))
    b = slam_update(old, Pose2(0.25, 0.0, 0.0), scan, np.random.default_rng(5))
    _same_map(a, b)
    assert a.store is not old.store  # old was not the latest writer: it got its own copy
    assert np.array_equal(newer.lm_mu, snapshot[0])
    assert np.array_equal(best_map(newer).ends, snapshot[1])
    # the chain continues in place from its newest state, as if nothing had happened
    again = _run(12)
    _same_map(states[-1], again[-1])


def test_resampled_particles_share_rows_until_they_update_them() -> None:
    states = _run(30)
    st = states[-1]
    rows = st.lm_row[st.lm_row >= 0]
    assert len(np.unique(rows)) < len(rows)  # shared between particles
    # a scan writes rows only for the landmarks it updates, merges or creates
    grown = [b.store.n_rows - a.store.n_rows for a, b in itertools.pairwise(states)
             if a.store is b.store]
    assert grown and max(grown) <= 3 * st.n_particles * 8


def test_unconfirmed_landmarks_are_dropped_after_the_tentative_steps() -> None:
    cfg = SlamConfig(n_particles=2, match=None, tentative_steps=3)
    walls = np.array([[2, -3, 2, 3], [-1, 1.5, 0.5, 1.5]], dtype=float)  # wall, then a bench
    st = init_slam(cfg)
    rng = np.random.default_rng(1)
    st = slam_update(st, Pose2(0, 0, 0), raycast(walls, (0.0, 0.0, 0.0), sigma=0.003, rng=rng),
                     rng)
    assert st.lm_valid.sum(axis=1).tolist() == [2, 2]
    for _ in range(4):  # the bench is gone, the wall is seen again
        st = slam_update(st, Pose2(0, 0, 0), raycast(walls[:1], (0.0, 0.0, 0.0), sigma=0.003,
                                                     rng=rng), rng)
    assert st.lm_valid.sum(axis=1).tolist() == [1, 1]
    assert best_map(st).hits.tolist() == [5]


@pytest.mark.slow
def test_mit_log_map_size_does_not_grow_the_candidates(shared_dir: Path) -> None:
    """Over the first 400 MIT scans the map grows several times; the slots the spatial
    query hands to the association stay a small, bounded set (the cost per scan is flat)."""
    lasers = read_carmen(shared_dir / "data/slam/mit-csail/mit-csail.clf", max_lasers=400).lasers
    odom = np.array([[m.odom.x_m, m.odom.y_m, m.odom.theta_rad] for m in lasers])
    deltas = np.vstack((np.zeros(3), relative(odom[:-1], odom[1:])))
    seen: list[tuple[int, int]] = []
    real = slam_association.near_pairs

    def counting(store: LandmarkStore, n_slots: int, *args: object
                 ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        out = real(store, n_slots, *args)  # type: ignore[arg-type]
        seen.append((n_slots, len(np.unique(out[0]))))
        return out

    slam_association.near_pairs = counting  # type: ignore[assignment]
    try:
        st = init_slam(SlamConfig(), Pose2(*odom[0]))
        rng = np.random.default_rng(0)
        for m, d in zip(lasers, deltas, strict=True):
            st = slam_update(st, Pose2(*map(float, d)), m.scan, rng)
    finally:
        slam_association.near_pairs = real
    slots, near = np.array(seen).T
    assert slots[-50:].mean() > 3 * slots[:50].mean()
    assert near[-50:].mean() < 0.5 * slots[-50:].mean()
