"""Map-registration benchmark (issue 15, registration half).

Run: ``python -m sim_agent.benchmarks.map_registration``.

Map pairs with a known true relative pose, each map built with :mod:`agent.estimation.occupancy`
from its own scans at poses re-expressed in its own random frame (translation within ±30 m,
any heading), so the true transform B -> A is ``F_A ∘ F_B⁻¹``:

  * real logs: two parts of one run, each 20-120 m of path, the second either following the
    first at an offset (temporal overlap) or anywhere in the run (overlap only by revisits):
    Intel (``slam/intel/intel.gfs.log``, GMapping-corrected poses) and MIT CSAIL
    (``slam/mit-csail/mit-csail.clf``: poses of the project's FastSLAM, 30 particles, seed 0,
    run once and cached);
  * sim: two robots' partial maps on every shipped map (``--maps``): each drives planned paths
    between seeded random goals (starting near the other robot half of the time), a
    181-beam 180 deg scan every 0.25 m cast on the world's true map (the simulator's ray
    caster, 8 m, 1 cm noise), the mapper given the true pose with 1 cm / 0.2 deg jitter;
  * different buildings: a part of one source against a part of another; every accept is a
    false accept.

Both methods of :func:`agent.maps.registration.register` run on every pair, same pairs, same
seeds. Overlap: the fraction of the smaller map's known cells that the other map also knows
under the true transform. Success: accepted with error < 0.2 m and 3 deg (error measured at
the centre of B's known cells, see :func:`agent.maps.registration.transform_error`); false
accept: accepted with error > 0.5 m or 5 deg, or any accept of two different buildings. CPU
time is the process time of one ``register`` call. Built maps are cached (``.npz``) under
``--cache`` (a folder in the system temp dir by default), never in the repository. Pairs run
through :mod:`sim_agent.benchmarks.executor`. Outputs in ``--out`` (default
``docs/benchmarks/``): ``map_registration.csv`` (the summary), ``map_registration_pairs.csv``
(one row per pair and method, with the reference's own consistency: the verification figures
of the true transform) and ``map_registration.png``; ``--summarise PAIRS_CSV`` redoes the
summary of a finished run. Progress goes to stderr.

Quick run: ``python -m sim_agent.benchmarks.map_registration --log-pairs 10 --map-pairs 4
--diff-pairs 4 --out /tmp/mr``.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.config import Config
from agent.estimation.occupancy import LogOddsGrid, build_grid
from agent.maps.loader import load_map
from agent.maps.planning import PlanningGrid, build_planning_grid
from agent.maps.registration import Method, RegistrationConfig, Transform2, register, transform_error
from agent.maps.registration.base import cell_warp, prepare
from agent.maps.registration.verify import verify
from agent.types import LaserScan, Pose2, RobotId, Role, readonly
from sim_agent.benchmarks import executor
from sim_agent.benchmarks.slam import default_data_dir

REPO = Path(__file__).resolve().parents[2]
LOGS = {"intel": "slam/intel/intel.gfs.log", "mit": "slam/mit-csail/mit-csail.clf"}
DEFAULT_MAPS = ("corridor", "aria/AMROffice.map", "aria/office.map", "aria/columbia.map",
                "ros/willow_garage/willow-2010-02-18-0.10.yaml")
BINS = ((0.0, 0.1, "<10%"), (0.1, 0.3, "10-30%"), (0.3, 0.5, "30-50%"), (0.5, 1.01, ">50%"))
SUCCESS_M, SUCCESS_RAD = 0.2, math.radians(3.0)
FALSE_M, FALSE_RAD = 0.5, math.radians(5.0)
FRAME_M = 30.0  # random frames: translation within ±this, any heading
SEGMENT_M = (20.0, 120.0)  # path length of one log part
SCAN_STEP_M = 0.25  # sim: one scan per this much path
JITTER_M, JITTER_RAD = 0.01, math.radians(0.2)  # sim: per-scan pose noise given to the mapper
LASER_NOISE_M = 0.01
MIT_SLAM_SEED = 0
MEXPLORE_CONFIDENCE = 1.0  # m-explore's estimation_confidence default
# (label, method, config): ours, the baseline at our (tuned) confidence threshold, and the
# baseline at m-explore's default threshold; all three through the same verification
METHODS: tuple[tuple[str, Method, RegistrationConfig], ...] = (
    (Method.OURS.value, Method.OURS, RegistrationConfig()),
    (Method.FEATURES.value, Method.FEATURES, RegistrationConfig()),
    (f"{Method.FEATURES.value}-c{MEXPLORE_CONFIDENCE:g}", Method.FEATURES,
     RegistrationConfig(confidence_threshold=MEXPLORE_CONFIDENCE)),
)


@dataclass(frozen=True, slots=True)
class Part:
    """One map to build: its source (a log name, or a map spec), how to pick its scans
    (log: first scan and count; sim: pair seed and robot 0/1) and its frame (x, y, theta)."""

    source: str
    a: int
    b: int
    frame: tuple[float, float, float]

    def key(self) -> str:
        text = f"{self.source}|{self.a}|{self.b}|{self.frame}"
        return hashlib.sha1(text.encode()).hexdigest()[:16]


@dataclass(frozen=True, slots=True)
class Pair:
    pair_id: int
    kind: str  # "intel", "mit", a sim map's short name, or "diff"
    a: Part
    b: Part

    def truth(self) -> Transform2 | None:
        if self.kind == "diff":
            return None
        fa, fb = Transform2(*self.a.frame), Transform2(*self.b.frame)
        return fa.compose(fb.inverse())


def _short(spec: str) -> str:
    return Path(spec).stem.split("-")[0]


# ------------------------------------------------------------------ building maps


@lru_cache(maxsize=4)
def _log(name: str, data: str, cache: str) -> tuple[tuple[LaserScan, ...], NDArray[np.float64]]:
    """Scans and reference poses (N, 3) of a log (MIT: the cached FastSLAM trajectory)."""
    from agent.estimation.carmen import read_carmen

    lasers = read_carmen(Path(data) / LOGS[name]).lasers
    scans = tuple(m.scan for m in lasers)
    if name == "intel":
        return scans, np.array([[m.pose.x_m, m.pose.y_m, m.pose.theta_rad] for m in lasers])
    path = Path(cache) / f"mit_slam_seed{MIT_SLAM_SEED}.npy"
    if not path.is_file():
        from agent.estimation.fastslam import best_trajectory
        from agent.estimation.slam_types import SlamConfig
        from sim_agent.benchmarks.slam import run_slam

        odom = np.array([[m.odom.x_m, m.odom.y_m, m.odom.theta_rad] for m in lasers])
        run = run_slam(list(lasers), odom, SlamConfig(n_particles=30), MIT_SLAM_SEED, "mit slam")
        np.save(path, best_trajectory(run.state)[1:])
    return scans, np.load(path)


def _in_frame(poses: NDArray[np.float64], frame: tuple[float, float, float]) -> NDArray[np.float64]:
    x, y = Transform2(*frame).apply(poses[:, 0], poses[:, 1])
    return np.column_stack((x, y, poses[:, 2] + frame[2]))


@dataclass(frozen=True, slots=True)
class _SimMap:
    world: Any
    planner: PlanningGrid
    reach: NDArray[np.int64]
    path_max_m: float


@lru_cache(maxsize=2)
def _sim_map(spec: str) -> _SimMap:
    from sim_agent.benchmarks.slam_sim import map_spec
    from sim_agent.world.simulator import World

    cfg = Config()
    grid = load_map(map_spec(spec), cfg.sim.map_resolution_m)
    planner = build_planning_grid(grid, cfg.robot.radius_m, cfg.game.clearance_margin_m, 0.2)
    reach = np.flatnonzero(planner.reachable.ravel()[planner.cell_of_node])
    x, y = planner.node_xy(reach[0])
    world = World(grid, [(RobotId(Role.PURSUER, 1), Pose2(float(x), float(y), 0.0))], cfg.sim,
                  cfg.robot, np.random.default_rng(0))
    area = len(reach) * planner.resolution_m**2
    return _SimMap(world, planner, reach, float(np.clip(2.0 * math.sqrt(area), 20.0, 80.0)))


def _sim_path(m: _SimMap, seed: int, robot: int) -> NDArray[np.float64]:
    """Poses (N, 3) every SCAN_STEP_M along robot ``robot``'s seeded tour of the map."""
    rng = np.random.default_rng([seed, 11])
    p = m.planner
    start_a = int(rng.choice(m.reach))
    near = rng.random() < 0.5
    ax, ay = p.node_xy(start_a)
    d = np.hypot(p.node_x_m[m.reach] - ax, p.node_y_m[m.reach] - ay)
    start_b = int(rng.choice(m.reach[d < 4.0])) if near else int(rng.choice(m.reach))
    lengths = rng.uniform(0.25, 1.0, size=2) * m.path_max_m
    r = np.random.default_rng([seed, 12, robot])
    node = (start_a, start_b)[robot]
    x0, y0 = p.node_xy(node)
    pts = [(float(x0), float(y0))]
    length = 0.0
    for _ in range(50):
        if length >= lengths[robot]:
            break
        gx, gy = p.node_xy(int(r.choice(m.reach)))
        path = p.plan(pts[-1], (float(gx), float(gy)))
        for q in path:
            length += math.dist(pts[-1], q)
            pts.append(q)
    xy = np.array(pts)
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    at = np.arange(0.0, min(s[-1], lengths[robot]), SCAN_STEP_M)
    x, y = np.interp(at, s, xy[:, 0]), np.interp(at, s, xy[:, 1])
    heading = np.arctan2(np.gradient(y), np.gradient(x)) if len(at) > 1 else np.zeros(len(at))
    return np.column_stack((x, y, heading))


