"""Benchmark the evader detector on rendered camera frames: random scenes or seeded sim games.

Two sources of frames, scored the same way:

* ``--scenes N`` (default): seeded random scenes in a built-in map. Each puts a pursuer
  (camera, random pan) and the evader in free space — about half of the evaders inside the
  camera's field of view, the rest anywhere (often hidden by walls) — plus other pursuers and
  colour distractors (posters on walls, boxes on the floor, in yellow, yellowish and orange).
  The scene is rendered, a laser scan simulated, and the real detector run.
* ``--games N``: N seeded lock-step games (seeds ``--seed`` … ``--seed``+N−1) played with the
  camera detector, as ``pe-agent --sim --lockstep --detector camera --localization truth
  --seed S`` plays them (the policies aim the cameras, the world's posters are the
  distractors, ranges come from each robot's latest scan). Every frame a pursuer's camera
  takes is scored as it is taken, against a noise-free re-render of the same view (the truth
  render); the games play unchanged.

Scoring per frame: the evader is a positive when it is within the laser range and at least half
of its marker is visible (in the field of view, not hidden by walls or robots). Printed:
precision and recall of the reported detections (confidence at least ``--min-confidence``; a
match is a detection within ``--match-deg`` of the evader's true bearing; a match to a less
visible marker counts neither way; false positives at a distractor's bearing are counted
apart), bearing and map-position errors (median, p95) of the true positives, and the detector's
wall-clock and CPU time per frame (median, p99; CPU time is the one a busy machine inflates
least), then the render time. With ``--games`` a line per game goes to stderr.

    python -m sim_agent.benchmarks.camera --scenes 300 --seed 0
    python -m sim_agent.benchmarks.camera --games 10 --seed 0
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from agent.config import load_config
from agent.core.perceive import Perception
from agent.estimation.perception.detector import MarkerDetector, detection_to_map
from agent.maps.grid import OccupancyGrid
from agent.maps.loader import BUILTIN_MAPS, load_map
from agent.maps.regions import largest_interior_component, traversable
from agent.types import (
    CameraFrame,
    CameraModel,
    Detection,
    DetectionSet,
    LaserScan,
    Pose2,
    RobotId,
    wrap_angle,
)
from sim_agent.run.lockstep import LockstepGame, Progress
from sim_agent.world.camera_render import (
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
    """Scored result of one frame."""

    visible: bool
    true_positive: bool
    false_positives: int
    false_on_distractors: int
    bearing_error_rad: float | None
    position_error_m: float | None
    render_s: float
    detect_s: float
    detect_cpu_s: float


@dataclass(frozen=True, slots=True)
class Scoring:
    """How detections are matched to the evader and what counts as reported."""

    min_confidence: float
    match_rad: float
    max_range_m: float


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
    cx, cy = grid.cell_center(int(r), int(c))
    x = float(cx) + dc * grid.resolution_m
    y = float(cy) + dr * grid.resolution_m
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


def score(
    cam: CameraModel,
    robot: Pose2,
    evader: RenderedRobot,
    marker_pixels: int,
    dset: DetectionSet,
    scoring: Scoring,
    distractors: Sequence[Distractor] = (),
    zoom: float = 0.0,
    times_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> Outcome:
    """Score one frame's detections against the evader's true pose and visible marker pixels.

    A false positive within the match tolerance of a distractor's bearing is counted as one on
    a distractor. ``times_s``: render, detect (wall) and detect (CPU) time of the frame.
    """
    local = robot.inverse().compose(evader.pose)
    true_bearing = math.atan2(local.y_m, local.x_m)
    true_range = math.hypot(local.x_m, local.y_m)
    f = cam.focal_px(zoom)
    m = evader.marker or MarkerPanel()
    full_px = (f * m.width_m / true_range) * (f * m.height_m / true_range)
    visible = true_range <= scoring.max_range_m and marker_pixels >= 0.5 * full_px
    seen_at_all = marker_pixels > 0  # a match then is no false positive, even if it is not counted

    reported = [d for d in dset.detections if d.confidence >= scoring.min_confidence]
    distractor_bearings = [
        math.atan2(p.y_m, p.x_m)
        for p in (robot.inverse().compose(Pose2(d.x_m, d.y_m, 0.0)) for d in distractors)
    ]
    tp: Detection | None = None
    fp = fp_distractor = 0
    for d in reported:
        err = abs(wrap_angle(d.bearing_rad - true_bearing))
        if tp is None and seen_at_all and err <= scoring.match_rad:
            tp = d
        else:
            fp += 1
            fp_distractor += any(
                abs(wrap_angle(d.bearing_rad - b)) <= scoring.match_rad for b in distractor_bearings
            )
    if not visible:
        tp = None  # matched a barely visible marker: scored neither way
    pos_err = None
    if tp is not None and tp.range_m is not None:
        xy, _ = detection_to_map(robot, tp.bearing_rad, tp.range_m,
                                 tp.sigma_bearing_rad, tp.sigma_range_m)
        pos_err = float(math.hypot(xy[0] - evader.pose.x_m, xy[1] - evader.pose.y_m))
    return Outcome(
        visible=visible,
        true_positive=tp is not None,
        false_positives=fp,
        false_on_distractors=fp_distractor,
        bearing_error_rad=abs(wrap_angle(tp.bearing_rad - true_bearing)) if tp else None,
        position_error_m=pos_err,
        render_s=times_s[0],
        detect_s=times_s[1],
        detect_cpu_s=times_s[2],
    )


def run_scene(
    grid: OccupancyGrid,
    scene: Scene,
    detector: MarkerDetector,
    rng: np.random.Generator,
    scoring: Scoring,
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
                         max_range_m=scoring.max_range_m, rng=rng)
    t2, c2 = time.perf_counter(), time.process_time()
    dset = detector.detect(frame.image, scene.pan_rad, scan=scan, max_range_m=scoring.max_range_m)
    t3, c3 = time.perf_counter(), time.process_time()
    return score(cam, scene.robot, scene.evader, frame.marker_pixels[0], dset, scoring,
                 scene.distractors, times_s=(t1 - t0, t3 - t2, c3 - c2))


# --- frames from seeded sim games -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Frame:
    """One call of a pursuer camera's detector during a game."""

    pan_rad: float
    tilt_rad: float
    zoom: float
    detections: DetectionSet
    detect_s: float
    detect_cpu_s: float


