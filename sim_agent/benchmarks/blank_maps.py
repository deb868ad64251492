"""Blank-map benchmark (issue 12): ``python -m sim_agent.benchmarks.blank_maps``.

Seeded lock-step games in which the pursuers start with blank maps and map the building while
they search, side by side with the same games on a prior map (``game.prior_map`` = the world's
own map file), on the same seeds (seed s gives the same start poses in both):

  * main: every map of ``--maps`` x {blank, prior} x ``--policies``, 2 pursuers against the
    default evader, ground-truth poses (maps still built from the scans), ``--seeds`` each;
  * slam: the same with SLAM poses on corridor and AMROffice, ``--slam-seeds`` each;
  * explore: exploration-only games (``evader_policy = none``, no evader) on blank maps, 2 and 3
    pursuers, improved global-max vs the nearest-frontier baseline: time to
    ``--explore-target`` (90 %) explored.

Per cell: capture rate, median capture time with its 95 % bootstrap interval (a game without
capture counts as the time limit, so the median is a lower bound when the rate is below 100 %),
the mean explored fraction at 30/60/120/300 s (scored by the world against its true map; a
game that ended earlier counts with its final fraction), robot-robot contacts and robot-wall
stalls. A game that raises (a policy that is not implemented yet, say) is reported as an error
in its cell; the others still run. The games run through :mod:`sim_agent.benchmarks.executor`
(``--executor local``, a process pool of ``--workers``, by default; ``serial``; or ``dask`` on
``--scheduler tcp://host:port`` or a local Dask cluster, the ``cluster`` extra) with the same
tables whichever runs them. Outputs in ``--out`` (default ``docs/benchmarks/``):
``blank_maps_summary.csv``, ``blank_maps_games.csv`` (one row per game), ``blank_maps.png``
(capture-time curves, blank solid and prior dashed, and coverage curves) and
``blank_maps_explore.csv``. Progress goes to stderr.

Quick run: ``python -m sim_agent.benchmarks.blank_maps --seeds 2 --maps corridor
--policies improved-global-max``.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from agent.config import load_config
from agent.maps.loader import BUILTIN_MAPS
from sim_agent.benchmarks import executor
from sim_agent.benchmarks.games import Row, _bootstrap, _data_dir, _short, _write_csv
from sim_agent.run.lockstep import LockstepGame
from sim_agent.world.referee import MARKS_S

DEFAULT_MAPS = (
    "corridor",
    "aria/AMROffice.map",
    "aria/office.map",
    "aria/columbia.map",
    "ros/willow_garage/*.yaml",
)
DEFAULT_POLICIES = ("improved-global-max", "assigned-global-max", "frontier")
EXPLORE_POLICIES = ("improved-global-max", "frontier")
SLAM_MAPS = ("corridor", "AMROffice")  # short names: SLAM games are ~10x slower than truth ones
MAX_TIME_S = 600.0  # issue 12's limit
PARTS = ("main", "slam", "explore")
LONGEST_FIRST = ("slam", "explore", "main")  # the order the pool gets the games in
MARK_KEYS = tuple(f"{t:g}" for t in MARKS_S)


@dataclass(frozen=True, slots=True)
class Cell:
    """One configuration of the table (the games.py ``Setup`` with what blank maps add)."""

    part: str
    map: str
    prior: bool
    policy: str
    pursuers: int
    localization: str


def play(cell: Cell, map_spec: str, seed: int, max_time_s: float, explore_target: float) -> Row:
    """One lock-step game: the cell, the seed, the result's fields and the wall time. It raises
    when the game does; the executor turns that into the cell's error row (:func:`error_row`)."""
    row: Row = {**asdict(cell), "seed": seed, "error": ""}
    t0 = time.perf_counter()
    game = {"map": map_spec, "max_time_s": max_time_s, "policy": cell.policy,
            "prior_map": map_spec if cell.prior else None}
    if cell.part == "explore":
        game |= {"evader_policy": "none", "explore_target": explore_target}
    cfg = load_config(None, sim={"seed": seed, "pursuers": cell.pursuers}, game=game)
    result = LockstepGame(cfg, localization=cell.localization).run()
    row["wall_s"] = round(time.perf_counter() - t0, 3)
    r = asdict(result)
    for key in ("captured", "capture_time_s", "reason", "sim_time_s", "explored_fraction", "explore_time_s",
                "robot_robot_collisions", "robot_wall_collisions", "min_pursuer_separation_m"):
        row[key] = r[key]
    for key in MARK_KEYS:
        at = r["explored_fraction_at"].get(key)
        row[f"explored_{key}s"] = at if at is not None else r["explored_fraction"]  # ended before
    return row


