"""Property tests: pose algebra (Pose2), team map merging (sums of log-odds), and the evader
belief staying a probability vector over the free cells under prediction and folding."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_matrix

from agent.estimation import belief as bel
from agent.estimation.map_merge import from_update, merge, to_update
from agent.estimation.occupancy import GridConfig, LogOddsGrid
from agent.maps.grid import FREE, OCCUPIED, OccupancyGrid
from agent.maps.planning import build_planning_grid
from agent.protocol.messages import MAP_LOGODDS_SCALE
from agent.types import Pose2, RobotId, Role, wrap_angle

FAST = settings(max_examples=50, deadline=None)
TOL = 1e-9

# ---------------------------------------------------------------- Pose2

coord = st.floats(-50.0, 50.0, allow_nan=False)
heading = st.floats(-20.0, 20.0, allow_nan=False)  # unwrapped on purpose: compose wraps
poses = st.builds(Pose2, coord, coord, heading)


def assert_same_pose(a: Pose2, b: Pose2) -> None:
    assert abs(a.x_m - b.x_m) < TOL and abs(a.y_m - b.y_m) < TOL, (a, b)
    assert abs(wrap_angle(a.theta_rad - b.theta_rad)) < TOL, (a, b)


IDENTITY = Pose2(0.0, 0.0, 0.0)


@FAST
@given(poses)
def test_a_pose_composed_with_its_inverse_is_the_identity(p: Pose2) -> None:
    assert_same_pose(p.compose(p.inverse()), IDENTITY)
    assert_same_pose(p.inverse().compose(p), IDENTITY)
    assert_same_pose(p.inverse().inverse(), p)


@FAST
@given(poses, poses, poses)
def test_composition_is_associative(a: Pose2, b: Pose2, c: Pose2) -> None:
    assert_same_pose(a.compose(b).compose(c), a.compose(b.compose(c)))


@FAST
@given(poses, poses)
def test_the_inverse_of_a_composition_is_the_reversed_composition_of_inverses(a: Pose2, b: Pose2) -> None:
    assert_same_pose(a.compose(b).inverse(), b.inverse().compose(a.inverse()))


@FAST
@given(poses, poses)
def test_composition_keeps_distances(a: Pose2, b: Pose2) -> None:
    """A rigid motion: the pose ``a`` moves ``b`` and the origin alike, so their distance stays."""
    assert abs(a.compose(b).distance_to(a) - b.distance_to(IDENTITY)) < TOL
    # closed at +pi: wrap_angle(-pi - 4e-16) rounds to +pi (float modulo), harmless
    assert -math.pi <= a.compose(b).theta_rad <= math.pi


# ---------------------------------------------------------------- map merging

RES = 0.05
X0, Y0 = 1.3, -0.7  # a lattice origin that is not a multiple of the resolution


@st.composite
def logodds_grids(draw: st.DrawFn) -> LogOddsGrid:
    """A grid on the common lattice whose cells are whole 1/16 log-odds (as a map message
    carries them), so sums of a few grids are exact in float32."""
    h, w = draw(st.integers(1, 6)), draw(st.integers(1, 6))
    col, row = draw(st.integers(-4, 4)), draw(st.integers(-4, 4))
    q = draw(st.lists(st.integers(-127, 127), min_size=h * w, max_size=h * w))
    data = np.array(q, dtype=np.float32).reshape(h, w) / np.float32(MAP_LOGODDS_SCALE)
    data.flags.writeable = False
    return LogOddsGrid(data, RES, X0 + col * RES, Y0 + row * RES)


def cell_sums(grids: list[LogOddsGrid]) -> dict[tuple[int, int], float]:
    """Summed log-odds per lattice cell (row, col), cell by cell (the reference)."""
    out: dict[tuple[int, int], float] = {}
    for g in grids:
        r0, c0 = round((g.origin_y_m - Y0) / RES), round((g.origin_x_m - X0) / RES)
        for (r, c), v in np.ndenumerate(g.logodds):
            out[r0 + r, c0 + c] = out.get((r0 + r, c0 + c), 0.0) + float(v)
    return out


def merged_cells(m: LogOddsGrid) -> dict[tuple[int, int], float]:
    r0, c0 = round((m.origin_y_m - Y0) / RES), round((m.origin_x_m - X0) / RES)
    return {(r0 + r, c0 + c): float(v) for (r, c), v in np.ndenumerate(m.logodds)}


bounds = st.tuples(st.floats(-6.0, -0.5), st.floats(0.5, 6.0))


@FAST
@given(st.lists(logodds_grids(), min_size=1, max_size=4), bounds)
def test_merge_is_the_clipped_sum_per_cell_and_zero_where_no_map_reaches(
    grids: list[LogOddsGrid], lim: tuple[float, float]
) -> None:
    cfg = GridConfig(l_min=lim[0], l_max=lim[1])
    m = merge(grids, cfg)
    assert m.resolution_m == RES and m.logodds.dtype == np.float32
    got, want = merged_cells(m), cell_sums(grids)
    assert set(want) <= set(got)  # the merged grid covers every input
    for cell, v in got.items():
        expect = min(max(want.get(cell, 0.0), cfg.l_min), cfg.l_max)
        assert v == np.float32(expect), (cell, v, expect)
    assert float(m.logodds.min()) >= np.float32(cfg.l_min)
    assert float(m.logodds.max()) <= np.float32(cfg.l_max)
    # the smallest box: every border row and column holds an input cell
    rows = {r for r, _ in want}
    cols = {c for _, c in want}
    assert m.logodds.shape == (max(rows) - min(rows) + 1, max(cols) - min(cols) + 1)


@FAST
@given(st.lists(logodds_grids(), min_size=2, max_size=4).flatmap(
    lambda gs: st.tuples(st.just(gs), st.permutations(gs))))
def test_merge_does_not_depend_on_the_order_of_the_maps(
    pair: tuple[list[LogOddsGrid], list[LogOddsGrid]]
) -> None:
    a, b = merge(pair[0]), merge(pair[1])
    assert a.logodds.shape == b.logodds.shape
    assert np.array_equal(a.logodds, b.logodds)
    assert math.isclose(a.origin_x_m, b.origin_x_m, abs_tol=1e-9)
    assert math.isclose(a.origin_y_m, b.origin_y_m, abs_tol=1e-9)


@FAST
@given(logodds_grids(), st.data())
def test_merging_with_an_empty_map_changes_nothing(g: LogOddsGrid, data: st.DataObject) -> None:
    """An all-unknown (zero) map inside ``g``'s extent adds no evidence; a single map in
    the mapper's clamps comes back as it is."""
    h, w = g.logodds.shape
    r0, c0 = data.draw(st.integers(0, h - 1)), data.draw(st.integers(0, w - 1))
    eh, ew = data.draw(st.integers(1, h - r0)), data.draw(st.integers(1, w - c0))
    empty = LogOddsGrid(np.zeros((eh, ew), np.float32), RES, g.origin_x_m + c0 * RES,
                        g.origin_y_m + r0 * RES)
    cfg = GridConfig(l_min=-8.0, l_max=8.0)  # 127/16 < 8: nothing of g is clipped
    for grids in ([g, empty], [empty, g], [g]):
        m = merge(grids, cfg)
        assert np.array_equal(m.logodds, g.logodds)
        assert math.isclose(m.origin_x_m, g.origin_x_m, abs_tol=1e-9)
        assert math.isclose(m.origin_y_m, g.origin_y_m, abs_tol=1e-9)


