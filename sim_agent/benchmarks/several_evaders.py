"""Several-evaders benchmark (issue 18): ``python -m sim_agent.benchmarks.several_evaders``.

Seeded lock-step games with ``--evaders`` evaders (default 2) against 2 and 3 pursuers on
corridor and office, the same seeds for both policies (seed s gives the same start poses):

  * ``assign`` (ours, :mod:`agent.coordination.several`): improved global-max on the union
    while searching, then pursuers assigned to tracked evaders by the Hungarian method on
    travel time, each sub-team playing improved global-max on its evader's belief, the rest
    searching the union of the unseen;
  * ``union-global-max`` (the baseline): plain global-max on the union belief (every pursuer
    heads for the arg-max of the probability that some evader is there).

Defaults are the game's (blank maps, rendered camera and marker detector, the JPDAF tracker)
with ``--localization`` poses (default ``truth``: ground-truth poses, maps still built from
the scans; ``slam`` is several times slower). Per cell: share of games with every evader
captured within ``--max-time``, median time to capture all (a game without it counts as the
time limit, so the median is then a lower bound) and to capture the first, robot-robot
contacts and false captures. Outputs in ``--out`` (default ``docs/benchmarks/``):
``several_evaders.csv`` (the table), ``several_evaders_games.csv`` (one row per game) and
``several_evaders.png`` (time to capture all, per cell and policy). Games run through
:mod:`sim_agent.benchmarks.executor` (``--executor``, ``--workers``).

Quick run: ``python -m sim_agent.benchmarks.several_evaders --seeds 2 --maps corridor``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from agent.config import load_config
from sim_agent.benchmarks import executor
from sim_agent.benchmarks.blank_maps import resolve_maps
from sim_agent.benchmarks.games import Row, _write_csv
from sim_agent.run.lockstep import LockstepGame

MAPS = ("corridor", "aria/office.map")  # built-in names or paths under the data folder's maps/
PURSUERS = (2, 3)
POLICIES = {  # name -> (game.policy, game.multi_policy, game.multi_join_s)
    "assign": ("improved-global-max", "assign", 0.0),
    "assign-join": ("improved-global-max", "assign", 30.0),  # spare pursuers within 30 s join a chase
    "union-global-max": ("global-max", "union", 0.0),
}
DEFAULT_POLICIES = ("assign", "union-global-max")
MAX_TIME_S = 600.0  # issue 18's limit


@dataclass(frozen=True, slots=True)
class Cell:
    map: str
    pursuers: int
    evaders: int
    policy: str
    localization: str


def play(cell: Cell, map_spec: str, seed: int, max_time_s: float) -> Row:
    """One game: the cell, the seed, all / first capture times, contacts, CPU time."""
    t0 = time.process_time()
    policy, multi, join_s = POLICIES[cell.policy]
    cfg = load_config(
        None, sim={"seed": seed, "pursuers": cell.pursuers},
        game={"map": map_spec, "max_time_s": max_time_s, "policy": policy, "multi_policy": multi,
              "multi_join_s": join_s, "evaders": cell.evaders},
    )
    r = LockstepGame(cfg, localization=cell.localization).run()
    times = [e["capture_time_s"] for e in r.evaders if e["captured"]]
    return {
        **asdict(cell), "seed": seed, "error": "",
        "all_captured": r.captured, "time_all_s": r.capture_time_s,
        "time_first_s": min(times) if times else None, "captured": len(times),
        "robot_robot_contacts": r.robot_robot_collisions, "false_captures": len(r.false_captures),
        "sim_time_s": r.sim_time_s, "cpu_s": round(time.process_time() - t0, 1),
    }


def summarise(cell: Cell, rows: list[Row], max_time_s: float) -> Row:
    """One line of the table (games that raised are counted in ``errors``)."""
    ok = [r for r in rows if not r["error"]]
    n = len(ok)
    all_t = [r["time_all_s"] if r["all_captured"] else max_time_s for r in ok]
    first_t = [r["time_first_s"] if r["time_first_s"] is not None else max_time_s for r in ok]
    return {
        **asdict(cell), "games": n, "errors": len(rows) - n,
        "all_captured_share": round(sum(r["all_captured"] for r in ok) / n, 3) if n else None,
        "median_time_all_s": round(float(np.median(all_t)), 1) if n else None,
        "median_time_first_s": round(float(np.median(first_t)), 1) if n else None,
        "robot_robot_contacts": sum(r["robot_robot_contacts"] for r in ok),
        "false_captures": sum(r["false_captures"] for r in ok),
        "mean_cpu_s": round(float(np.mean([r["cpu_s"] for r in ok])), 1) if n else None,
    }


def _plot(path: Path, groups: dict[Cell, list[Row]], max_time_s: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    setups = sorted({(c.map, c.pursuers) for c in groups})
    fig, axes = plt.subplots(1, len(setups), figsize=(4.2 * len(setups), 3.6), squeeze=False)
    for ax, (m, p) in zip(axes[0], setups, strict=True):
        for cell, rows in sorted(groups.items(), key=lambda kv: kv[0].policy):
            if (cell.map, cell.pursuers) != (m, p):
                continue
            done = [r for r in rows if not r["error"]]
            t = np.sort([r["time_all_s"] if r["all_captured"] else np.inf for r in done])
            if len(t) == 0:
                continue
            ax.step(np.r_[0.0, t[np.isfinite(t)]], np.arange(np.isfinite(t).sum() + 1) / len(t),
                    where="post", label=cell.policy)
        ax.set(title=f"{m}, {p} pursuers", xlabel="time to capture all (s)", xlim=(0, max_time_s),
               ylim=(0, 1.02), ylabel="share of games")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_agent.benchmarks.several_evaders", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=10, help="seeds per cell (default 10)")
    p.add_argument("--maps", nargs="+", default=list(MAPS), help=f"maps (default: {' '.join(MAPS)})")
    p.add_argument("--pursuers", nargs="+", type=int, default=list(PURSUERS), help="team sizes (default 2 3)")
    p.add_argument("--evaders", type=int, default=2, help="evaders per game (default 2)")
    p.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES), choices=list(POLICIES))
    p.add_argument("--localization", default="truth", choices=("truth", "odometry", "slam"))
    p.add_argument("--max-time", type=float, default=MAX_TIME_S, help="game time limit in s (default 600)")
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks"), help="output folder")
    p.add_argument("--merge", nargs="+", type=Path, metavar="DIR",
                   help="no games: the table and plot from earlier runs' several_evaders_games.csv")
    executor.add_arguments(p)
    args = p.parse_args(argv)
    if args.merge:
        return _report(_load(args.merge), args.out, args.max_time)
    run_on = executor.from_args(args, p)
    maps = resolve_maps(args.maps)
    spec = dict(maps)
    cells = [Cell(m, n, args.evaders, pol, args.localization)
             for m, _ in maps for n in args.pursuers for pol in args.policies]
    jobs = [executor.Job((c, s), play, (c, spec[c.map], s, args.max_time),
                         f"{c.map}/{c.pursuers}p/{c.policy}/seed {s}")
            for c in cells for s in range(args.seeds)]
    try:
        outcomes = executor.run_all(jobs, run_on)
    except executor.ExecutorError as e:
        print(f"{p.prog}: {e}", file=sys.stderr)
        return 2
    groups: dict[Cell, list[Row]] = {c: [] for c in cells}
    for (cell, seed), out in outcomes.items():
        groups[cell].append(out.value if out.ok else {**asdict(cell), "seed": seed, "error": out.error[:200]})
    return _report(groups, args.out, args.max_time)


def _report(groups: dict[Cell, list[Row]], out: Path, max_time_s: float) -> int:
    """The games' CSV, the table and the plot into ``out``; the table on stdout."""
    out.mkdir(parents=True, exist_ok=True)
    games = [r for rows in groups.values() for r in rows]
    fields = {k: None for r in games for k in r}  # errors rows have fewer keys
    _write_csv(out / "several_evaders_games.csv", [{k: r.get(k) for k in fields} for r in games])
    table = [summarise(c, rows, max_time_s) for c, rows in groups.items()]
    _write_csv(out / "several_evaders.csv", table)
    _plot(out / "several_evaders.png", groups, max_time_s)
    for line in table:
        print(", ".join(f"{k}={v}" for k, v in line.items()))
    return 0