class TimedPerception:
    """A pursuer's perception stage that times each frame's detection and hands it to
    ``on_frame``.

    The agent detects in its tick, right after the world rendered the frame in the same
    lock-step cycle, so the world is still in the state the frame was rendered from; the
    detections returned are unchanged, and so is the game.
    """

    def __init__(self, inner: Perception, on_frame: Callable[[Frame], None]) -> None:
        self.inner = inner
        self.on_frame = on_frame

    def detect(self, frame: CameraFrame, scan: LaserScan | None) -> DetectionSet:
        t0, c0 = time.perf_counter(), time.process_time()
        dset = self.inner.detect(frame, scan)
        t1, c1 = time.perf_counter(), time.process_time()
        self.on_frame(Frame(frame.pan_rad, frame.tilt_rad, frame.zoom, dset, t1 - t0, c1 - c0))
        return dset


@dataclass(frozen=True, slots=True)
class GameRun:
    """One benchmarked game: how it ended and its scored frames."""

    seed: int
    capture_time_s: float | None
    sim_time_s: float
    wall_s: float
    camera: CameraModel
    outcomes: list[Outcome]


def play_game(seed: int, args: argparse.Namespace, scoring: Scoring) -> GameRun:
    """Play one seeded lock-step game with the camera detector, scoring every frame."""
    sim: dict[str, object] = {"seed": seed, "detector": "camera", "pursuers": args.pursuers}
    if args.distractors is not None:
        sim["distractors"] = args.distractors
    game = {"map": args.map, "max_time_s": args.max_time, "prior_map": getattr(args, "prior_map", None)}
    cfg = load_config(None, sim=sim, game=game)
    game = LockstepGame(cfg, localization=args.localization)
    cams = game.world.cameras
    assert cams is not None, "the camera detector is not active"
    outcomes: list[Outcome] = []

    def scorer(rid: RobotId, cam: CameraModel) -> Callable[[Frame], None]:
        def on_frame(fr: Frame) -> None:
            view = cams.view(rid)
            robots = list(view.others)
            m = cam.mount
            cam_pose = view.pose.compose(Pose2(m.x_m, m.y_m, m.theta_rad + fr.pan_rad))
            t0 = time.perf_counter()
            truth = render_frame(view.grid, cam_pose, cam.hfov_rad(fr.zoom), cam.width_px,
                                 cam.height_px, robots, view.distractors, None,
                                 camera_height_m=cam.height_m, tilt_rad=fr.tilt_rad)
            render_s = time.perf_counter() - t0
            for i, rob in enumerate(robots):
                if rob.marker is not None:
                    outcomes.append(score(cam, view.pose, rob, truth.marker_pixels[i], fr.detections,
                                          scoring, view.distractors, fr.zoom,
                                          (render_s, fr.detect_s, fr.detect_cpu_s)))
        return on_frame

    for rid, sim_cam in cams.cameras.items():
        runner = game.runners[rid]
        ctx = runner.state.ctx
        timed = TimedPerception(ctx.perception, scorer(rid, sim_cam.config.camera))
        runner.state = replace(runner.state, ctx=replace(ctx, perception=timed))

    def progress(p: Progress) -> None:  # an in-place line on a terminal
        print(f"\r  seed {seed}: t = {p.sim_time_s:5.1f} s, {len(outcomes)} frames",
              end="", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    result = game.run(progress if sys.stderr.isatty() else None)
    if sys.stderr.isatty():
        print("\r\033[K", end="", file=sys.stderr)
    camera = next(iter(cams.cameras.values())).config.camera
    wall_s = time.perf_counter() - t0
    return GameRun(seed, result.capture_time_s, result.sim_time_s, wall_s, camera, outcomes)


# --- report -----------------------------------------------------------------------------------


def _stats(values: list[float], pct: float = 95.0) -> str:
    if not values:
        return "n/a"
    a = np.asarray(values)
    return f"median {np.median(a):.3f}  p{pct:g} {np.percentile(a, pct):.3f}  (n={a.size})"


def report(outcomes: list[Outcome], min_confidence: float, render_label: str) -> None:
    """Print precision, recall, errors and times over all scored frames."""
    tp = sum(o.true_positive for o in outcomes)
    fp = sum(o.false_positives for o in outcomes)
    fp_distractor = sum(o.false_on_distractors for o in outcomes)
    visible = sum(o.visible for o in outcomes)
    precision = tp / (tp + fp) if tp + fp else float("nan")
    recall = tp / visible if visible else float("nan")
    print(f"precision {precision:.3f}  recall {recall:.3f}  (TP {tp}, FP {fp} of which "
          f"{fp_distractor} on distractors, FN {visible - tp}) at confidence >= {min_confidence}")
    print("bearing error (deg): "
          + _stats([math.degrees(o.bearing_error_rad) for o in outcomes
                    if o.bearing_error_rad is not None]))
    print("position error (m):  "
          + _stats([o.position_error_m for o in outcomes if o.position_error_m is not None]))
    print("detect time (ms):    " + _stats([o.detect_s * 1e3 for o in outcomes], 99.0))
    print("detect CPU (ms):     " + _stats([o.detect_cpu_s * 1e3 for o in outcomes], 99.0))
    print(f"{render_label + ':':<21}" + _stats([o.render_s * 1e3 for o in outcomes], 99.0))


def run_scenes(args: argparse.Namespace, scoring: Scoring) -> None:
    grid = load_map(args.map)
    rng = np.random.default_rng(args.seed)
    camera = CameraModel(args.width, args.height, math.radians(args.hfov_deg))
    detector = MarkerDetector(camera)
    cells = _free_cells(grid, 0.3)
    free = np.zeros(grid.shape, dtype=bool)
    free[cells[:, 0], cells[:, 1]] = True
    n_distractors = 6 if args.distractors is None else args.distractors
    outcomes = [
        run_scene(
            grid,
            sample_scene(grid, cells, free, rng, camera.hfov_rad(0.0), n_distractors, args.others),
            detector,
            rng,
            scoring,
        )
        for _ in range(args.scenes)
    ]
    visible = sum(o.visible for o in outcomes)
    print(f"map {args.map}, {args.scenes} scenes, seed {args.seed}, {args.width}x{args.height}, "
          f"hfov {args.hfov_deg:.1f} deg, {n_distractors} distractors, {args.others} others")
    print(f"evader visible (>=50% of the marker, <= {args.max_range:.0f} m): {visible} scenes")
    report(outcomes, args.min_confidence, "render time (ms)")


def run_games(args: argparse.Namespace, scoring: Scoring) -> None:
    runs: list[GameRun] = []
    for k, seed in enumerate(range(args.seed, args.seed + args.games)):
        run = play_game(seed, args, scoring)
        runs.append(run)
        o = run.outcomes
        end = "no capture" if run.capture_time_s is None else f"capture at {run.capture_time_s:.1f} s"
        print(f"game {k + 1}/{args.games} seed {seed}: {end}, "
              f"{len(o)} frames, {sum(x.visible for x in o)} with the evader visible, "
              f"TP {sum(x.true_positive for x in o)}, FP {sum(x.false_positives for x in o)}, "
              f"{run.wall_s:.1f} s wall", file=sys.stderr)
    outcomes = [o for r in runs for o in r.outcomes]
    captured = [r.capture_time_s for r in runs if r.capture_time_s is not None]
    cam = runs[0].camera
    print(f"map {args.map}, {args.games} lock-step games (seeds {args.seed}-{args.seed + args.games - 1}), "
          f"{args.pursuers} pursuers, camera detector, localization {args.localization}, "
          f"{cam.width_px}x{cam.height_px}, hfov {math.degrees(cam.hfov_rad(0.0)):.1f} deg")
    print(f"captured {len(captured)}/{len(runs)} games"
          + (f", median capture time {np.median(captured):.1f} s" if captured else ""))
    visible = sum(o.visible for o in outcomes)
    print(f"{len(outcomes)} frames, evader visible (>=50% of the marker, <= {args.max_range:.0f} m) "
          f"in {visible}")
    report(outcomes, args.min_confidence, "truth render (ms)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m sim_agent.benchmarks.camera",
        description=__doc__.split("\n    python")[0] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--scenes", type=int, default=300, help="number of random scenes (default)")
    source.add_argument("--games", type=int, default=0,
                        help="play this many seeded lock-step games with the camera detector instead")
    parser.add_argument("--seed", type=int, default=0,
                        help="random seed of the scenes and noise; with --games the first game's seed")
    parser.add_argument("--map", default="corridor", choices=BUILTIN_MAPS, help="built-in map")
    parser.add_argument("--distractors", type=int,
                        help="distractors per scene (default 6) or posters per game (default: the "
                        "sim config's)")
    parser.add_argument("--min-confidence", type=float, default=0.5,
                        help="confidence at which a detection counts as reported")
    parser.add_argument("--match-deg", type=float, default=3.0,
                        help="bearing tolerance for a detection to match the evader")
    parser.add_argument("--max-range", type=float, default=8.0,
                        help="laser range (m); an evader farther away is no positive")
    g = parser.add_argument_group("scenes only")
    g.add_argument("--width", type=int, default=320, help="image width (px)")
    g.add_argument("--height", type=int, default=240, help="image height (px)")
    g.add_argument("--hfov-deg", type=float, default=48.8, help="horizontal field of view")
    g.add_argument("--others", type=int, default=2, help="other pursuers per scene")
    g = parser.add_argument_group("games only (the sim camera: 320x240, 48.8 deg, 8 m laser)")
    g.add_argument("--pursuers", type=int, default=2, help="pursuers per game")
    g.add_argument("--max-time", type=float, default=300.0, help="game time limit (sim s)")
    g.add_argument("--localization", default="truth", choices=["truth", "odometry", "slam"],
                   help="the agents' pose source (frames are rendered from true poses either way)")
    args = parser.parse_args(argv)
    scoring = Scoring(args.min_confidence, math.radians(args.match_deg), args.max_range)
    if args.games > 0:
        run_games(args, scoring)
    else:
        run_scenes(args, scoring)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
