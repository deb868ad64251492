"""SLAM against simulated ground truth: ``python -m sim_agent.benchmarks.slam_sim``.

  1. explore: one pursuer drives for ``--duration`` s (300 by default) through each map, from
     the scenario's start pose to a seeded sequence of random reachable goals, closed loop on
     its SLAM pose (as on a robot: the follower steers by the estimate, the world moves the
     true robot). The agent's localizer (:mod:`agent.estimation.localization`, 30 particles)
     gets the world's odometry (per-wheel calibration error within ±0.75 %) every 100 ms and
     a laser scan every 200 ms. Printed per run: absolute trajectory error (RMS of the
     translational error over every 100 ms sample, m; no alignment, since the team frame is
     fixed by the start pose) and heading RMS for SLAM and for odometry alone, final errors,
     CPU time per scan update and the localizer's memory.
  2. games: seeded lock-step games with ``--localization slam`` (every robot runs SLAM),
     scored the same way beside games with odometry alone; capture and collisions reported.

Maps are built-in names or paths under the shared data folder's ``maps/``. Progress goes to
stderr. Quick run: ``python -m sim_agent.benchmarks.slam_sim --duration 60 --seeds 1 --games 1``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.config import Config, SimConfig, load_config
from agent.estimation.localization import AGENT_SLAM, localize, start_localizer
from agent.estimation.slam_types import SlamConfig
from agent.maps.loader import BUILTIN_MAPS, load_map
from agent.maps.planning import build_planning_grid
from agent.navigation.follow import FollowerConfig, carrot_index, drive_to
from agent.types import Pose2, RobotId, Role
from sim_agent.run.lockstep import LockstepGame
from sim_agent.world import scenario
from sim_agent.world.simulator import DT_S, World

REPO = Path(__file__).resolve().parents[2]
DEFAULT_MAPS = ("corridor", "aria/AMROffice.map", "aria/office.map")
GOAL_MIN_M = 3.0  # exploration goals are at least this far (straight line) from the robot
SAFE_STOP_M = 0.45  # the explorer stops when a laser return ahead is nearer than this
BACK_UP_STEPS = 8  # after touching a wall the explorer backs off this many 100 ms steps


def map_spec(name: str) -> str:
    """A built-in map name, or the path of a map under the shared data folder's ``maps/``."""
    if name in BUILTIN_MAPS:
        return name
    shared = Path(os.environ.get("PE_SHARED_DIR", REPO.parent / "shared"))
    return str(shared / "data" / "maps" / name)


@dataclass(frozen=True, slots=True)
class Track:
    """Errors of one robot's pose estimate against ground truth (per 100 ms sample)."""

    trans_m: NDArray[np.float64]
    heading_rad: NDArray[np.float64]

    @property
    def ate_m(self) -> float:
        return float(np.sqrt(np.mean(self.trans_m**2))) if len(self.trans_m) else math.nan

    @property
    def heading_rms_deg(self) -> float:
        return float(np.degrees(np.sqrt(np.mean(self.heading_rad**2)))) if len(self.heading_rad) else math.nan