def _load(folders: list[Path]) -> dict[Cell, list[Row]]:
    """Games from earlier runs' several_evaders_games.csv, by cell (later folders win a cell)."""
    def num(v: str) -> float | None:
        return float(v) if v not in ("", "None") else None

    groups: dict[Cell, list[Row]] = {}
    for folder in folders:
        with (folder / "several_evaders_games.csv").open() as f:
            rows = list(csv.DictReader(f))
        got: dict[Cell, list[Row]] = {}
        for r in rows:
            cell = Cell(r["map"], int(r["pursuers"]), int(r["evaders"]), r["policy"], r["localization"])
            row: Row = {**asdict(cell), "seed": int(r["seed"]), "error": r["error"]}
            if not r["error"]:
                row |= {"all_captured": r["all_captured"] == "True", "time_all_s": num(r["time_all_s"]),
                        "time_first_s": num(r["time_first_s"]), "captured": int(r["captured"]),
                        "robot_robot_contacts": int(r["robot_robot_contacts"]),
                        "false_captures": int(r["false_captures"]), "sim_time_s": num(r["sim_time_s"]),
                        "cpu_s": num(r["cpu_s"])}
            got.setdefault(cell, []).append(row)
        groups |= {c: rs for c, rs in got.items() if any(not r["error"] for r in rs)}
    return groups


if __name__ == "__main__":
    raise SystemExit(main())