def error_row(cell: Cell, seed: int, out: executor.Outcome) -> Row:
    """The row of a game that raised (or whose worker died): the cell, the seed, the error."""
    return {**asdict(cell), "seed": seed, "error": out.error[:200], "wall_s": round(out.wall_s, 3)}


def _label(cell: Cell, seed: int) -> str:
    """A game's name in progress and failure lines."""
    maps = "prior" if cell.prior else "blank"
    return f"{cell.part}/{cell.map}/{maps}/{cell.pursuers}p/{cell.policy}/{cell.localization}/seed {seed}"


def resolve_maps(maps: list[str]) -> list[tuple[str, str]]:
    """(short name, spec to load) of every map found; globs are expanded under the data folder
    and missing maps are skipped with a message on stderr."""
    out: list[tuple[str, str]] = []
    data = _data_dir()
    for m in maps:
        if m in BUILTIN_MAPS:
            out.append((m, m))
            continue
        found = sorted(data.glob(m)) if any(ch in m for ch in "*?[") else [data / m]
        found = [p for p in found if p.is_file()]
        if not found:
            print(f"blank_maps: map {m!r} not found under {data}; skipped", file=sys.stderr)
        out += [(_short(str(p)), str(p)) for p in found]
    return out


def cells(
    maps: list[tuple[str, str]], policies: list[str], parts: set[str]
) -> list[tuple[Cell, str]]:
    """Every configuration to play, with the map spec to load."""
    out: list[tuple[Cell, str]] = []
    for name, spec in maps:
        for prior in (False, True):
            if "main" in parts:
                out += [(Cell("main", name, prior, p, 2, "truth"), spec) for p in policies]
            if "slam" in parts and name in SLAM_MAPS:
                out += [(Cell("slam", name, prior, p, 2, "slam"), spec) for p in policies]
        if "explore" in parts:
            out += [
                (Cell("explore", name, False, p, n, "truth"), spec)
                for n in (2, 3)
                for p in policies
                if p in EXPLORE_POLICIES
            ]
    return out


def load_rows(path: Path) -> list[Row]:
    """Game rows written by an earlier run (``blank_maps_games.csv``), typed back."""
    def num(v: str) -> float | None:
        return float(v) if v not in ("", "None") else None

    out: list[Row] = []
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            row: Row = dict(r)
            row["prior"] = r["prior"] == "True"
            row["pursuers"] = int(r["pursuers"])
            row["seed"] = int(r["seed"])
            row["captured"] = r.get("captured") == "True"
            for key in ("capture_time_s", "explore_time_s", "sim_time_s", "explored_fraction",
                        "min_pursuer_separation_m", "wall_s"):
                row[key] = num(r.get(key, ""))
            for key in ("robot_robot_collisions", "robot_wall_collisions"):
                row[key] = int(r[key]) if r.get(key) not in (None, "") else 0
            for key in MARK_KEYS:
                row[f"explored_{key}s"] = num(r.get(f"explored_{key}s", ""))
            out.append(row)
    return out


def _median_ci(times: list[float], rng: np.random.Generator) -> tuple[float, float, float]:
    med, lo, hi = _bootstrap(np.asarray(times, dtype=float), "median", rng)
    return round(med, 2), round(lo, 2), round(hi, 2)


def summarise(cell: Cell, rows: list[Row], max_time_s: float) -> Row:
    """One line of the table (games that raised are counted in ``errors`` and left out)."""
    rng = np.random.default_rng(12345)
    ok = [r for r in rows if not r["error"]]
    errors = sorted({r["error"] for r in rows if r["error"]})
    line: Row = {**asdict(cell), "games": len(ok), "errors": len(rows) - len(ok),
                 "error": errors[0] if errors else ""}
    if cell.part == "explore":
        reached = [r for r in ok if r["explore_time_s"] is not None]
        times = [float(r["explore_time_s"]) if r["explore_time_s"] is not None else max_time_s for r in ok]
        med = _median_ci(times, rng)
        line |= {"explored_rate": round(len(reached) / len(ok), 4) if ok else math.nan,
                 "median_explore_s": med[0], "median_lo": med[1], "median_hi": med[2]}
    else:
        caught = [r for r in ok if r["captured"]]
        times = [float(r["capture_time_s"]) if r["captured"] else max_time_s for r in ok]
        med = _median_ci(times, rng)
        line |= {"capture_rate": round(len(caught) / len(ok), 4) if ok else math.nan,
                 "median_s": med[0], "median_lo": med[1], "median_hi": med[2]}
    for key in MARK_KEYS:
        vals = [float(r[f"explored_{key}s"]) for r in ok]
        line[f"explored_{key}s"] = round(float(np.mean(vals)), 4) if vals else math.nan
    line |= {
        "robot_robot": sum(int(r["robot_robot_collisions"]) for r in ok),
        "robot_wall": sum(int(r["robot_wall_collisions"]) for r in ok),
        "wall_s": round(sum(float(r["wall_s"]) for r in rows), 1),
    }
    return line