def _sim_scans(m: _SimMap, poses: NDArray[np.float64], rng: np.random.Generator) -> list[LaserScan]:
    sim = Config().sim
    n = sim.laser_beams
    a0, inc = -sim.laser_fov_rad / 2.0, sim.laser_fov_rad / (n - 1)
    rid = RobotId(Role.PURSUER, 1)
    out = []
    for x, y, th in poses:
        angles = th + a0 + inc * np.arange(n, dtype=np.float64)
        r = m.world.cast(float(x), float(y), angles, sim.laser_max_range_m, exclude=rid)
        hit = r < sim.laser_max_range_m
        r = np.where(hit, np.maximum(r + LASER_NOISE_M * rng.standard_normal(n), 0.0),
                     sim.laser_max_range_m)
        flags = readonly(np.where(hit, 0, 1).astype(np.uint8))
        out.append(LaserScan(0.0, a0, inc, readonly(r), sim.laser_max_range_m, flags))
    return out


def build_part(part: Part, data: str, cache: str) -> LogOddsGrid:
    """The part's grid, from the cache when it was built before."""
    path = Path(cache) / f"part_{part.key()}.npz"
    if path.is_file():
        z = np.load(path)
        lo = z["logodds"]
        lo.flags.writeable = False
        return LogOddsGrid(lo, float(z["res"]), float(z["ox"]), float(z["oy"]))
    if part.source in LOGS:
        scans, poses = _log(part.source, data, cache)
        sel = slice(part.a, part.a + part.b)
        grid = build_grid(list(scans[sel]), _in_frame(poses[sel], part.frame))
    else:
        m = _sim_map(part.source)
        truth = _sim_path(m, part.a, part.b)
        rng = np.random.default_rng([part.a, 13, part.b])
        scans = _sim_scans(m, truth, rng)
        noisy = truth + np.column_stack((JITTER_M * rng.standard_normal((len(truth), 2)),
                                         JITTER_RAD * rng.standard_normal(len(truth))))
        grid = build_grid(scans, _in_frame(noisy, part.frame))
    np.savez(path, logodds=grid.logodds, res=grid.resolution_m, ox=grid.origin_x_m, oy=grid.origin_y_m)
    return grid


