"""Pursuit-policy benchmark: ``python -m sim_agent.benchmarks.games``.

Plays seeded lock-step games (world and agents in one process, bit-for-bit reproducible per
seed) on every core and compares the pursuit policies of ``config.game.policy`` on known maps
(every pursuer is given the world's map, ``game.prior_map``; the paper's blank-map games are
:mod:`sim_agent.benchmarks.blank_maps`):

  * default: the default scenario (built-in corridor map, 2 pursuers, limit-cycle evader),
    ``--games`` seeds per policy (100 by default);
  * maps: every map of ``--maps`` x every policy x evaders limit-cycle and smart, 2 pursuers,
    ``--map-games`` seeds each (30 by default; the corridor/limit-cycle cell is the default
    scenario's games);
  * three: 3 pursuers on the default map against the limit-cycle evader, ``--map-games`` seeds.

Seed s gives the same start poses for every policy. Per configuration it prints the capture
rate within the time limit, the median and mean capture time with 95 % bootstrap intervals
(over all games, a game without capture counting as the time limit, so the figures are lower
bounds when the rate is below 100 %), robot-robot collisions (contacts, pursuer-evader ones
included), robot-wall stalls and the minimum pursuer separation. It writes ``summary.csv``
(the table), ``games.csv`` (one row per game) and ``capture_times.png`` (capture-time
distributions per policy) to ``--out``. Progress goes to stderr.

The games run through :mod:`sim_agent.benchmarks.executor`: ``--executor local`` (a process pool
of ``--workers``, the default), ``serial`` (this process) or ``dask`` (a Dask cluster at
``--scheduler tcp://host:port``, or a local one; the ``cluster`` extra). The tables are the same
for every executor. A game that raises is reported and left out (its configuration has fewer
games); the missing games are listed and written to ``failed_games.csv``, and the exit status is 1.

Quick run: ``python -m sim_agent.benchmarks.games --games 4 --map-games 2``.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.config import PURSUIT_POLICIES, load_config
from agent.maps.loader import BUILTIN_MAPS
from sim_agent.benchmarks import executor
from sim_agent.run.lockstep import LockstepGame

REPO = Path(__file__).resolve().parents[2]
DEFAULT_MAPS = ("corridor", "aria/AMROffice.map", "aria/office.map")
EVADERS = ("limit-cycle", "smart")
BOOTSTRAP = 2000
Row = dict[str, Any]  # one game, or one line of the table


@dataclass(frozen=True, slots=True)
class Setup:
    """One configuration of the table."""

    scenario: str
    map: str
    pursuers: int
    evader: str
    policy: str


def _data_dir() -> Path:
    shared = Path(os.environ.get("PE_SHARED_DIR", REPO.parent / "shared"))
    return shared / "data" / "maps"


def play(setup: Setup, map_spec: str, seed: int, max_time_s: float) -> Row:
    """One lock-step game; the result's fields plus the setup and the wall time."""
    cfg = load_config(
        None,
        sim={"seed": seed, "pursuers": setup.pursuers},
        game={"map": map_spec, "prior_map": map_spec, "max_time_s": max_time_s, "policy": setup.policy,
              "evader_policy": setup.evader},
    )
    t0 = time.perf_counter()
    result = asdict(LockstepGame(cfg).run())
    row: Row = {**asdict(setup), "seed": seed, "wall_s": round(time.perf_counter() - t0, 3)}
    for key in ("captured", "capture_time_s", "captured_by", "reason", "sim_time_s", "robot_robot_collisions",
                "robot_wall_collisions", "min_pursuer_separation_m"):
        row[key] = result[key]
    return row


def _short(map_spec: str) -> str:
    """A table-sized map name: ``corridor``, ``AMROffice``, ``willow``."""
    return Path(map_spec).stem.split("-")[0]