@FAST
@given(st.lists(st.floats(-10.0, 10.0, width=32), min_size=1, max_size=30))
def test_a_map_message_carries_the_log_odds_to_a_32nd(values: list[float]) -> None:
    g = LogOddsGrid(np.array(values, np.float32).reshape(1, -1), RES, X0, Y0)
    back = from_update(to_update(g, RobotId(Role.PURSUER, 1), 0.0))
    clamp = 127 / MAP_LOGODDS_SCALE
    expect = np.clip(g.logodds, -clamp, clamp)
    assert np.all(np.abs(back.logodds - expect) <= 0.5 / MAP_LOGODDS_SCALE + 1e-6)
    assert (back.origin_x_m, back.origin_y_m, back.resolution_m) == (X0, Y0, RES)


# ---------------------------------------------------------------- evader belief


def _two_rooms() -> OccupancyGrid:
    """6 m x 4 m, two rooms split at x = 3 m by a wall with a 1 m door."""
    d = np.full((80, 120), FREE, np.int8)
    d[0], d[-1], d[:, 0], d[:, -1] = OCCUPIED, OCCUPIED, OCCUPIED, OCCUPIED
    d[:, 59:61] = OCCUPIED
    d[30:50, 59:61] = FREE
    return OccupancyGrid(d, 0.05, 0.0, 0.0)


