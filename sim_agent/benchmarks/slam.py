"""SLAM benchmark on real logs: ``python -m sim_agent.benchmarks.slam``.

  1. MIT CSAIL (``slam/mit-csail/mit-csail.clf``, raw odometry, no relations available):
     runs the line FastSLAM and writes the occupancy map of the best particle's trajectory
     as ``mit-csail.png`` plus a ROS map (``mit-csail.yaml`` + ``.pgm``).
  2. Intel (``slam/intel/intel.gfs.log``): its poses are GMapping-corrected, so odometry is
     made from them plus seeded Pioneer-like noise (see :func:`noisy_odometry`), once per
     seed; the SLAM trajectory is scored with ``intel.relations`` (Kümmerle et al.) and
     printed next to the published GMapping figure, the GMapping trajectory itself and the
     noisy odometry, on the same relations. ``intel.png`` is the map of the first seed.
  3. Front end side by side on the Intel log (:mod:`sim_agent.benchmarks.slam_frontend`):
     our registration front end alone, KISS-ICP (the optional ``compare`` extra; ``--no-kiss``
     skips it) and the full SLAM of part 2, on the same seeds and relations: relations
     error (all, and at most 10 s apart between different scans) and CPU time per scan in
     one table, also written as ``slam_frontend.csv`` (and per seed
     ``slam_frontend_seeds.csv``) to ``--out``.
  4. Update time per scan (line extraction, registration and filter; median and p99) at
     30 and 100 particles on the MIT log, and memory.

Data default to ``../shared/data`` next to the repository (or ``$PE_SHARED_DIR/data``);
output goes to ``--out`` (a temporary folder by default). Progress goes to stderr.
Quick run: ``python -m sim_agent.benchmarks.slam --seeds 1 --timing-scans 300``; the front-end
table alone: ``python -m sim_agent.benchmarks.slam --only frontend --out DIR``.
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from agent.estimation.carmen import CarmenLaser, read_carmen
from agent.estimation.fastslam import best_trajectory, init_slam, slam_update
from agent.estimation.occupancy import build_grid, grid_image, to_occupancy_grid
from agent.estimation.slam_eval import (
    RelationsScore,
    ate,
    load_relations,
    relations_error,
    relative,
)
from agent.estimation.slam_geometry import compose
from agent.estimation.slam_types import SlamConfig, SlamState
from agent.maps.ros import save_ros_map
from agent.types import Pose2
from sim_agent.benchmarks.slam_frontend import Track, frontend_table, run_frontends

INTEL_IPC_OFFSET_S = 976052857.337284  # gfs logger time -> ipc time of intel.relations
GMAPPING_INTEL = "0.070 ± 0.083 m (Kümmerle et al. 2009, RBPF 50 particles, all 2984)"


def default_data_dir() -> Path:
    env = os.environ.get("PE_SHARED_DIR")
    base = Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared"
    return base / "data"


@dataclass(frozen=True, slots=True)
class Run:
    """One SLAM run: final state, per-scan update times (s; CPU time of this process, so
    other processes on a shared machine do not inflate it, and wall time) and total wall."""

    state: SlamState
    cpu_s: NDArray[np.float64]
    wall_s: NDArray[np.float64]
    total_s: float


def run_slam(lasers: list[CarmenLaser], odom: NDArray[np.float64], config: SlamConfig,
             seed: int, label: str) -> Run:
    """SLAM over scans with odometry poses (N, 3) (one per scan, any frame)."""
    state = init_slam(config, Pose2(*map(float, odom[0])))
    rng = np.random.default_rng(seed)
    deltas = np.vstack((np.zeros(3), relative(odom[:-1], odom[1:])))
    cpu, wall = np.empty(len(lasers)), np.empty(len(lasers))
    start = time.perf_counter()
    for i, (msg, d) in enumerate(zip(lasers, deltas, strict=True)):
        t, c = time.perf_counter(), time.process_time()
        state = slam_update(state, Pose2(*map(float, d)), msg.scan, rng)
        cpu[i], wall[i] = time.process_time() - c, time.perf_counter() - t
        if i % 50 == 0 or i == len(lasers) - 1:
            print(f"\r[{label}] scan {i + 1}/{len(lasers)}  "
                  f"{np.median(cpu[: i + 1]) * 1e3:.1f} ms/scan median", end="",
                  file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return Run(state, cpu, wall, time.perf_counter() - start)


def noisy_odometry(poses: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.float64]:
    """Odometry from reference poses (N, 3): each step's motion gets Pioneer-like errors,
    random (3 % forward and 1 % sideways per metre, 3 % of the turn plus 1 deg per metre in
    heading, small floors) and systematic (wheel scale +1 %, heading drift +0.5 deg/m)."""
    u = relative(poses[:-1], poses[1:])
    d = np.hypot(u[:, 0], u[:, 1])
    sigma = np.column_stack((
        0.03 * d + 0.002, 0.01 * d + 0.002,
        0.03 * np.abs(u[:, 2]) + math.radians(1.0) * d + math.radians(0.1),
    ))
    un = u + sigma * rng.standard_normal(u.shape)
    un[:, 0] *= 1.01
    un[:, 2] += math.radians(0.5) * d
    out = [poses[0]]
    for step in un:
        out.append(compose(out[-1], step))
    return np.array(out)


def save_map(lasers: list[CarmenLaser], traj: NDArray[np.float64], out: Path, name: str) -> Path:
    """Occupancy map of scans at ``traj``: ``<name>.png`` and a ROS ``<name>.yaml``."""
    grid = build_grid([m.scan for m in lasers], traj)
    png = out / f"{name}.png"
    cv2.imwrite(str(png), grid_image(grid))
    save_ros_map(to_occupancy_grid(grid, name=name), out / f"{name}.yaml")
    return png


def bench_mit(data: Path, out: Path, config: SlamConfig, seed: int) -> Run:
    lasers = list(read_carmen(data / "slam" / "mit-csail" / "mit-csail.clf").lasers)
    odom = np.array([[m.odom.x_m, m.odom.y_m, m.odom.theta_rad] for m in lasers])
    run = run_slam(lasers, odom, config, seed, f"mit {config.n_particles}p")
    png = save_map(lasers, best_trajectory(run.state)[1:], out, "mit-csail")
    print(f"MIT CSAIL: {len(lasers)} scans in {run.total_s:.1f} s; map {png}")
    return run


def _row(name: str, score: RelationsScore) -> str:
    return f"  {name:<34} {score.summary()}"


def bench_intel(data: Path, out: Path, config: SlamConfig, seeds: list[int],
                report: bool = True, frontend: bool = False, kiss: bool = True) -> None:
    """Part 2 (with ``report``) and part 3 (with ``frontend``) on the same SLAM runs."""
    folder = data / "slam" / "intel"
    lasers = list(read_carmen(folder / "intel.gfs.log").lasers)
    rel = load_relations(folder / "intel.relations")
    stamps = np.array([m.stamp_s for m in lasers]) + INTEL_IPC_OFFSET_S
    ref = np.array([[m.pose.x_m, m.pose.y_m, m.pose.theta_rad] for m in lasers])
    rows: list[tuple[str, NDArray[np.float64]]] = [("GMapping trajectory (gfs log)", ref)]
    odoms: dict[int, NDArray[np.float64]] = {}
    slam_tracks: list[Track] = []
    for seed in seeds:
        odom = noisy_odometry(ref, np.random.default_rng(seed))
        run = run_slam(lasers, odom, config, seed, f"intel seed {seed}")
        traj = best_trajectory(run.state)[1:]
        odoms[seed] = odom
        slam_tracks.append(Track("our full SLAM", seed, traj, run.cpu_s))
        rows += [(f"noisy odometry, seed {seed}", odom), (f"line FastSLAM, seed {seed}", traj)]
        print(f"Intel seed {seed}: {run.total_s:.1f} s, ATE vs GMapping trajectory "
              f"{ate(traj[:, :2], ref[:, :2]).rmse_m:.3f} m", file=sys.stderr)
        if seed == seeds[0] and report:
            save_map(lasers, traj, out, "intel")
    if frontend:
        tracks, notes = run_frontends(lasers, odoms, config, kiss)
        frontend_table(tracks + slam_tracks, stamps, rel, out, notes)
    if not report:
        return
    print(f"Intel ({config.n_particles} particles), relations metric; published GMapping "
          f"{GMAPPING_INTEL}")
    for distinct, title in ((False, "all relations with both scans in the log"),
                            (True, "only relations between two different scans")):
        print(f" {title}:")
        slam = []
        for name, traj in rows:
            score = relations_error(stamps, traj, rel, distinct=distinct)
            print(_row(name, score))
            if name.startswith("line"):
                slam.append((score.trans_mean_m, score.rot_mean_deg))
        t, r = np.mean(slam, axis=0)
        print(f"  {'line FastSLAM, mean over seeds':<34} {t:.3f} m, {r:.2f} deg")


def bench_timing(data: Path, config: SlamConfig, seed: int, n_scans: int | None,
                 mit30: Run | None) -> None:
    lasers = list(read_carmen(data / "slam" / "mit-csail" / "mit-csail.clf",
                              max_lasers=n_scans).lasers)
    odom = np.array([[m.odom.x_m, m.odom.y_m, m.odom.theta_rad] for m in lasers])
    print(f"Update time per scan, MIT CSAIL, {len(lasers)} scans (line extraction + "
          f"registration + filter; process CPU time, wall-clock median in brackets):")
    for n in (30, 100):
        run = mit30 if (n == 30 and mit30 is not None and n_scans is None) else run_slam(
            lasers, odom, replace(config, n_particles=n), seed, f"timing {n}p")
        hist = sum(h.nbytes for h in _history_arrays(run.state))
        print(f"  {n:>3} particles: median {np.median(run.cpu_s) * 1e3:.1f} ms "
              f"({np.median(run.wall_s) * 1e3:.1f}), p99 {np.percentile(run.cpu_s, 99) * 1e3:.1f} ms, "
              f"max {run.cpu_s.max() * 1e3:.1f} ms; particle arrays "
              f"{run.state.nbytes() / 1e6:.1f} MB, trajectory history {hist / 1e6:.1f} MB, "
              f"landmarks/particle {run.state.lm_valid.sum(axis=1).mean():.0f}")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"  peak resident memory of this process: {peak:.0f} MB")


def _history_arrays(state: SlamState) -> list[NDArray[np.generic]]:
    arrays: list[NDArray[np.generic]] = []
    node = state.history
    while node is not None:
        arrays += [node.poses, node.parents]
        node = node.prev
    return arrays


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=default_data_dir(),
                    help="the shared data folder (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()) / "pe-agent-slam",
                    help="where maps are written (default: %(default)s)")
    ap.add_argument("--particles", type=int, default=30, help="particles for parts 1 and 2")
    ap.add_argument("--seeds", type=int, default=5, help="Intel noise seeds (0..n-1)")
    ap.add_argument("--timing-scans", type=int, default=None,
                    help="MIT scans for the timing part (default: all)")
    ap.add_argument("--only", choices=("mit", "intel", "frontend", "timing"), action="append",
                    help="run only these parts (repeatable)")
    ap.add_argument("--no-kiss", action="store_true",
                    help="leave KISS-ICP out of the front-end table")
    args = ap.parse_args(argv)
    parts = set(args.only or ("mit", "intel", "frontend", "timing"))
    if not args.data.is_dir():
        print(f"data folder not found: {args.data} (use --data)", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    config = SlamConfig(n_particles=args.particles)
    mit = bench_mit(args.data, args.out, config, 0) if "mit" in parts else None
    if parts & {"intel", "frontend"}:
        bench_intel(args.data, args.out, config, list(range(args.seeds)),
                    report="intel" in parts, frontend="frontend" in parts, kiss=not args.no_kiss)
    if "timing" in parts:
        bench_timing(args.data, config, 0, args.timing_scans,
                     mit if args.particles == 30 else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
