"""Side-by-side laser odometry on the Intel log: our registration front end alone, KISS-ICP
and our full SLAM, on the same seeds and the same relations (part of
``python -m sim_agent.benchmarks.slam``; ``--only frontend`` runs it alone).

* **our front end**: :func:`agent.estimation.scan_match.register_scans` chained scan to
  scan exactly as :func:`agent.estimation.fastslam.slam_update` uses it (the noisy odometry
  delta as initial guess and prior, the local map of the last scans), and nothing else.
* **KISS-ICP** (Vizzo et al. 2023; the optional ``compare`` extra, never imported by
  ``agent/``): its own pipeline on the same points as 3-D points with z = 0, deskewing off,
  one thread, the points our front end uses (beams under 20 m). Rows: the noisy odometry
  as its initial guess (as ours) with a fine and a coarse voxel (``KISS_VOXELS_M``: accuracy
  against time), and its own constant-velocity guess as published (the gfs log keeps a
  scan every ~3 s, too far apart for it).
* **our full SLAM**: the line FastSLAM runs of the Intel part (registration + lines + filter).

Translational relation error (Kümmerle et al.) on all usable relations (as the Intel part
scores the SLAM) and on those at most 10 s apart between two different scans (local
accuracy, what an odometry front end is for; a relation whose two times fall on the same
kept scan scores the log's subsampling, not the method), and CPU time per scan
(process time, so other processes on a shared machine do not inflate it; median, p99),
pooled over seeds.
"""

from __future__ import annotations

import csv
import functools
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agent.estimation.carmen import CarmenLaser
from agent.estimation.scan_lines import scan_points
from agent.estimation.scan_match import ScanRef, extend_reference, register_scans, scan_reference
from agent.estimation.slam_eval import Relations, relations_error, relative
from agent.estimation.slam_geometry import compose
from agent.estimation.slam_particles import motion_covariance
from agent.estimation.slam_types import SlamConfig

LOCAL_S = 10.0  # relations at most this far apart in time score local (odometry) accuracy
KISS_VOXELS_M = (0.1, 0.25)  # its voxel for indoor 2-D scans (its default: max range / 100)


@dataclass(frozen=True, slots=True)
class Track:
    """One method on one seed: poses (N, 3) per scan and CPU time per scan (s)."""

    method: str
    seed: int
    poses: NDArray[np.float64]
    cpu_s: NDArray[np.float64]