# ------------------------------------------------------------------ pairs


def _frame(rng: np.random.Generator) -> tuple[float, float, float]:
    x, y = rng.uniform(-FRAME_M, FRAME_M, size=2)
    return float(x), float(y), float(rng.uniform(-math.pi, math.pi))


def _log_segment(cum: NDArray[np.float64], rng: np.random.Generator, start: int | None = None
                 ) -> tuple[int, int]:
    length = rng.uniform(*SEGMENT_M)
    if start is None:
        start = int(np.searchsorted(cum, rng.uniform(0.0, max(cum[-1] - length, 1.0))))
    end = int(np.searchsorted(cum, cum[start] + length))
    return start, max(10, end - start)


def make_pairs(log_pairs: int, map_pairs: int, diff_pairs: int, maps: list[str], seed: int,
               data: str, cache: str) -> list[Pair]:
    """Every pair of the run, seeded."""
    rng = np.random.default_rng(seed)
    pairs: list[Pair] = []
    parts_by_source: dict[str, list[Part]] = {}
    for name in LOGS:
        if not log_pairs:
            break
        _, poses = _log(name, data, cache)
        cum = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(poses[:, :2], axis=0).T))))
        for _ in range(log_pairs):
            a0, na = _log_segment(cum, rng)
            if rng.random() < 0.6:  # the second part follows the first at an offset
                off = cum[a0] + rng.uniform(0.2, 1.0) * (cum[min(a0 + na, len(cum) - 1)] - cum[a0])
                b0, nb = _log_segment(cum, rng, min(int(np.searchsorted(cum, off)), len(cum) - 20))
            else:
                b0, nb = _log_segment(cum, rng)
            pa, pb = Part(name, a0, na, _frame(rng)), Part(name, b0, nb, _frame(rng))
            pairs.append(Pair(len(pairs), name, pa, pb))
            parts_by_source.setdefault(name, []).append(pa)
    for spec in maps:
        for _ in range(map_pairs):
            s = int(rng.integers(1 << 30))
            pa, pb = Part(spec, s, 0, _frame(rng)), Part(spec, s, 1, _frame(rng))
            pairs.append(Pair(len(pairs), _short(spec), pa, pb))
            parts_by_source.setdefault(spec, []).append(pa)
    sources = sorted(parts_by_source)
    for i in range(diff_pairs if len(sources) > 1 else 0):
        sa, sb = rng.choice(len(sources), size=2, replace=False)
        la, lb = parts_by_source[sources[sa]], parts_by_source[sources[sb]]
        pa, pb = la[i % len(la)], lb[(i * 7 + 3) % len(lb)]
        pairs.append(Pair(len(pairs), "diff", pa, Part(pb.source, pb.a, pb.b, _frame(rng))))
    return pairs