GRID = _two_rooms()
CELLS = bel.build_belief_grid(GRID, build_planning_grid(GRID, 0.26, 0.12, 0.2, seeds=[(1.0, 2.0)]), 0.4)
LINKS = csr_matrix(CELLS.laplacian != 0, dtype=np.int8)


def assert_probability_over_free_cells(p: np.ndarray) -> None:
    assert p.shape == (CELLS.n_nodes,)
    assert np.all(np.isfinite(p)) and float(p.min()) >= 0.0
    assert abs(float(p.sum()) - 1.0) < TOL
    img = bel.as_image(CELLS, p)
    assert float(img[CELLS.node_of_cell < 0].sum()) == 0.0
    assert abs(float(img.sum()) - 1.0) < TOL


@st.composite
def beliefs(draw: st.DrawFn) -> np.ndarray:
    """A probability vector: a few weighted point masses, or uniform."""
    if draw(st.booleans()):
        return bel.uniform(CELLS).p
    nodes = draw(st.lists(st.integers(0, CELLS.n_nodes - 1), min_size=1, max_size=5))
    weights = draw(st.lists(st.floats(0.01, 1.0), min_size=len(nodes), max_size=len(nodes)))
    p = np.zeros(CELLS.n_nodes)
    np.add.at(p, nodes, weights)
    return p / p.sum()


@FAST
@given(beliefs(), st.floats(0.0, 6.0))
def test_prediction_keeps_a_probability_and_spreads_one_link_per_step(p: np.ndarray, dt: float) -> None:
    out = bel.predict(CELLS, p, dt)
    assert_probability_over_free_cells(out)
    # each sub-step moves mass to linked cells only: the support grows by one link at most
    steps = 0 if dt <= 0.0 else max(1, math.ceil(dt / bel.STEP_S - 1e-9))
    reach = p > 0
    for _ in range(steps):
        reach = reach | (LINKS @ reach.astype(np.int8) > 0)
    assert not np.any(out[~reach] != 0.0)


xs = st.floats(-0.5, 6.5)
ys = st.floats(-0.5, 4.5)


@st.composite
def frames(draw: st.DrawFn) -> bel.Frame:
    """A camera frame anywhere (even off the map): nothing seen, a detection with some
    covariance, or a bearing-only detection."""
    kind = draw(st.sampled_from(["empty", "detection", "bearing"]))
    common = {
        "stamp_s": draw(st.floats(0.0, 8.0)),
        "observer": (draw(xs), draw(ys), draw(st.floats(-math.pi, math.pi))),
        "pan_rad": draw(st.floats(-1.5, 1.5)),
        "fov_rad": draw(st.floats(0.1, 2.0 * math.pi)),
        "range_m": draw(st.floats(0.3, 15.0)),
    }
    if kind == "detection":
        sxx, syy = draw(st.floats(0.0, 1.0)), draw(st.floats(0.0, 1.0))
        sxy = draw(st.floats(-0.9, 0.9)) * math.sqrt(sxx * syy)
        return bel.Frame(**common, position=(draw(xs), draw(ys)), covariance=(sxx, sxy, sxy, syy))
    if kind == "bearing":
        return bel.Frame(**common, bearing_rad=draw(st.floats(-math.pi, math.pi)),
                         sigma_bearing_rad=draw(st.floats(0.005, 0.5)))
    return bel.Frame(**common)


@FAST
@given(beliefs(), st.floats(0.0, 4.0), st.lists(frames(), max_size=6))
def test_folding_frames_keeps_a_probability_over_the_free_cells(
    p: np.ndarray, stamp: float, fs: list[bel.Frame]
) -> None:
    start = bel.Belief(p, stamp)
    out = bel.fold(CELLS, start, fs)
    assert_probability_over_free_cells(out.p)
    assert out.stamp_s == max([stamp, *(f.stamp_s for f in fs)])
    assert not out.p.flags.writeable or out is start


@FAST
@given(beliefs(), st.lists(frames(), max_size=5).flatmap(
    lambda fs: st.tuples(st.just(fs), st.permutations(fs))))
def test_the_folded_belief_does_not_depend_on_the_order_frames_arrive_in(
    p: np.ndarray, pair: tuple[list[bel.Frame], list[bel.Frame]]
) -> None:
    a = bel.fold(CELLS, bel.Belief(p, 0.0), pair[0])
    b = bel.fold(CELLS, bel.Belief(p, 0.0), pair[1])
    assert np.allclose(a.p, b.p, rtol=1e-9, atol=1e-12)
