"""Benchmark the evader detector on seeded random rendered scenes in a built-in map.

Each scene puts a pursuer (camera, random pan) and the evader in free space — about half of
the evaders are placed inside the camera's field of view, the rest anywhere (often hidden by
walls) — plus other pursuers and colour distractors (posters on walls, boxes on the floor, in
yellow, yellowish and orange). The scene is rendered, a laser scan simulated, and the real
detector run. Printed: precision and recall of the reported detections (confidence at least
``--min-confidence``; recall over scenes where at least half of the marker is visible within
the laser range, a match to a less visible marker counts neither way), bearing and
map-position errors (median, p95) of the true positives, and render / detect time per frame.

    python -m sim_agent.bench_camera --scenes 300 --seed 0
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.core.types import Pose2, wrap_angle
from agent.estimation.marker_detection import CameraModel, MarkerDetector, detection_to_map
from agent.maps.grid import OccupancyGrid
from agent.maps.loader import BUILTIN_MAPS, load_map
from agent.maps.regions import largest_interior_component, traversable
from sim_agent.camera_render import (
    Distractor,
    MarkerPanel,
    RenderedRobot,
    render_frame,
    simulate_scan,
)

DISTRACTOR_COLOURS: tuple[tuple[int, int, int], ...] = (
    (40, 200, 230),  # yellowish
    (0, 140, 255),  # orange
    (0, 215, 245),  # the marker's own yellow
    (30, 175, 205),  # dull yellow
)


@dataclass(frozen=True, slots=True)
class Scene:
    """One benchmark scene: the observing pursuer, its camera pan, everyone else."""

    robot: Pose2
    pan_rad: float
    evader: RenderedRobot
    others: tuple[RenderedRobot, ...]
    distractors: tuple[Distractor, ...]


@dataclass(frozen=True, slots=True)
class Outcome:
    """Scored result of one scene."""

    visible: bool
    true_positive: bool
    false_positives: int
    bearing_error_rad: float | None
    position_error_m: float | None
    render_s: float
    detect_s: float


def _free_cells(grid: OccupancyGrid, radius_m: float) -> NDArray[np.intp]:
    mask = largest_interior_component(traversable(grid, radius_m))
    return np.argwhere(mask)


def _sample_point(
    grid: OccupancyGrid, cells: NDArray[np.intp], rng: np.random.Generator
) -> tuple[float, float]:
    r, c = cells[rng.integers(len(cells))]
    x, y = grid.cell_center(int(r), int(c))
    return float(x), float(y)


def _is_free(grid: OccupancyGrid, free: NDArray[np.bool_], x: float, y: float) -> bool:
    row, col = grid.to_cell(x, y)
    r, c = int(row), int(col)
    return 0 <= r < free.shape[0] and 0 <= c < free.shape[1] and bool(free[r, c])


def _wall_poster(
    grid: OccupancyGrid, rng: np.random.Generator, colour: tuple[int, int, int]
) -> Distractor:
    """A poster just in front of a random wall cell that borders free space."""
    occ = grid.occupied()
    free = grid.free()
    edge = occ & (np.roll(free, 1, 0) | np.roll(free, -1, 0) | np.roll(free, 1, 1) | np.roll(free, -1, 1))
    cells = np.argwhere(edge)
    r, c = cells[rng.integers(len(cells))]
    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        rr, cc = int(r) + dr, int(c) + dc
        if 0 <= rr < free.shape[0] and 0 <= cc < free.shape[1] and free[rr, cc]:
            break
    x, y = grid.cell_center(int(r), int(c))
    x = float(x) + dc * grid.resolution_m
    y = float(y) + dr * grid.resolution_m
    return Distractor(
        x, y, float(rng.uniform(0.15, 0.6)), float(rng.uniform(0.15, 0.6)),
        float(rng.uniform(0.2, 1.5)), colour,
    )


def sample_scene(
    grid: OccupancyGrid,
    cells: NDArray[np.intp],
    free: NDArray[np.bool_],
    rng: np.random.Generator,
    hfov_rad: float,
    n_distractors: int,
    n_others: int,
) -> Scene:
    """A random scene; about half of the evaders are placed inside the field of view."""
    rx, ry = _sample_point(grid, cells, rng)
    robot = Pose2(rx, ry, float(rng.uniform(-math.pi, math.pi)))
    pan = float(rng.uniform(-1.0, 1.0))
    view = robot.theta_rad + pan
    ex, ey = _sample_point(grid, cells, rng)
    if rng.random() < 0.5:
        for _ in range(50):
            d = float(rng.uniform(1.0, 8.0))
            a = view + float(rng.uniform(-0.45, 0.45)) * hfov_rad
            x, y = rx + d * math.cos(a), ry + d * math.sin(a)
            if _is_free(grid, free, x, y):
                ex, ey = x, y
                break
    evader = RenderedRobot(Pose2(ex, ey, float(rng.uniform(-math.pi, math.pi))), marker=MarkerPanel())
    others = tuple(
        RenderedRobot(Pose2(*_sample_point(grid, cells, rng), 0.0)) for _ in range(n_others)
    )
    distractors: list[Distractor] = []
    for i in range(n_distractors):
        colour = DISTRACTOR_COLOURS[int(rng.integers(len(DISTRACTOR_COLOURS)))]
        if i % 2 == 0:
            distractors.append(_wall_poster(grid, rng, colour))
        else:
            x, y = _sample_point(grid, cells, rng)
            distractors.append(
                Distractor(x, y, float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.2, 0.6)),
                           0.0, colour)
            )
    return Scene(robot, pan, evader, others, tuple(distractors))


def run_scene(
    grid: OccupancyGrid,
    scene: Scene,
    detector: MarkerDetector,
    rng: np.random.Generator,
    min_confidence: float,
    match_rad: float,
    max_range_m: float,
) -> Outcome:
    """Render, detect and score one scene."""
    cam: CameraModel = detector.camera
    robots = (scene.evader, *scene.others)
    camera_pose = scene.robot.compose(Pose2(0.0, 0.0, scene.pan_rad))
    t0 = time.perf_counter()
    frame = render_frame(grid, camera_pose, cam.hfov_rad(0.0), cam.width_px, cam.height_px,
                         robots, scene.distractors, rng, camera_height_m=cam.height_m)
    t1 = time.perf_counter()
    scan = simulate_scan(grid, scene.robot, robots, scene.distractors, n_beams=361,
                         max_range_m=max_range_m, rng=rng)
    t2 = time.perf_counter()
    dset = detector.detect(frame.image, scene.pan_rad, scan=scan, max_range_m=max_range_m)
    t3 = time.perf_counter()

    local = scene.robot.inverse().compose(scene.evader.pose)
    true_bearing = math.atan2(local.y_m, local.x_m)
    true_range = math.hypot(local.x_m, local.y_m)
    f = cam.focal_px(0.0)
    m = scene.evader.marker or MarkerPanel()
    full_px = (f * m.width_m / true_range) * (f * m.height_m / true_range)
    pixels = frame.marker_pixels[0]
    visible = true_range <= max_range_m and pixels >= 0.5 * full_px
    seen_at_all = pixels > 0  # a match then is no false positive, even if it is not counted

    reported = [d for d in dset.detections if d.confidence >= min_confidence]
    tp = None
    fp = 0
    for d in reported:
        err = abs(wrap_angle(d.bearing_rad - true_bearing))
        if tp is None and seen_at_all and err <= match_rad:
            tp = d
        else:
            fp += 1
    if not visible:
        tp = None  # matched a barely visible marker: scored neither way
    pos_err = None
    if tp is not None and tp.range_m is not None:
        xy, _ = detection_to_map(scene.robot, tp.bearing_rad, tp.range_m,
                                 tp.sigma_bearing_rad, tp.sigma_range_m)
        pos_err = float(math.hypot(xy[0] - scene.evader.pose.x_m, xy[1] - scene.evader.pose.y_m))
    return Outcome(
        visible=visible,
        true_positive=tp is not None,
        false_positives=fp,
        bearing_error_rad=abs(wrap_angle(tp.bearing_rad - true_bearing)) if tp else None,
        position_error_m=pos_err,
        render_s=t1 - t0,
        detect_s=t3 - t2,
    )


def _stats(values: list[float]) -> str:
    if not values:
        return "n/a"
    a = np.asarray(values)
    return f"median {np.median(a):.3f}  p95 {np.percentile(a, 95):.3f}  (n={a.size})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_agent.bench_camera",
        description=__doc__.split("\n\n")[0] if __doc__ else None,
    )
    parser.add_argument("--scenes", type=int, default=300, help="number of random scenes")
    parser.add_argument("--seed", type=int, default=0, help="random seed (scenes and noise)")
    parser.add_argument("--map", default="corridor", choices=BUILTIN_MAPS, help="built-in map")
    parser.add_argument("--width", type=int, default=320, help="image width (px)")
    parser.add_argument("--height", type=int, default=240, help="image height (px)")
    parser.add_argument("--hfov-deg", type=float, default=48.8, help="horizontal field of view")
    parser.add_argument("--distractors", type=int, default=6, help="distractors per scene")
    parser.add_argument("--others", type=int, default=2, help="other pursuers per scene")
    parser.add_argument("--min-confidence", type=float, default=0.5,
                        help="confidence at which a detection counts as reported")
    parser.add_argument("--match-deg", type=float, default=3.0,
                        help="bearing tolerance for a detection to match the evader")
    parser.add_argument("--max-range", type=float, default=8.0, help="laser range (m)")
    args = parser.parse_args(argv)

    grid = load_map(args.map)
    rng = np.random.default_rng(args.seed)
    camera = CameraModel(args.width, args.height, math.radians(args.hfov_deg))
    detector = MarkerDetector(camera)
    cells = _free_cells(grid, 0.3)
    free = np.zeros(grid.shape, dtype=bool)
    free[cells[:, 0], cells[:, 1]] = True
    outcomes = [
        run_scene(
            grid,
            sample_scene(grid, cells, free, rng, camera.hfov_rad(0.0), args.distractors,
                         args.others),
            detector,
            rng,
            args.min_confidence,
            math.radians(args.match_deg),
            args.max_range,
        )
        for _ in range(args.scenes)
    ]
    tp = sum(o.true_positive for o in outcomes)
    fp = sum(o.false_positives for o in outcomes)
    visible = sum(o.visible for o in outcomes)
    precision = tp / (tp + fp) if tp + fp else float("nan")
    recall = tp / visible if visible else float("nan")
    print(f"map {args.map}, {args.scenes} scenes, seed {args.seed}, {args.width}x{args.height}, "
          f"hfov {args.hfov_deg:.1f} deg, {args.distractors} distractors, {args.others} others")
    print(f"evader visible (>=50% of the marker, <= {args.max_range:.0f} m): {visible} scenes")
    print(f"precision {precision:.3f}  recall {recall:.3f}  (TP {tp}, FP {fp}, "
          f"FN {visible - tp}) at confidence >= {args.min_confidence}")
    print("bearing error (deg): "
          + _stats([math.degrees(o.bearing_error_rad) for o in outcomes
                    if o.bearing_error_rad is not None]))
    print("position error (m):  "
          + _stats([o.position_error_m for o in outcomes if o.position_error_m is not None]))
    print("render time (ms):    " + _stats([o.render_s * 1e3 for o in outcomes]))
    print("detect time (ms):    " + _stats([o.detect_s * 1e3 for o in outcomes]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