def overlap(a: LogOddsGrid, b: LogOddsGrid, truth: Transform2) -> float:
    """Fraction of the smaller map's known cells the other also knows, under ``truth``."""
    import cv2

    cfg = RegistrationConfig()
    pa, pb = prepare(a, cfg), prepare(b, cfg)
    h, w = pa.occ.shape
    kb = cv2.warpAffine(pb.known.view(np.uint8), cell_warp(pa, pb, truth), (w, h),
                        flags=cv2.INTER_NEAREST).astype(bool)
    both = int(np.count_nonzero(kb & pa.known))
    return both / max(1, min(int(pa.known.sum()), int(pb.known.sum())))


def run_pair(pair: Pair, data: str, cache: str) -> list[dict[str, Any]]:
    """Both methods on one pair: one row each."""
    a, b = build_part(pair.a, data, cache), build_part(pair.b, data, cache)
    truth = pair.truth()
    ov = overlap(a, b, truth) if truth is not None else 0.0
    cfg = RegistrationConfig()
    pb = prepare(b, cfg)
    cx, cy = pb.centroid()
    ref = verify(prepare(a, cfg), pb, truth, cfg) if truth is not None else None
    rows = []
    for label, method, config in METHODS:
        c0 = time.process_time()
        r = register(a, b, method, config)
        cpu = time.process_time() - c0
        err_m = err_rad = math.nan
        if r.transform is not None and truth is not None:
            err_m, err_rad = transform_error(r.transform, truth, cx, cy)
        ok = r.accepted and err_m < SUCCESS_M and err_rad < SUCCESS_RAD
        false = r.accepted and (truth is None or err_m > FALSE_M or err_rad > FALSE_RAD)
        rows.append({
            "pair": pair.pair_id, "kind": pair.kind, "method": label,
            "overlap": round(ov, 4),
            # the reference's own consistency: the verification of the true transform
            "ref_agreement": round(ref.agreement, 3) if ref else "",
            "ref_conflict": round(ref.conflict, 3) if ref else "",
            "accepted": int(r.accepted), "success": int(ok),
            "false_accept": int(false), "err_m": round(err_m, 4),
            "err_deg": round(math.degrees(err_rad), 3), "score": round(r.score, 4),
            "overlap_cells": r.overlap_cells, "reason": r.reason, "cpu_s": round(cpu, 4),
            "cells_a": a.logodds.size, "cells_b": b.logodds.size,
        })
    return rows