def _print_table(lines: list[Row], max_time_s: float) -> None:
    print(f"time: median over all games, none = {max_time_s:.0f} s, [95 % bootstrap interval]; "
          "explored: mean fraction at 60/120/300 s")
    head = (f"{'part':7s} {'map':10s} {'maps':5s} {'np':>2s} {'policy':20s} {'games':>5s} {'rate':>5s} "
            f"{'median s':>21s} {'60 s':>5s} {'120 s':>5s} {'300 s':>5s} {'r-r':>4s} {'r-w':>4s}")
    print(head)
    print("-" * len(head))
    for s in lines:
        rate = s["explored_rate"] if s["part"] == "explore" else s["capture_rate"]
        med = s["median_explore_s"] if s["part"] == "explore" else s["median_s"]
        text = (f"{s['part']!s:7s} {s['map']!s:10s} {'prior' if s['prior'] else 'blank':5s} "
                f"{s['pursuers']!s:>2s} {s['policy']!s:20s} {s['games']!s:>5s} ")
        if not s["games"]:
            print(text + f"ERROR ({s['errors']} games): {s['error']}")
            continue
        cover = " ".join(f"{float(s[f'explored_{k}s']):5.2f}" for k in ("60", "120", "300"))
        print(text + f"{float(rate):5.0%} {float(med):6.1f} [{float(s['median_lo']):5.1f},"
              f"{float(s['median_hi']):6.1f}] {cover} {s['robot_robot']!s:>4s} {s['robot_wall']!s:>4s}"
              + (f"  ({s['errors']} errors: {s['error']})" if s["errors"] else ""))


