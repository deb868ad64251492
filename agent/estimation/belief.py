"""Evader belief: a probability grid of where the evader may be (Vidal et al. 2002).

The paper's eq. (4)-(5) restricted to the evader part (the map is known here):

* **Cells.** 0.4 m cells, each a 2 x 2 block of the 0.2 m planning grid. A cell is free when
  it holds a reachable planning cell; two neighbouring free cells are linked only when a
  planning-graph edge joins them, so probability never crosses a wall (two planning cells on
  either side of a wall are more than two robot radii apart, never neighbours).
* **Prediction** (eq. 4, "evader state prediction"; the motion model is ours): a random walk
  over the links, ``b <- b + p L b`` with the weighted graph Laplacian ``L`` (lateral
  neighbours weight 1, diagonal 1/2, over the 6 of a full neighbourhood). ``L`` is symmetric
  with zero column sums, so the walk conserves mass exactly, keeps it on free cells and has
  the uniform belief as its stationary state. The step probability ``p`` matches a diffusion
  coefficient ``D = v_e^2 tau / 2`` (a walker at the evader's speed that keeps its heading for
  ``tau`` = 2.5 s); longer gaps are split into sub-steps, at most :data:`MAX_PREDICT_STEPS`
  of them: beyond, the belief is the walk's stationary state (:func:`stationary`), so a
  prediction costs a bounded time whatever the gap.
* **Update** (eq. 5, "evader state update", the sensor model of Vidal et al.): a camera frame
  without the evader multiplies every free cell inside the camera footprint by the miss
  probability ``q`` (footprint = field of view around the pan, up to the range, cut by walls
  with a ray cast on a 0.1 m occlusion grid, see :func:`footprint`); a detection multiplies
  the belief by a Gaussian around the reported position (covariance + cell size) plus a small
  floor for false alarms.
The evader's kinematic state (its last detection and velocity, the v^e of eq. 3) is the one
evader estimate of :mod:`agent.estimation.evader`, tracked from the same frames in the same
order (:func:`in_order`).

Everything is vectorised numpy/scipy on a few thousand cells: a prediction is one sparse
mat-vec (~20 us), a footprint a few thousand array look-ups (~50 us).
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import distance_transform_edt
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from agent.maps.grid import UNKNOWN, OccupancyGrid
from agent.maps.planning import PlanningGrid
from agent.types import Point

CELL_M = 0.4
PERSISTENCE_S = 2.5
MISS_PROBABILITY = 0.1
FALSE_ALARM_FLOOR = 1e-5
DETECTION_SIGMA_M = 0.25
STEP_S = 0.2
RAY_STEP_RAD = 0.06
RAY_SAMPLE = 1.5  # occlusion cells between samples: walls are at least 2 cells thick across
OCCLUSION_M = 0.1
MAX_RANGE_M = 12.0
MAX_PREDICT_STEPS = 3000  # 600 s of STEP_S steps (twice game.max_time_s): unseen that long, it is anywhere
_W_FULL = 6.0  # 4 lateral (1) + 4 diagonal (1/2) neighbour weights


@dataclass(frozen=True, slots=True)
class BeliefGrid:
    """The static structure of the belief over one map (built once per game)."""

    resolution_m: float
    origin_x_m: float
    origin_y_m: float
    node_of_cell: NDArray[np.int64]
    cell_of_node: NDArray[np.int64]
    node_x_m: NDArray[np.float64]
    node_y_m: NDArray[np.float64]
    nearest_cell: NDArray[np.int64]
    laplacian: csr_matrix
    graph: csr_matrix
    occlusion: NDArray[np.bool_]
    occlusion_node: NDArray[np.int32]
    occlusion_res_m: float
    occlusion_pad: int
    diffusion_m2ps: float
    fingerprint: int
    unknown: NDArray[np.bool_] | None = None  # per cell: never seen (all its planning cells unknown)

    @property
    def shape(self) -> tuple[int, int]:
        return self.node_of_cell.shape

    @property
    def n_nodes(self) -> int:
        return len(self.cell_of_node)

    def node_at(self, x_m: float, y_m: float) -> int:
        """The free cell nearest to a point (points off the grid clamp to its border)."""
        h, w = self.shape
        r = min(max(int((y_m - self.origin_y_m) / self.resolution_m), 0), h - 1)
        c = min(max(int((x_m - self.origin_x_m) / self.resolution_m), 0), w - 1)
        return int(self.node_of_cell[self.nearest_cell[0, r, c], self.nearest_cell[1, r, c]])

    def xy(self, node: int) -> Point:
        return float(self.node_x_m[node]), float(self.node_y_m[node])

    def distances_from(self, points: list[Point]) -> NDArray[np.float64]:
        """Path length (m) over the linked cells from each point (rows) to every cell."""
        nodes = [self.node_at(x, y) for x, y in points]
        return np.atleast_2d(np.asarray(dijkstra(self.graph, directed=True, indices=nodes)))

    def nearest_from(self, points: list[Point]) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        """Path length (m) from the nearest of ``points`` to every cell and which point that is
        (index into ``points``, the lowest of points sharing a cell; -1 where none reaches):
        one multi-source search, where :meth:`distances_from` runs one per point."""
        nodes = [self.node_at(x, y) for x, y in points]
        if not nodes:
            return np.full(self.n_nodes, np.inf), np.full(self.n_nodes, -1, np.intp)
        d, _, src = dijkstra(
            self.graph, directed=True, indices=nodes, min_only=True, return_predecessors=True
        )
        first = np.full(self.n_nodes, -1, np.intp)
        first[np.asarray(nodes[::-1])] = np.arange(len(nodes) - 1, -1, -1)  # lowest index wins
        which = np.where(src >= 0, first[np.maximum(src, 0)], -1)
        return np.asarray(d, dtype=np.float64), which.astype(np.intp)

    def neighbours(self, node: int) -> NDArray[np.int32]:
        """The cells linked to ``node``."""
        lap = self.laplacian
        row = lap.indices[lap.indptr[node] : lap.indptr[node + 1]]
        return row[row != node]


def build_belief_grid(
    grid: OccupancyGrid,
    planner: PlanningGrid,
    evader_speed_mps: float,
    cell_m: float = CELL_M,
    unknown_opaque: bool = False,
) -> BeliefGrid:
    """Belief cells over ``planner``'s reachable region, links from its graph edges.

    ``unknown_opaque``: unknown map cells block the camera's view like walls (a map being
    built: only space the laser has seen can be seen empty, so an unseen wall never lets a
    miss clear the room behind it)."""
    f = max(1, round(cell_m / planner.resolution_m))
    res = f * planner.resolution_m
    h, w = planner.shape
    H, W = -(-h // f), -(-w // f)
    pr, pc = np.unravel_index(planner.cell_of_node, planner.shape)
    block = (pr // f) * W + (pc // f)
    # the occupied blocks in order and each node's block rank: a scatter and a cumulative
    # sum (the blocks are bounded by the grid), where np.unique would sort
    used = np.zeros(H * W, dtype=bool)
    used[block] = True
    cells = np.flatnonzero(used)
    rank = np.cumsum(used) - 1
    block_node = rank[block]
    n = len(cells)
    node_of_cell = np.full((H, W), -1, dtype=np.int64)
    node_of_cell.ravel()[cells] = np.arange(n)
    counts = np.bincount(block_node, minlength=n)
    xs = np.bincount(block_node, weights=planner.node_x_m, minlength=n) / counts
    ys = np.bincount(block_node, weights=planner.node_y_m, minlength=n) / counts
    g = planner.graph.tocoo()
    a, b = block_node[g.row], block_node[g.col]
    cross = a != b
    # unique (a, b) pairs in lexicographic order: the structure of a sparse matrix of the
    # pairs (duplicates summed in linear time), not a sort of every planning edge
    pairs = csr_matrix((np.ones(int(cross.sum()), np.int32), (a[cross], b[cross])), shape=(n, n))
    pairs.sum_duplicates()
    ia = np.repeat(np.arange(n), np.diff(pairs.indptr))
    ib = pairs.indices.astype(np.int64)
    ra, ca = np.divmod(cells[ia], W)
    rb, cb = np.divmod(cells[ib], W)
    wt = np.where((ra != rb) & (ca != cb), 0.5, 1.0) / _W_FULL
    deg = np.bincount(ia, weights=wt, minlength=n)
    diag = np.arange(n)
    lap = csr_matrix(
        (np.concatenate([wt, -deg]), (np.concatenate([ia, diag]), np.concatenate([ib, diag]))), shape=(n, n)
    )
    length = np.hypot(xs[ia] - xs[ib], ys[ia] - ys[ib])
    graph = csr_matrix((length, (ia, ib)), shape=(n, n))
    _, idx = distance_transform_edt(node_of_cell < 0, return_indices=True)
    occ, occ_res, pad = _occlusion_grid(grid, unknown_opaque)
    # the belief cell of every occlusion cell inside a reachable planning cell; n (a spare
    # slot, never a cell) elsewhere
    occ_node = np.full(occ.shape, n, dtype=np.int32)
    g2 = max(1, round(planner.resolution_m / occ_res))
    for dr in range(g2):
        for dc in range(g2):
            rr, cc = pr * g2 + dr + pad, pc * g2 + dc + pad
            ok = (rr < occ.shape[0]) & (cc < occ.shape[1])
            occ_node[rr[ok], cc[ok]] = block_node[ok]
    return BeliefGrid(
        res, planner.origin_x_m, planner.origin_y_m, node_of_cell, cells, xs, ys,
        np.asarray(idx, dtype=np.int64), lap, graph, occ, occ_node, occ_res, pad,
        0.5 * evader_speed_mps**2 * PERSISTENCE_S,
        zlib.crc32(np.concatenate(([H, W], cells)).astype("<u4").tobytes(), zlib.crc32(f"{res:.4f}".encode()))
        or 1,
        _unknown_cells(planner, block_node, n),
    )


def _unknown_cells(planner: PlanningGrid, block_node: NDArray[np.int64], n: int) -> NDArray[np.bool_] | None:
    """Per belief cell: whether every planning cell in it is unknown (None on a known map)."""
    if planner.unknown is None:
        return None
    known = ~planner.unknown.ravel()[planner.cell_of_node]
    return np.bincount(block_node, weights=known.astype(np.float64), minlength=n) == 0.0


def _occlusion_grid(
    grid: OccupancyGrid, unknown_opaque: bool = False
) -> tuple[NDArray[np.bool_], float, int]:
    """Walls at about 0.1 m (a cell is a wall when any map cell in it is), widened by one
    cell crosswise so a ray sampled finer than a cell cannot slip between diagonal wall cells,
    padded with wall beyond the map so rays never index outside; same origin as the map.
    With ``unknown_opaque`` unknown cells are walls too."""
    f = max(1, round(OCCLUSION_M / grid.resolution_m))
    occ = grid.occupied() | (grid.data == UNKNOWN) if unknown_opaque else grid.occupied()
    h, w = -(-occ.shape[0] // f), -(-occ.shape[1] // f)
    padded = np.zeros((h * f, w * f), dtype=bool)
    padded[: occ.shape[0], : occ.shape[1]] = occ
    coarse = np.zeros((h, w), dtype=bool)
    for dr in range(f):  # any wall in the block: f*f strided views, not a 4-d reduction
        for dc in range(f):
            coarse |= padded[dr::f, dc::f]
    coarse = coarse.astype(np.uint8)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    coarse = cv2.dilate(coarse, cross).astype(bool)
    res = f * grid.resolution_m
    pad = math.ceil(MAX_RANGE_M / res) + 2
    return np.pad(coarse, pad, constant_values=True), res, pad


# ---------------------------------------------------------------- the belief itself


@dataclass(frozen=True, slots=True)
class Belief:
    """The team's evader belief at ``stamp_s`` (s): ``p`` is a read-only probability vector
    over the free cells of a :class:`BeliefGrid`."""

    p: NDArray[np.float64]
    stamp_s: float


def uniform(bg: BeliefGrid, stamp_s: float = 0.0) -> Belief:
    """Nothing known: every free cell equally likely."""
    return Belief(_frozen(np.full(bg.n_nodes, 1.0 / bg.n_nodes)), stamp_s)


def transfer(old: BeliefGrid, new: BeliefGrid, p: NDArray[np.float64]) -> NDArray[np.float64]:
    """The belief ``p`` over ``old``'s cells carried to ``new``'s, for a map that grew (ours).

    Both grids must lie on one lattice (origins on multiples of the cell size, as
    :mod:`agent.core.mapping` builds them). A cell in both keeps its mass; a cell that left
    the belief (now a wall, or cut off from the team) and had been seen hands its mass to the
    nearest cell kept: the evader cannot be there, but it may be just behind (a door seen
    closed, or the evader itself mapped in a doorway, seals a room: its mass waits at the door,
    and a pursuer that goes to look re-opens it); a never-seen cell that left loses its mass
    (unexplored space cut off as walls are seen is mostly the outside of the building); a
    cell that joined (unexplored space the map now reaches) gets the mean mass of the cells
    kept, as the uniform prior over unexplored space would; then it is renormalised."""
    res = old.resolution_m
    dc = round((old.origin_x_m - new.origin_x_m) / res)
    dr = round((old.origin_y_m - new.origin_y_m) / res)
    r, c = np.divmod(old.cell_of_node, old.shape[1])
    r, c = r + dr, c + dc
    h, w = new.shape
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    target = np.full(old.n_nodes, -1, dtype=np.int64)
    target[inside] = new.node_of_cell[r[inside], c[inside]]
    kept = target >= 0
    out = np.zeros(new.n_nodes, dtype=np.float64)
    out[target[kept]] = p[kept]
    joined = np.ones(new.n_nodes, dtype=bool)
    joined[target[kept]] = False
    if joined.any():
        out[joined] = float(p[kept].mean()) if kept.any() else 1.0 / new.n_nodes
    # cells that left: a never-seen one (outside the building, sealed as its outline was seen)
    # loses its mass; one the team had seen hands it to the nearest cell kept (the door that closed)
    left = ~kept if old.unknown is None else ~kept & ~old.unknown
    if left.any():
        gone = np.flatnonzero(left)
        xs, ys = _block_centres(old, old.cell_of_node[gone])
        near = [new.node_at(x, y) for x, y in zip(xs.tolist(), ys.tolist(), strict=True)]
        np.add.at(out, np.asarray(near, dtype=np.int64), p[gone])
    return _frozen(_normalised(new, out))


def _block_centres(
    bg: BeliefGrid, cells: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centres (m) of grid cells given as flat indices."""
    r, c = np.divmod(cells, bg.shape[1])
    return bg.origin_x_m + (c + 0.5) * bg.resolution_m, bg.origin_y_m + (r + 0.5) * bg.resolution_m