# ------------------------------------------------------------------ tables


def _bin(ov: float) -> str:
    return next(name for lo, hi, name in BINS if lo <= ov < hi)


def _ref_ok(row: dict[str, Any]) -> bool:
    """The reference itself is consistent: the true transform passes the verification's
    agreement and conflict bars (the MIT reference is our own SLAM, and where its trajectory
    is bent, the two parts disagree under the "true" transform as much as under a wrong one)."""
    cfg = RegistrationConfig()
    if row["ref_conflict"] in ("", None):
        return False
    return (float(row["ref_conflict"]) <= cfg.max_conflict
            and float(row["ref_agreement"]) >= cfg.min_wall_agreement)


def load_pairs(path: Path) -> list[dict[str, Any]]:
    """Rows of a ``map_registration_pairs.csv``, numbers parsed."""
    ints = {"pair", "accepted", "success", "false_accept", "overlap_cells", "cells_a", "cells_b"}
    floats = {"overlap", "err_m", "err_deg", "score", "cpu_s"}
    with path.open() as f:
        rows: list[dict[str, Any]] = list(csv.DictReader(f))
    for r in rows:
        for k in ints:
            r[k] = int(r[k])
        for k in floats:
            r[k] = float(r[k])
    return rows


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per method and overlap bin (plus "all >=30%", "diff" and "all"): pairs, success rate,
    false accepts and CPU time."""
    out = []
    for label, _, _ in METHODS:
        mine = [r for r in rows if r["method"] == label]
        groups: list[tuple[str, list[dict[str, Any]]]] = []
        same = [r for r in mine if r["kind"] != "diff"]
        for _, _, name in BINS:
            groups.append((name, [r for r in same if _bin(r["overlap"]) == name]))
        groups.append((">=30%", [r for r in same if r["overlap"] >= 0.3]))
        groups.append((">=30% ref-ok", [r for r in same if r["overlap"] >= 0.3 and _ref_ok(r)]))
        groups.append(("diff", [r for r in mine if r["kind"] == "diff"]))
        groups.append(("all", mine))
        for name, g in groups:
            cpu = np.array([r["cpu_s"] for r in g]) if g else np.array([math.nan])
            out.append({
                "method": label, "bin": name, "pairs": len(g),
                "success_rate": round(float(np.mean([r["success"] for r in g])), 4) if g and name != "diff"
                else "",
                "accepted": sum(r["accepted"] for r in g),
                "false_accepts": sum(r["false_accept"] for r in g),
                "cpu_median_s": round(float(np.median(cpu)), 4),
                "cpu_p90_s": round(float(np.percentile(cpu, 90)), 4),
            })
    return out


def _write(path: Path, rows: list[dict[str, Any]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _print(summary: list[dict[str, Any]], rows: list[dict[str, Any]]) -> None:
    print(f"{'method':<12} {'bin':<13} {'pairs':>5} {'success':>8} {'accepted':>8} {'false':>5} "
          f"{'cpu med':>8} {'cpu p90':>8}")
    for s in summary:
        rate = f"{100 * s['success_rate']:.1f}%" if s["success_rate"] != "" else "-"
        print(f"{s['method']:<12} {s['bin']:<13} {s['pairs']:>5} {rate:>8} {s['accepted']:>8} "
              f"{s['false_accepts']:>5} {s['cpu_median_s']:>8.3f} {s['cpu_p90_s']:>8.3f}")
    print("\nsuccess at overlap >= 30% by source:")
    for label, _, _ in METHODS:
        kinds = sorted({r["kind"] for r in rows if r["kind"] != "diff"})
        cells = []
        for k in kinds:
            g = [r for r in rows if r["method"] == label and r["kind"] == k and r["overlap"] >= 0.3]
            if g:
                cells.append(f"{k} {sum(r['success'] for r in g)}/{len(g)}")
        print(f"  {label:<12} " + ", ".join(cells))


def _plot(path: Path, summary: list[dict[str, Any]], rows: list[dict[str, Any]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    names = [n for _, _, n in BINS]
    width = 0.8 / len(METHODS)
    for i, (label, _, _) in enumerate(METHODS):
        rates = [next((100 * float(s["success_rate"]) for s in summary if s["method"] == label
                       and s["bin"] == n and s["pairs"]), 0.0) for n in names]
        ax.bar(np.arange(len(names)) + (i - 0.5 * (len(METHODS) - 1)) * width, rates, width, label=label)
        cpu = [r["cpu_s"] for r in rows if r["method"] == label]
        bx.hist(cpu, bins=40, alpha=0.5, label=label)
    counts = [next((s["pairs"] for s in summary if s["bin"] == n), 0) for n in names]
    ax.set_xticks(np.arange(len(names)), [f"{n}\n({c} pairs)" for n, c in zip(names, counts, strict=True)])
    ax.axhline(90, color="grey", ls=":", lw=1)
    ax.set_ylabel("success (< 0.2 m and 3°), %")
    ax.set_xlabel("overlap under the true transform")
    ax.legend()
    bx.set_xlabel("CPU time per registration, s")
    bx.set_ylabel("pairs")
    bx.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--log-pairs", type=int, default=150, help="pairs from each real log")
    ap.add_argument("--map-pairs", type=int, default=50, help="sim pairs on each map")
    ap.add_argument("--diff-pairs", type=int, default=80, help="pairs of two different buildings")
    ap.add_argument("--maps", nargs="*", default=list(DEFAULT_MAPS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=default_data_dir())
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "pe_map_registration")
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "benchmarks")
    ap.add_argument("--summarise", type=Path, default=None, metavar="PAIRS_CSV",
                    help="no run: the summary, table and plot of an existing pairs CSV")
    executor.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.summarise is not None:
        rows = load_pairs(args.summarise)
        summary = summarise(rows)
        _write(args.out / "map_registration.csv", summary)
        _plot(args.out / "map_registration.png", summary, rows)
        _print(summary, rows)
        return 0
    config = executor.from_args(args, ap)
    args.cache.mkdir(parents=True, exist_ok=True)
    args.out.mkdir(parents=True, exist_ok=True)
    data, cache = str(args.data), str(args.cache)
    t0 = time.perf_counter()
    pairs = make_pairs(args.log_pairs, args.map_pairs, args.diff_pairs, args.maps, args.seed, data, cache)
    print(f"map_registration: {len(pairs)} pairs", file=sys.stderr)
    jobs = [executor.Job(p.pair_id, run_pair, (p, data, cache), f"{p.kind}/{p.pair_id}") for p in pairs]
    rows: list[dict[str, Any]] = []
    for out in executor.run_all(jobs, config, what="pairs").values():
        if out.ok:
            rows += out.value
        else:
            print(f"pair {out.key} failed: {out.error}", file=sys.stderr)
    rows.sort(key=lambda r: (r["pair"], r["method"]))
    summary = summarise(rows)
    _write(args.out / "map_registration.csv", summary)
    _write(args.out / "map_registration_pairs.csv", rows)
    _plot(args.out / "map_registration.png", summary, rows)
    _print(summary, rows)
    print(f"\n{len(pairs)} pairs in {time.perf_counter() - t0:.0f} s wall; outputs in {args.out}",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