def _setups(maps: list[str], policies: list[str], parts: set[str]) -> list[tuple[Setup, str]]:
    """Every configuration to play, with the map spec to load; the default scenario first."""
    out: list[tuple[Setup, str]] = []
    if "default" in parts:
        out += [(Setup("default", "corridor", 2, "limit-cycle", p), "corridor") for p in policies]
    if "maps" in parts:
        for m in maps:
            spec = m if m in BUILTIN_MAPS else str(_data_dir() / m)
            for ev in EVADERS:
                if m == "corridor" and ev == "limit-cycle" and "default" in parts:
                    continue  # the default scenario's games
                out += [(Setup("maps", _short(m), 2, ev, p), spec) for p in policies]
    if "three" in parts:
        out += [(Setup("three", "corridor", 3, "limit-cycle", p), "corridor") for p in policies]
    return out


def _bootstrap(x: np.ndarray, stat: str, rng: np.random.Generator) -> tuple[float, float, float]:
    """The statistic and its 95 % percentile-bootstrap interval."""
    f = np.median if stat == "median" else np.mean
    if len(x) == 0:
        return math.nan, math.nan, math.nan
    samples = f(rng.choice(x, size=(BOOTSTRAP, len(x)), replace=True), axis=1)
    lo, hi = np.percentile(samples, [2.5, 97.5])
    return float(f(x)), float(lo), float(hi)


def summarise(setup: Setup, rows: list[Row], max_time_s: float) -> Row:
    """One line of the table."""
    rng = np.random.default_rng(12345)
    caught = [r for r in rows if r["captured"]]
    times = np.asarray([float(r["capture_time_s"]) if r["captured"] else max_time_s for r in rows])
    med = _bootstrap(times, "median", rng)
    mean = _bootstrap(times, "mean", rng)
    seps = [float(r["min_pursuer_separation_m"]) for r in rows if r["min_pursuer_separation_m"] is not None]
    return {
        **asdict(setup),
        "games": len(rows),
        "captured": len(caught),
        "capture_rate": round(len(caught) / len(rows), 4) if rows else math.nan,
        "median_s": round(med[0], 2), "median_lo": round(med[1], 2), "median_hi": round(med[2], 2),
        "mean_s": round(mean[0], 2), "mean_lo": round(mean[1], 2), "mean_hi": round(mean[2], 2),
        "robot_robot": sum(int(r["robot_robot_collisions"]) for r in rows),
        "games_with_robot_robot": sum(1 for r in rows if int(r["robot_robot_collisions"]) > 0),
        "robot_wall": sum(int(r["robot_wall_collisions"]) for r in rows),
        "min_sep_m": round(min(seps), 3) if seps else math.nan,
        "wall_s": round(sum(float(r["wall_s"]) for r in rows), 1),
    }


def _print_table(lines: list[Row], max_time_s: float) -> None:
    print(f"capture time: over all games, no capture = {max_time_s:.0f} s; [95 % bootstrap interval]")
    head = (f"{'scenario':8s} {'map':10s} {'np':>2s} {'evader':11s} {'policy':20s} {'games':>5s} "
            f"{'capt':>6s} "
            f"{'median s':>21s} {'mean s':>21s} {'r-r':>4s} {'r-w':>4s} {'min sep':>7s}")
    print(head)
    print("-" * len(head))
    for s in lines:
        print(f"{s['scenario']!s:8s} {s['map']!s:10s} {s['pursuers']!s:>2s} {s['evader']!s:11s} "
              f"{s['policy']!s:20s} "
              f"{s['games']!s:>5s} {float(s['capture_rate']):6.0%} "
              f"{float(s['median_s']):6.1f} [{float(s['median_lo']):5.1f},{float(s['median_hi']):6.1f}] "
              f"{float(s['mean_s']):6.1f} [{float(s['mean_lo']):5.1f},{float(s['mean_hi']):6.1f}] "
              f"{s['robot_robot']!s:>4s} {s['robot_wall']!s:>4s} {float(s['min_sep_m']):7.2f}")