def _plot(path: Path, groups: dict[Cell, list[Row]], max_time_s: float) -> None:
    """Top row: share of games captured by time t, one panel per map and pose source, a colour
    per policy, blank maps solid and prior maps dashed. Bottom row: the mean explored fraction
    at 30/60/120/300 s, same styling."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: dict[tuple[str, str], dict[Cell, list[Row]]] = {}  # in map order, truth poses first
    for cell, rows in sorted(groups.items(), key=lambda kv: kv[0].localization != "truth"):
        ok = [r for r in rows if not r["error"]]
        if cell.part != "explore" and ok:
            panels.setdefault((cell.map, cell.localization), {})[cell] = ok
    if not panels:
        return
    policies = sorted({c.policy for by in panels.values() for c in by})
    colour = {p: f"C{i}" for i, p in enumerate(policies)}
    n = len(panels)
    fig, axes = plt.subplots(2, n, figsize=(4.6 * n, 7.0), squeeze=False)
    t = np.linspace(0.0, max_time_s, 301)
    marks = np.asarray(MARKS_S)
    for k, ((m, loc), by_cell) in enumerate(panels.items()):
        top, bottom = axes[0][k], axes[1][k]
        for cell, rows in sorted(by_cell.items(), key=lambda kv: (kv[0].policy, kv[0].prior)):
            style = "--" if cell.prior else "-"
            label = f"{cell.policy}, {'prior' if cell.prior else 'blank'} ({len(rows)})"
            times = np.sort([float(r["capture_time_s"]) for r in rows if r["captured"]])
            share = np.searchsorted(times, t, side="right") / len(rows)
            top.step(t, share, where="post", linestyle=style, color=colour[cell.policy], label=label)
            cover = [np.mean([float(r[f"explored_{key}s"]) for r in rows]) for key in MARK_KEYS]
            bottom.plot(marks, cover, linestyle=style, marker="o", color=colour[cell.policy], label=label)
        top.set_title(f"{m}, {loc} poses", fontsize=10)
        top.set_xlabel("time (s)")
        top.set_ylabel("share captured")
        top.set_ylim(0.0, 1.02)
        top.grid(alpha=0.3)
        top.legend(fontsize=6, loc="lower right")
        bottom.set_xlabel("time (s)")
        bottom.set_ylabel("mean explored fraction")
        bottom.set_xticks(marks)
        bottom.set_ylim(0.0, 1.02)
        bottom.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_agent.benchmarks.blank_maps", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=30, help="seeds per cell (default 30)")
    p.add_argument("--slam-seeds", type=int, default=None,
                   help="seeds per SLAM cell (default 10, at most --seeds)")
    p.add_argument("--maps", nargs="+", default=list(DEFAULT_MAPS),
                   help="built-in map names, or paths (globs allowed) under the data folder's maps/ "
                        f"(default: {' '.join(DEFAULT_MAPS)}; data folder from PE_SHARED_DIR)")
    p.add_argument("--policies", nargs="+", default=list(DEFAULT_POLICIES),
                   help=f"pursuit policies (default: {' '.join(DEFAULT_POLICIES)}; explore plays "
                        f"those of {', '.join(EXPLORE_POLICIES)})")
    p.add_argument("--only", action="append", choices=PARTS, help="play only these parts (repeatable)")
    p.add_argument("--max-time", type=float, default=MAX_TIME_S, help="game time limit in s (default 600)")
    p.add_argument("--explore-target", type=float, default=0.9,
                   help="explored fraction that ends an exploration game (default 0.9)")
    executor.add_arguments(p, ("--workers", "--jobs"))  # --jobs: this benchmark's older spelling
    p.add_argument("--merge", nargs="+", type=Path, metavar="DIR",
                   help="no games: re-make the tables and plot from earlier runs' blank_maps_games.csv")
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks"),
                   help="output folder (default docs/benchmarks/)")
    args = p.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.out, args.max_time)
    run_on = executor.from_args(args, p)
    parts = set(args.only or PARTS)
    slam_seeds = args.slam_seeds if args.slam_seeds is not None else min(10, args.seeds)
    todo = cells(resolve_maps(args.maps), args.policies, parts)
    if not todo:
        print("blank_maps: nothing to play", file=sys.stderr)
        return 2
    games = [
        (c, spec, seed) for c, spec in todo for seed in range(slam_seeds if c.part == "slam" else args.seeds)
    ]
    games.sort(key=lambda g: LONGEST_FIRST.index(g[0].part))  # stable: no idle workers at the end
    jobs = [
        executor.Job((c, seed), play, (c, spec, seed, args.max_time, args.explore_target), _label(c, seed))
        for c, spec, seed in games
    ]
    groups: dict[Cell, list[Row]] = {c: [] for c, _ in todo}
    t0 = time.perf_counter()
    try:
        outcomes = executor.run_all(jobs, run_on)
    except executor.ExecutorError as e:
        print(f"{p.prog}: {e}", file=sys.stderr)
        return 2
    for (cell, seed), out in outcomes.items():  # in job order, not finishing order
        groups[cell].append(out.value if out.ok else error_row(cell, seed, out))
    _report(groups, args.out, args.max_time)
    print(f"{len(jobs)} games in {time.perf_counter() - t0:.0f} s")
    return 0


def merge(folders: list[Path], out: Path, max_time_s: float) -> int:
    """The tables and plots of several earlier runs' games (their ``blank_maps_games.csv``)."""
    groups: dict[Cell, list[Row]] = {}
    for folder in folders:
        path = folder / "blank_maps_games.csv"
        if not path.is_file():
            print(f"blank_maps: {path} not found", file=sys.stderr)
            return 2
        for row in load_rows(path):
            groups.setdefault(Cell(*(row[f.name] for f in fields(Cell))), []).append(row)
    _report(groups, out, max_time_s)
    return 0


def _report(groups: dict[Cell, list[Row]], out: Path, max_time_s: float) -> None:
    """Print the table, write the CSVs and the plot."""
    args = argparse.Namespace(out=out, max_time=max_time_s)
    for rows in groups.values():
        rows.sort(key=lambda r: r["seed"])
    ordered = sorted(groups.items(), key=lambda kv: PARTS.index(kv[0].part))
    lines = [summarise(c, rows, args.max_time) for c, rows in ordered]
    args.out.mkdir(parents=True, exist_ok=True)
    _print_table(lines, args.max_time)
    wrote = []
    games = [r for c in groups for r in groups[c]]
    keys = list(dict.fromkeys(k for r in games for k in r))  # errored rows lack the result's keys
    _write_csv(args.out / "blank_maps_games.csv", [{k: r.get(k, "") for k in keys} for r in games])
    wrote.append("blank_maps_games.csv")
    pursuit = [s for s in lines if s["part"] != "explore"]
    explore = [s for s in lines if s["part"] == "explore"]
    if pursuit:
        _write_csv(args.out / "blank_maps_summary.csv", pursuit)
        _plot(args.out / "blank_maps.png", {c: r for c, r in groups.items() if c.part != "explore"},
              args.max_time)
        wrote += ["blank_maps_summary.csv", "blank_maps.png"]
    if explore:
        _write_csv(args.out / "blank_maps_explore.csv", explore)
        wrote.append("blank_maps_explore.csv")
    errors = sum(int(s["errors"]) for s in lines)
    print(f"{len(games)} games ({errors} errors); wrote " + ", ".join(f"{args.out}/{w}" for w in wrote))


if __name__ == "__main__":
    sys.exit(main())