def track(est: list[Pose2], truth: list[Pose2]) -> Track:
    e = np.array([(p.x_m, p.y_m, p.theta_rad) for p in est])
    t = np.array([(p.x_m, p.y_m, p.theta_rad) for p in truth])
    dth = (e[:, 2] - t[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
    return Track(np.hypot(e[:, 0] - t[:, 0], e[:, 1] - t[:, 1]), dth)


def nbytes(obj: Any) -> int:
    """Bytes held in numpy arrays anywhere inside a (nested) dataclass."""
    if isinstance(obj, np.ndarray):
        return int(obj.nbytes)
    if is_dataclass(obj) and not isinstance(obj, type):
        return sum(nbytes(getattr(obj, f.name)) for f in fields(obj))
    if isinstance(obj, (list, tuple)):
        return sum(nbytes(x) for x in obj)
    return 0


@dataclass(frozen=True, slots=True)
class ExploreRun:
    map: str
    seed: int
    slam: Track
    odometry: Track
    path_m: float
    update_cpu_s: NDArray[np.float64]
    memory_bytes: int
    map_cells: int
    stalls: int


def explore(name: str, seed: int, duration_s: float, slam: SlamConfig = AGENT_SLAM) -> ExploreRun:
    """One pursuer exploring ``name`` for ``duration_s``, steering by its SLAM pose."""
    cfg = Config(sim=SimConfig(seed=seed, pursuers=1))
    grid = load_map(map_spec(name), cfg.sim.map_resolution_m)
    rng = np.random.default_rng(seed)
    rid = RobotId(Role.PURSUER, 1)
    radius = cfg.robot.radius_m
    start = scenario.start_poses(grid, [rid], rng, radius)[rid]
    world = World(grid, [(rid, start)], cfg.sim, cfg.robot, rng)
    planner = build_planning_grid(grid, radius, cfg.game.clearance_margin_m, 0.2,
                                  seeds=[(start.x_m, start.y_m)])
    reach = np.flatnonzero(planner.reachable.ravel()[planner.cell_of_node])
    follower = FollowerConfig()
    goals = np.random.default_rng([seed, 7])
    loc = start_localizer(start, slam)
    pose = start
    path: tuple[tuple[float, float], ...] = ()
    est: list[Pose2] = []
    odo_est: list[Pose2] = []
    truth: list[Pose2] = []
    cpu: list[float] = []
    v_max = cfg.game.pursuer_speed_mps
    backing = 0
    for _ in range(round(duration_s / DT_S)):
        world.step()
        odo = world.odometry(rid)
        scans = (world.scan(rid),) if world.laser_due() else ()
        c0 = time.process_time()
        loc, p = localize(loc, (odo,), scans, (seed, 1, 1))
        if scans:
            cpu.append(time.process_time() - c0)
        pose = p or pose
        est.append(pose)
        odo_est.append(start.compose(odo.pose))
        truth.append(world.robots[rid].pose)
        if odo.stalled:
            backing = BACK_UP_STEPS
        if backing:
            backing -= 1
            world.command(rid, -0.15, 0.0)
            if not backing:
                path = _next_path(planner, reach, goals, pose)
            continue
        if not path or math.dist((pose.x_m, pose.y_m), path[-1]) < 0.5:
            path = _next_path(planner, reach, goals, pose)
        if not path:
            world.command(rid, 0.0, 0.5)
            continue
        i, k = carrot_index(path, pose, follower.lookahead_m)
        path = path[i:]
        v, w = drive_to(pose, path[k - i], v_max, cfg.robot.max_w_radps, follower)
        if scans and _blocked_ahead(scans[-1]):
            v = 0.0
        world.command(rid, v, w)
    r = world.robots[rid]
    return ExploreRun(name, seed, track(est, truth), track(odo_est, truth), r.path_length_m,
                      np.array(cpu), nbytes(loc), loc.grid.logodds.size, r.wall_collisions)


def _next_path(planner: Any, reach: NDArray[np.int64], rng: np.random.Generator,
               pose: Pose2) -> tuple[tuple[float, float], ...]:
    for _ in range(20):
        node = int(rng.choice(reach))
        gx, gy = planner.node_xy(node)
        goal = (float(gx), float(gy))
        if math.dist(goal, (pose.x_m, pose.y_m)) < GOAL_MIN_M:
            continue
        path = planner.plan((pose.x_m, pose.y_m), goal)
        if path:
            return path  # type: ignore[no-any-return]
    return ()


def _blocked_ahead(scan: Any) -> bool:
    ahead = np.abs(scan.bearings_rad) < math.radians(25.0)
    r = scan.ranges_m[ahead]
    return bool(np.any((r > 0.02) & (r < SAFE_STOP_M)))


@dataclass(frozen=True, slots=True)
class GameRun:
    map: str
    seed: int
    localization: str
    captured: bool
    capture_time_s: float | None
    robot_robot: int
    robot_wall: int
    tracks: dict[str, Track]


def game(name: str, seed: int, localization: str) -> GameRun:
    """A lock-step game with every robot localising by ``localization``, errors tracked."""
    cfg = load_config(None, sim={"seed": seed}, game={"map": map_spec(name)})
    g = LockstepGame(cfg, localization=localization)
    est: dict[RobotId, list[Pose2]] = {r: [] for r in g.runners}
    truth: dict[RobotId, list[Pose2]] = {r: [] for r in g.runners}
    while g.referee.over is None:
        g.cycle()
        for rid, runner in g.runners.items():
            if runner.state.pose is not None:
                est[rid].append(runner.state.pose)
                truth[rid].append(g.world.robots[rid].pose)
    g.cycle()
    res = g.referee.result()
    return GameRun(name, seed, localization, res.captured, res.capture_time_s, res.robot_robot_collisions,
                   res.robot_wall_collisions, {str(r): track(est[r], truth[r]) for r in est})


def _print_explore(runs: list[ExploreRun], duration_s: float) -> None:
    print(f"\nExploration, {duration_s:.0f} s per run, 1 pursuer steering by its SLAM pose "
          "(ATE = RMS translational error, no alignment; target <= 0.10 m):")
    print(f"{'map':22s} {'seed':>4s} {'path m':>7s} {'ATE slam':>9s} {'ATE odom':>9s} "
          f"{'final slam':>10s} {'final odom':>10s} {'hdg slam':>9s} {'hdg odom':>9s} {'p99 ms':>7s}")
    for r in runs:
        print(f"{r.map:22s} {r.seed:4d} {r.path_m:7.1f} {r.slam.ate_m:9.3f} {r.odometry.ate_m:9.3f} "
              f"{r.slam.trans_m[-1]:10.3f} {r.odometry.trans_m[-1]:10.3f} {r.slam.heading_rms_deg:8.2f}° "
              f"{r.odometry.heading_rms_deg:8.2f}° {np.percentile(r.update_cpu_s, 99) * 1e3:7.1f}")
    for m in dict.fromkeys(r.map for r in runs):
        rs = [r for r in runs if r.map == m]
        s = np.mean([r.slam.ate_m for r in rs])
        o = np.mean([r.odometry.ate_m for r in rs])
        print(f"  {m}: mean ATE slam {s:.3f} m, odometry {o:.3f} m over {len(rs)} runs; "
              f"{sum(r.slam.ate_m <= 0.10 for r in rs)}/{len(rs)} runs within 0.10 m; "
              f"wall stalls {sum(r.stalls for r in rs)}")
    cpu = np.concatenate([r.update_cpu_s for r in runs])
    mem = max(r.memory_bytes for r in runs)
    print(f"  update per scan (CPU): median {np.median(cpu) * 1e3:.1f} ms, p99 "
          f"{np.percentile(cpu, 99) * 1e3:.1f} ms, max {cpu.max() * 1e3:.1f} ms over {len(cpu)} scans; "
          f"localizer memory (particles, landmarks, map) up to {mem / 1e6:.1f} MB")


def _print_games(runs: list[GameRun]) -> None:
    print("\nGames (lock-step, 2 pursuers + limit-cycle evader; ATE over every robot of the game):")
    print(f"{'map':22s} {'seed':>4s} {'localization':>12s} {'capture s':>9s} {'rr':>3s} {'rw':>3s} "
          f"{'ATE mean':>9s} {'ATE max':>8s}")
    for r in runs:
        ates = [t.ate_m for t in r.tracks.values()]
        cap = f"{r.capture_time_s:9.1f}" if r.captured and r.capture_time_s is not None else f"{'no':>9s}"
        print(f"{r.map:22s} {r.seed:4d} {r.localization:>12s} {cap} {r.robot_robot:3d} {r.robot_wall:3d} "
              f"{np.mean(ates):9.3f} {np.max(ates):8.3f}")
    for loc in dict.fromkeys(r.localization for r in runs):
        rs = [r for r in runs if r.localization == loc]
        print(f"  {loc}: captured {sum(r.captured for r in rs)}/{len(rs)}, robot-robot "
              f"{sum(r.robot_robot for r in rs)}, mean ATE "
              f"{np.mean([t.ate_m for r in rs for t in r.tracks.values()]):.3f} m")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_agent.benchmarks.slam_sim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS),
                   help=f"maps (default: {' '.join(DEFAULT_MAPS)})")
    p.add_argument("--duration", type=float, default=300.0, help="exploration time per run, s (default 300)")
    p.add_argument("--seeds", type=int, default=3,
                   help="exploration seeds per map (default 3; 0 skips the explorations)")
    p.add_argument("--games", type=int, default=3,
                   help="game seeds per map and localization (default 3; 0 skips the games)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 2,
                   help="parallel runs (default: all cores)")
    args = p.parse_args(argv)
    missing = [m for m in args.maps if m not in BUILTIN_MAPS and not Path(map_spec(m)).exists()]
    if missing:
        print(f"maps not found: {', '.join(missing)} (set PE_SHARED_DIR or pass --maps corridor)",
              file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        ex = [pool.submit(explore, m, s, args.duration) for m in args.maps for s in range(args.seeds)]
        gm = [pool.submit(game, m, s, loc) for m in args.maps for s in range(args.games)
              for loc in ("slam", "odometry")]
        futures: list[Future[Any]] = [*ex, *gm]
        for done, f in enumerate(futures, 1):
            f.result()
            print(f"\r  runs {done}/{len(ex) + len(gm)}  {time.perf_counter() - t0:.0f} s", end="",
                  file=sys.stderr, flush=True)
    print(file=sys.stderr)
    if ex:
        _print_explore([f.result() for f in ex], args.duration)
    if gm:
        _print_games([f.result() for f in gm])
    return 0


if __name__ == "__main__":
    sys.exit(main())