def our_frontend(lasers: Sequence[CarmenLaser], odom: NDArray[np.float64],
                 config: SlamConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Poses (N, 3) chained from registered deltas, and CPU seconds per scan; the same
    calls, guess and prior as the SLAM's front end (without its filter)."""
    if config.match is None:
        raise ValueError("the front end needs SlamConfig.match")
    deltas = relative(odom[:-1], odom[1:])
    poses, cpu = np.empty((len(lasers), 3)), np.empty(len(lasers))
    poses[0] = odom[0]
    ref: ScanRef | None = None
    for i, msg in enumerate(lasers):
        c = time.process_time()
        pts = scan_points(msg.scan, config.lines)
        delta = deltas[i - 1] if i else np.zeros(3)
        if ref is not None:
            refined, info = register_scans(ref, pts, delta, motion_covariance(delta, config),
                                           config.match)
            if info is not None:
                delta = refined
        ref = extend_reference(ref, scan_reference(pts, config.match), delta, config.match)
        cpu[i] = time.process_time() - c
        if i:
            poses[i] = compose(poses[i - 1], delta)
    return poses, cpu


def kiss_available() -> str | None:
    """None when KISS-ICP can be imported, else why not."""
    try:
        import kiss_icp.kiss_icp  # type: ignore[import-untyped]  # noqa: F401
    except ImportError as exc:
        return f"kiss_icp not importable ({exc}); install the 'compare' extra"
    return None


def kiss_frontend(lasers: Sequence[CarmenLaser], odom: NDArray[np.float64], config: SlamConfig,
                  use_odometry: bool,
                  voxel_m: float = KISS_VOXELS_M[-1]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """KISS-ICP's pipeline on the scans' points (z = 0); with ``use_odometry`` its initial
    guess is the odometry delta instead of its constant-velocity model."""
    from kiss_icp.config import KISSConfig  # type: ignore[import-untyped]
    from kiss_icp.kiss_icp import KissICP

    kc = KISSConfig()
    kc.data.deskew = False
    kc.data.max_range = config.lines.max_range_m
    kc.data.min_range = config.lines.min_range_m
    kc.mapping.voxel_size = voxel_m
    kc.registration.max_num_threads = 1  # CPU time comparable with our single thread
    kiss = KissICP(kc)
    deltas = relative(odom[:-1], odom[1:])
    poses, cpu = np.empty((len(lasers), 3)), np.empty(len(lasers))
    start = _mat(odom[0])
    for i, msg in enumerate(lasers):
        c = time.process_time()
        pts = scan_points(msg.scan, config.lines)
        frame = np.column_stack((pts, np.zeros(len(pts))))
        if use_odometry and i:
            kiss.last_delta = _mat(deltas[i - 1])  # its guess is last_pose @ last_delta
        kiss.register_frame(frame, np.zeros(len(pts)))
        cpu[i] = time.process_time() - c
        t = start @ kiss.last_pose
        poses[i] = (t[0, 3], t[1, 3], math.atan2(t[1, 0], t[0, 0]))
    return poses, cpu


def _mat(p: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = math.cos(p[2]), math.sin(p[2])
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = p[:2]
    return m


def local_relations(rel: Relations, max_dt_s: float = LOCAL_S) -> Relations:
    keep = np.abs(rel.t2 - rel.t1) <= max_dt_s
    return Relations(rel.t1[keep], rel.t2[keep], rel.delta[keep])


def run_frontends(lasers: Sequence[CarmenLaser], odoms: dict[int, NDArray[np.float64]],
                  config: SlamConfig, kiss: bool) -> tuple[list[Track], list[str]]:
    """Our front end and (unless ``kiss`` is false or it is missing) KISS-ICP on every
    seed's odometry; also the notes to print (why a row is missing)."""
    tracks: list[Track] = []
    notes: list[str] = []
    runners: list[tuple[str, Callable[[NDArray[np.float64]], tuple[
        NDArray[np.float64], NDArray[np.float64]]]]] = [
        ("our front end", functools.partial(our_frontend, lasers, config=config))]
    missing = kiss_available() if kiss else "skipped (--no-kiss)"
    if missing is None:
        for v in KISS_VOXELS_M:
            runners.append((f"KISS-ICP, odometry guess, {v:g} m", functools.partial(
                kiss_frontend, lasers, config=config, use_odometry=True, voxel_m=v)))
        runners.append((f"KISS-ICP, own guess, {KISS_VOXELS_M[-1]:g} m", functools.partial(
            kiss_frontend, lasers, config=config, use_odometry=False, voxel_m=KISS_VOXELS_M[-1])))
    else:
        notes.append(f"KISS-ICP: {missing}")
    for seed, odom in odoms.items():
        for name, run in runners:
            poses, cpu = run(odom)
            tracks.append(Track(name, seed, poses, cpu))
            print(f"[frontend] {name}, seed {seed}: {np.median(cpu) * 1e3:.2f} ms/scan",
                  file=sys.stderr)
    return tracks, notes


FIELDS = ("method", "seeds", "trans_all_m", "trans_local_m", "rot_all_deg", "rot_local_deg",
          "n_all", "n_local", "cpu_median_ms", "cpu_p99_ms")


def frontend_table(tracks: Sequence[Track], stamps: NDArray[np.float64], rel: Relations,
                   out: Path, notes: Sequence[str] = ()) -> list[dict[str, str]]:
    """Print the side-by-side table and write it (``slam_frontend.csv``, mean over seeds,
    CPU pooled) and the per-seed rows (``slam_frontend_seeds.csv``) to ``out``."""
    local = local_relations(rel)
    per_seed: list[dict[str, str]] = []
    summary: list[dict[str, str]] = []
    for method in dict.fromkeys(t.method for t in tracks):
        mine = [t for t in tracks if t.method == method]
        rows = [_score(t.method, str(t.seed), [t], stamps, rel, local) for t in mine]
        per_seed += rows
        summary.append(_score(method, " ".join(str(t.seed) for t in mine), mine, stamps, rel,
                              local))
    _write(out / "slam_frontend.csv", summary)
    _write(out / "slam_frontend_seeds.csv", per_seed)
    print(f"Front end side by side, Intel: relations error (all usable / at most {LOCAL_S:.0f} s "
          f"apart, distinct scans) and CPU per scan (ms); mean over seeds "
          f"{summary[0]['seeds'] if summary else ''}:")
    print(f"  {'method':<36} {'trans all':>10} {'trans ≤10s':>11} {'rot all':>8} "
          f"{'rot ≤10s':>9} {'median':>7} {'p99':>7}")
    for r in summary:
        print(f"  {r['method']:<36} {r['trans_all_m']:>8} m {r['trans_local_m']:>9} m "
              f"{r['rot_all_deg']:>6}° {r['rot_local_deg']:>8}° {r['cpu_median_ms']:>7} "
              f"{r['cpu_p99_ms']:>7}")
    for note in notes:
        print(f"  {note}")
    print(f"  ({summary[0]['n_all'] if summary else 0} / "
          f"{summary[0]['n_local'] if summary else 0} relations; written to "
          f"{out / 'slam_frontend.csv'})")
    return summary


def _score(method: str, seeds: str, tracks: Sequence[Track], stamps: NDArray[np.float64],
           rel: Relations, local: Relations) -> dict[str, str]:
    alls = [relations_error(stamps, t.poses, rel) for t in tracks]
    locs = [relations_error(stamps, t.poses, local, distinct=True) for t in tracks]
    cpu = np.concatenate([t.cpu_s[1:] for t in tracks]) * 1e3  # the first scan only stores
    return {
        "method": method, "seeds": seeds,
        "trans_all_m": f"{np.mean([s.trans_mean_m for s in alls]):.4f}",
        "trans_local_m": f"{np.mean([s.trans_mean_m for s in locs]):.4f}",
        "rot_all_deg": f"{np.mean([s.rot_mean_deg for s in alls]):.3f}",
        "rot_local_deg": f"{np.mean([s.rot_mean_deg for s in locs]):.3f}",
        "n_all": str(alls[0].n_used), "n_local": str(locs[0].n_used),
        "cpu_median_ms": f"{np.median(cpu):.3f}", "cpu_p99_ms": f"{np.percentile(cpu, 99):.3f}",
    }


def _write(path: Path, rows: Sequence[dict[str, str]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS)
        w.writeheader()
        w.writerows(rows)