def _write_csv(path: Path, rows: list[Row]) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _plot(path: Path, groups: dict[Setup, list[Row]], max_time_s: float) -> None:
    """Capture-time distributions (share of games captured by time t) per policy, one panel
    per map, evader and team size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: dict[tuple[str, int, str], dict[str, list[Row]]] = {}
    for setup, rows in groups.items():
        panels.setdefault((setup.map, setup.pursuers, setup.evader), {})[setup.policy] = rows
    n = len(panels)
    cols = min(3, n)
    nrows = -(-n // cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(5.2 * cols, 3.8 * nrows), squeeze=False)
    t = np.linspace(0.0, max_time_s, 301)
    for ax, ((m, npur, ev), by_policy) in zip(axes.flat, sorted(panels.items()), strict=False):
        for policy, rows in sorted(by_policy.items()):
            times = np.sort([float(r["capture_time_s"]) for r in rows if r["captured"]])
            share = np.searchsorted(times, t, side="right") / max(1, len(rows))
            ax.step(t, share, where="post", label=f"{policy} ({len(rows)})")
        ax.set_title(f"{m}, {npur} pursuers, {ev} evader", fontsize=10)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("share captured")
        ax.set_ylim(0.0, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_agent.benchmarks.games", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--games", type=int, default=100,
                   help="seeds per policy on the default scenario (default 100)")
    p.add_argument("--map-games", type=int, default=30,
                   help="seeds per configuration over maps and for 3 pursuers (default 30)")
    p.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS),
                   help="built-in map names or paths under the data folder's maps/ "
                        f"(default: {' '.join(DEFAULT_MAPS)}; data folder from PE_SHARED_DIR)")
    p.add_argument("--policies", nargs="+", default=list(PURSUIT_POLICIES), choices=PURSUIT_POLICIES)
    p.add_argument("--only", action="append", choices=["default", "maps", "three"],
                   help="play only these parts (repeatable; default all)")
    p.add_argument("--max-time", type=float, default=300.0, help="game time limit in s (default 300)")
    executor.add_arguments(p)
    p.add_argument("--out", type=Path, default=Path("results"), help="output folder (default results/)")
    args = p.parse_args(argv)
    run_on = executor.from_args(args, p)
    parts = set(args.only or ["default", "maps", "three"])
    setups = _setups(args.maps, args.policies, parts)
    jobs = [
        executor.Job((s, seed), play, (s, spec, seed, args.max_time), _label(s, seed))
        for s, spec in setups
        for seed in range(args.games if s.scenario == "default" else args.map_games)
    ]
    groups: dict[Setup, list[Row]] = {s: [] for s, _ in setups}
    failed: list[tuple[Setup, int, str]] = []
    t0 = time.perf_counter()
    try:
        outcomes = executor.run_all(jobs, run_on)
    except executor.ExecutorError as e:
        print(f"{p.prog}: {e}", file=sys.stderr)
        return 2
    for (setup, seed), out in outcomes.items():  # in job order, not finishing order
        if out.ok:
            groups[setup].append(out.value)
        else:
            failed.append((setup, seed, out.error))
    for rows in groups.values():
        rows.sort(key=lambda r: r["seed"])
    lines = [summarise(s, rows, args.max_time) for s, rows in groups.items()]
    args.out.mkdir(parents=True, exist_ok=True)
    _print_table(lines, args.max_time)
    _write_csv(args.out / "summary.csv", lines)
    games = [r for s in groups for r in groups[s]]
    wrote = ["summary.csv", "capture_times.png"]
    if games:
        _write_csv(args.out / "games.csv", games)
        wrote.insert(1, "games.csv")
    _plot(args.out / "capture_times.png", groups, args.max_time)
    (args.out / "failed_games.csv").unlink(missing_ok=True)  # an earlier run's
    if failed:
        _write_csv(args.out / "failed_games.csv",
                   [{**asdict(c), "seed": n, "error": e} for c, n, e in failed])
        wrote.append("failed_games.csv")
        print(f"{len(failed)} of {len(jobs)} games failed and are missing from the table:")
        for s, n, e in failed:
            print(f"  {_label(s, n)}: {e}")
    print(f"{len(jobs) - len(failed)} games in {time.perf_counter() - t0:.0f} s; wrote "
          + ", ".join(f"{args.out}/{w}" for w in wrote))
    return 1 if failed else 0


def _label(s: Setup, seed: int) -> str:
    """A game's name in progress and failure lines."""
    return f"{s.scenario}/{s.map}/{s.pursuers}p/{s.evader}/{s.policy}/seed {seed}"


if __name__ == "__main__":
    sys.exit(main())