def _frozen(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a.flags.writeable = False
    return a


def predict(bg: BeliefGrid, p: NDArray[np.float64], dt_s: float) -> NDArray[np.float64]:
    """The belief ``dt_s`` seconds later under the random-walk motion model (a new array).

    At most :data:`MAX_PREDICT_STEPS` sub-steps (~50 ms on the corridor's 1,800 cells): a
    longer gap (or an infinite one) gives the walk's limit, :func:`stationary`. The cut-off
    bounds the cost; it is not the mixing time (on the corridor, 600 s after a sighting the
    walk is still 20:1 off uniform): honest agents fold a frame every camera period, so only
    a stalled loop or a forged stamp asks for such gaps."""
    if not dt_s > 0.0:  # NaN too
        return p
    if dt_s > MAX_PREDICT_STEPS * STEP_S:
        return stationary(bg, p)
    n = max(1, math.ceil(dt_s / STEP_S - 1e-9))
    step = min(1.0, 3.0 * bg.diffusion_m2ps * (dt_s / n) / bg.resolution_m**2)
    out = p
    for _ in range(n):
        out = out + step * (bg.laplacian @ out)
    return out


def stationary(bg: BeliefGrid, p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Where the random walk converges from ``p``: uniform over each connected region of
    linked cells, with the mass ``p`` holds there (the walk never moves mass between regions,
    and its stationary state within one is uniform)."""
    n, label = connected_components(bg.laplacian, directed=False)
    mass = np.bincount(label, weights=p, minlength=n)
    size = np.bincount(label, minlength=n)
    return np.asarray(mass[label] / size[label], dtype=np.float64)


def footprint(
    bg: BeliefGrid, x_m: float, y_m: float, heading_rad: float, fov_rad: float, range_m: float
) -> NDArray[np.int64]:
    """Free cells a camera at (x, y) looking along ``heading_rad`` sees within ``fov_rad`` and
    ``range_m`` (at most :data:`MAX_RANGE_M`): rays every :data:`RAY_STEP_RAD`, sampled every
    :data:`RAY_SAMPLE` occlusion cells up to the first wall; a cell is seen when a visible
    sample falls where a robot's centre can be in it (one of its reachable planning cells), so
    a wall inside a cell never lets the far side count as seen."""
    fov = min(fov_rad, 2.0 * math.pi)
    range_m = min(range_m, MAX_RANGE_M)
    n_rays = max(2, math.ceil(fov / RAY_STEP_RAD) + 1)
    ang = np.linspace(heading_rad - 0.5 * fov, heading_rad + 0.5 * fov, n_rays)
    res = bg.occlusion_res_m
    k = np.arange(1, int(range_m / (RAY_SAMPLE * res)) + 1, dtype=np.float64) * RAY_SAMPLE
    hh, ww = bg.occlusion.shape
    pad = bg.occlusion_pad
    ox = min(max((x_m - bg.origin_x_m) / res, 0.0), ww - 2 * pad - 1) + pad
    oy = min(max((y_m - bg.origin_y_m) / res, 0.0), hh - 2 * pad - 1) + pad
    rows = (oy + np.outer(np.sin(ang), k)).astype(np.intp)
    flat = rows * ww + (ox + np.outer(np.cos(ang), k)).astype(np.intp)
    blocked = bg.occlusion.ravel()[flat]
    blocked[:, -1] = True
    visible = np.arange(len(k)) < blocked.argmax(axis=1)[:, None]
    nodes = bg.occlusion_node.ravel()[flat[visible]]
    seen = np.zeros(bg.n_nodes + 1, dtype=bool)
    seen[nodes] = True
    return np.flatnonzero(seen[:-1])


def frame_footprint(bg: BeliefGrid, f: Frame) -> NDArray[np.int64]:
    """The cells a frame's camera saw (its observer pose, pan, field of view and range)."""
    x, y, th = f.observer
    return footprint(bg, x, y, th + f.pan_rad, f.fov_rad, f.range_m)


def observe_empty(
    bg: BeliefGrid, p: NDArray[np.float64], seen: NDArray[np.int64], miss: float = MISS_PROBABILITY
) -> NDArray[np.float64]:
    """Bayes update for a frame that did not show the evader: seen cells times ``miss``."""
    if len(seen) == 0:
        return p
    out = p.copy()
    out[seen] *= miss
    return _normalised(bg, out)


def observe_detection(
    bg: BeliefGrid,
    p: NDArray[np.float64],
    position: Point,
    covariance: tuple[float, float, float, float] | None,
) -> NDArray[np.float64]:
    """Bayes update for a detection at ``position`` (m) with covariance (m^2, row-major)."""
    s0 = DETECTION_SIGMA_M**2
    cxx, cxy, _, cyy = covariance if covariance is not None else (0.0, 0.0, 0.0, 0.0)
    cxx, cyy = cxx + s0, cyy + s0
    det = cxx * cyy - cxy * cxy
    dx, dy = bg.node_x_m - position[0], bg.node_y_m - position[1]
    m2 = (cyy * dx * dx - 2.0 * cxy * dx * dy + cxx * dy * dy) / det
    out = p * (np.exp(-0.5 * m2) + FALSE_ALARM_FLOOR)
    if out.sum() <= 0.0:  # the prior ruled the detection out: trust the detection
        out = np.exp(-0.5 * m2)
    return _normalised(bg, out)


def observe_bearing(
    bg: BeliefGrid,
    p: NDArray[np.float64],
    seen: NDArray[np.int64],
    observer: Point,
    bearing_rad: float,
    sigma_bearing_rad: float,
) -> NDArray[np.float64]:
    """Bayes update for a bearing-only detection (the camera saw the marker, the laser gave no
    range; ours): the seen cells (``seen``, the frame's footprint) are weighted by a Gaussian
    in bearing around ``bearing_rad`` (team frame), its sigma widened by the angle a cell
    subtends, and every cell keeps the false-alarm floor. Never a miss: cells off the bearing
    lose mass only relative to those on it."""
    like = np.full(bg.n_nodes, FALSE_ALARM_FLOOR)
    if len(seen):
        dx = bg.node_x_m[seen] - observer[0]
        dy = bg.node_y_m[seen] - observer[1]
        dist = np.maximum(np.hypot(dx, dy), 1e-6)
        err = (np.arctan2(dy, dx) - bearing_rad + math.pi) % (2.0 * math.pi) - math.pi
        s2 = sigma_bearing_rad**2 + (0.5 * bg.resolution_m / dist) ** 2
        like[seen] += np.exp(-0.5 * err * err / s2)
    return _normalised(bg, p * like)


def _normalised(bg: BeliefGrid, p: NDArray[np.float64]) -> NDArray[np.float64]:
    total = float(p.sum())
    if not total > 0.0 or not math.isfinite(total):
        return np.full(bg.n_nodes, 1.0 / bg.n_nodes)
    return p * (1.0 / total)


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera frame's evidence as the belief needs it (from an EvaderReport): a detection
    at ``position``, a bearing-only detection along ``bearing_rad`` (team frame), or nothing
    seen; ``seen`` is its footprint when already cast (cell indices), else :func:`fold`
    casts it."""

    stamp_s: float
    observer: tuple[float, float, float]
    pan_rad: float
    fov_rad: float
    range_m: float
    position: Point | None = None
    covariance: tuple[float, float, float, float] | None = None
    seen: NDArray[np.int64] | None = None
    bearing_rad: float | None = None
    sigma_bearing_rad: float = 0.0


def fold(bg: BeliefGrid, belief: Belief, frames: list[Frame]) -> Belief:
    """Fold camera frames into the belief in time order: predict up to each frame's stamp,
    then apply every frame of that stamp. Frames older than the belief are applied without
    prediction (late messages). The result depends only on the set of frames, so pursuers
    that hear the same reports hold the same belief."""
    if not frames:
        return belief
    p, stamp = belief.p, belief.stamp_s
    for f in in_order(frames):
        if f.stamp_s > stamp:
            p, stamp = predict(bg, p, f.stamp_s - stamp), f.stamp_s
        if f.position is not None:
            p = observe_detection(bg, p, f.position, f.covariance)
        else:
            seen = f.seen if f.seen is not None else frame_footprint(bg, f)
            if f.bearing_rad is not None:
                p = observe_bearing(bg, p, seen, f.observer[:2], f.bearing_rad, f.sigma_bearing_rad)
            else:
                p = observe_empty(bg, p, seen)
    return Belief(_frozen(np.array(p)), stamp)


def in_order(frames: list[Frame]) -> list[Frame]:
    """Frames in the order they are folded: by stamp, then observer and pan (so the result
    depends only on the set of frames)."""
    return sorted(frames, key=lambda f: (f.stamp_s, f.observer, f.pan_rad))


# ---------------------------------------------------------------- reading the belief


def most_likely(bg: BeliefGrid, p: NDArray[np.float64]) -> Point:
    """Eq. (7): the arg-max cell, refined to the probability-weighted mean of it and its
    linked neighbours (sub-cell position; ours)."""
    i = int(np.argmax(p))
    nodes = np.concatenate([[i], bg.neighbours(i)])
    wts = p[nodes]
    total = float(wts.sum())
    if total <= 0.0:
        return bg.xy(i)
    return float(wts @ bg.node_x_m[nodes]) / total, float(wts @ bg.node_y_m[nodes]) / total


def as_image(bg: BeliefGrid, p: NDArray[np.float64]) -> NDArray[np.float64]:
    """The belief as a 2-D array over the cells (row 0 at the map's lowest y), 0 off the free cells."""
    img = np.zeros(bg.shape, dtype=np.float64)
    img.ravel()[bg.cell_of_node] = p
    return img


def smoothed(bg: BeliefGrid, p: NDArray[np.float64], radius_m: float) -> NDArray[np.float64]:
    """Probability mass around each cell, weighted by a Gaussian of standard deviation
    ``radius_m / 2`` cut at ``radius_m`` (so a bump keeps its peak where its mass is): what a
    pursuer at that cell would look at, the score of the sum in eq. (8) (ours)."""
    half = max(1, round(radius_m / bg.resolution_m))
    size = (2 * half + 1, 2 * half + 1)
    img = cv2.GaussianBlur(as_image(bg, p), size, 0.5 * half, borderType=cv2.BORDER_CONSTANT)
    return np.asarray(img.ravel()[bg.cell_of_node], dtype=np.float64)


def modes(bg: BeliefGrid, score: NDArray[np.float64], k: int, min_sep_m: float) -> list[int]:
    """Up to ``k`` cells of highest ``score``, at least ``min_sep_m`` apart (non-maximum
    suppression), best first."""
    s = np.array(score, dtype=np.float64)
    out: list[int] = []
    sep2 = min_sep_m * min_sep_m
    for _ in range(k):
        i = int(np.argmax(s))
        if not s[i] > 0.0:
            break
        out.append(i)
        s[(bg.node_x_m - bg.node_x_m[i]) ** 2 + (bg.node_y_m - bg.node_y_m[i]) ** 2 < sep2] = -np.inf
    return out
