"""Tracking in games (issue 14): ``python -m sim_agent.benchmarks.bench_tracking``.

Seeded lock-step games (SLAM poses on the prior map, ``game.prior_map`` = the world's map; 2
pursuers, the improved global-max policy, the limit-cycle evader sensing for itself with
``--evader-sensing laser`` by default) on every map of ``--maps`` x people ``--people`` (0, 5,
10) x estimator: ``tracker`` (the JPDAF, ``game.tracking = true``) and ``baseline`` (the latest
sighting with a finite-difference velocity, ``false``), ``--seeds`` each (seed s gives the same
start poses and the same walkers for both estimators). The detector is the rendered camera with
the agent's marker detector (``--detector camera``, as on a robot) or the world's oracle model.

Per game, besides the result's capture, capture time, robot-person contacts (blamed on the
robot, and all) and robot-robot contacts, the scores of
:mod:`sim_agent.benchmarks.tracking_games` (defined there precisely): OSPA (c = 1 m, p = 1) of
each pursuer's confirmed tracks against the bodies its laser could see, evader track ID
switches and regains, the share of the in-range time the team's evader estimate is within
0.5 m, false tracks per pursuer-minute, re-acquisition times after occlusions longer than 2 s,
and the CPU time (``time.process_time``) per pursuer tick of the tracking stage
(``agent.core.track.fold_tracks``) and of the whole agent tick (``AgentRunner.tick``: the core
step, drivers and bus), p50 and p99. Track scores are empty (NaN) for the baseline, which
keeps no tracks.

Per cell: capture rate with its 95 % Wilson interval, median capture time with its 95 %
bootstrap interval (a game without capture counts as the time limit, as in
:mod:`sim_agent.benchmarks.games`), the contacts summed, OSPA averaged over all samples, ID
switches summed, the in-range share and false tracks per minute pooled over games, the median
re-acquisition time over the pooled episodes (censored ones as 20 s; the count of those
censored and cut by the game's end beside it), and the CPU percentiles over all pursuer ticks.

The games run through :mod:`sim_agent.benchmarks.executor` (``--executor local`` by default,
``serial`` or ``dask``); a game that raises is reported and left out of its cell (its row in the
runs CSV carries the error). Outputs in ``--out`` (default ``docs/benchmarks/``):
``tracking_games_runs.csv`` (one row per game), ``tracking_games.csv`` (the table) and
``tracking_games.png`` (median capture time and in-range share by people, tracker vs baseline,
a column per map). Progress goes to stderr; the table to stdout.

Quick run: ``python -m sim_agent.benchmarks.bench_tracking --seeds 1 --maps corridor --people 5``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np

import agent.core.track
from agent.config import SIM_DETECTORS, load_config
from agent.core.state import AgentState
from agent.types import Role
from sim_agent.benchmarks import executor
from sim_agent.benchmarks.blank_maps import resolve_maps
from sim_agent.benchmarks.games import DEFAULT_MAPS, Row, _bootstrap, _short, _write_csv
from sim_agent.benchmarks.tracking_games import GameRecorder, percentile_ms, reacq_times
from sim_agent.run.lockstep import LockstepGame

ESTIMATORS = ("tracker", "baseline")
DEFAULT_PEOPLE = (0, 5, 10)
EVADER_SENSING = ("laser", "team")
MAX_TIME_S = 300.0
Z95 = 1.959964  # the normal 97.5 % quantile of the Wilson interval


@dataclass(frozen=True, slots=True)
class Cell:
    """One configuration of the table."""

    map: str
    people: int
    estimator: str


@contextmanager
def _timed_tracker(samples: list[float]) -> Iterator[None]:
    """``agent.core.track.fold_tracks`` timed (CPU s per pursuer call into ``samples``) while
    inside; the step module calls it through the module, so the patch reaches every agent."""
    original = agent.core.track.fold_tracks

    def timed(state: AgentState, *args: Any, **kwargs: Any) -> AgentState:
        c0 = time.process_time()
        out = original(state, *args, **kwargs)
        if state.ctx.me.role is Role.PURSUER:
            samples.append(time.process_time() - c0)
        return out

    agent.core.track.fold_tracks = timed
    try:
        yield
    finally:
        agent.core.track.fold_tracks = original


def _timed_tick(tick: Callable[[float], Any], samples: list[float]) -> Callable[[float], Any]:
    def timed(now: float) -> Any:
        c0 = time.process_time()
        out = tick(now)
        samples.append(time.process_time() - c0)
        return out

    return timed


def play(cell: Cell, map_spec: str, seed: int, max_time_s: float, detector: str = "camera",
         evader_sensing: str = "laser") -> Row:
    """One lock-step game scored cycle by cycle: the cell, the seed, the result's fields, the
    tracking scores and the CPU percentiles (raw tick times in ``_tracker_s``/``_step_s``)."""
    cfg = load_config(
        None,
        sim={"seed": seed, "pursuers": 2, "people": cell.people, "detector": detector},
        game={"map": map_spec, "prior_map": map_spec, "max_time_s": max_time_s,
              "tracking": cell.estimator == "tracker", "evader_sensing": evader_sensing},
    )
    t0, c0 = time.perf_counter(), time.process_time()
    game = LockstepGame(cfg, localization="slam")
    pursuers = sorted(r for r in game.runners if r.role is Role.PURSUER)
    rec = GameRecorder(pursuers, cfg.game.tracking, cfg.sim.laser_max_range_m, cfg.sim.laser_fov_rad)
    tracker_s: list[float] = []
    step_s: list[float] = []
    for rid in pursuers:
        runner = game.runners[rid]
        runner.tick = _timed_tick(runner.tick, step_s)  # type: ignore[method-assign,assignment]
    with _timed_tracker(tracker_s):
        while True:
            over = game.referee.over is not None
            game.cycle()  # after the end: one more, so every agent hears it and stops
            laser = game.world.laser_due()  # the step count is that of the cycle that just ran
            rec.observe(game.world, {rid: game.runners[rid].state for rid in pursuers}, laser)
            if over:
                break
    result = asdict(game.referee.result())
    row: Row = {**asdict(cell), "seed": seed, "detector": detector, "evader_policy": cfg.game.evader_policy,
                "evader_sensing": evader_sensing, "error": ""}
    for key in ("captured", "capture_time_s", "reason", "sim_time_s", "robot_person_contacts",
                "robot_person_contacts_all", "robot_robot_collisions"):
        row[key] = result[key]
    row |= rec.scores(float(result["sim_time_s"]))
    on = cfg.game.tracking
    row |= {
        "tracker_p50_ms": round(percentile_ms(tracker_s, 50), 3) if on else math.nan,
        "tracker_p99_ms": round(percentile_ms(tracker_s, 99), 3) if on else math.nan,
        "step_p50_ms": round(percentile_ms(step_s, 50), 3),
        "step_p99_ms": round(percentile_ms(step_s, 99), 3),
        "cpu_s": round(time.process_time() - c0, 2),
        "wall_s": round(time.perf_counter() - t0, 2),
        "_tracker_s": tracker_s if on else [],
        "_step_s": step_s,
    }
    return row


def error_row(cell: Cell, seed: int, out: executor.Outcome) -> Row:
    """The row of a game that raised (or whose worker died)."""
    return {**asdict(cell), "seed": seed, "error": out.error[:200], "wall_s": round(out.wall_s, 2)}


def _label(cell: Cell, seed: int) -> str:
    return f"{cell.map}/{cell.people} people/{cell.estimator}/seed {seed}"


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial share k/n (NaN for n = 0)."""
    if n == 0:
        return math.nan, math.nan
    p = k / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, mid - half), min(1.0, mid + half)


def _nansum(rows: list[Row], key: str) -> float:
    vals = [float(r[key]) for r in rows if not math.isnan(float(r[key]))]
    return float(sum(vals)) if vals else math.nan


def summarise(cell: Cell, rows: list[Row], max_time_s: float) -> Row:
    """One line of the table from the cell's games (those that raised counted in ``errors``)."""
    rng = np.random.default_rng(12345)
    ok = [r for r in rows if not r["error"]]
    caught = sum(1 for r in ok if r["captured"])
    lo, hi = wilson(caught, len(ok))
    times = np.asarray([float(r["capture_time_s"]) if r["captured"] else max_time_s for r in ok])
    med = _bootstrap(times, "median", rng)
    n_ospa = sum(int(r["ospa_samples"]) for r in ok)
    ospa = sum(float(r["ospa_m"]) * int(r["ospa_samples"]) for r in ok if r["ospa_samples"])
    n_in = sum(int(r["in_range_cycles"]) for r in ok)
    minutes = sum(float(r["pursuer_min"]) for r in ok)
    false = _nansum(ok, "false_tracks") if ok else math.nan
    episodes = [e for r in ok for e in r["_reacq"]]
    reacq = reacq_times(episodes)
    tracker = [t for r in ok for t in r["_tracker_s"]]
    step = [t for r in ok for t in r["_step_s"]]
    nan = math.nan
    return {
        **asdict(cell),
        "games": len(ok), "errors": len(rows) - len(ok),
        "captured": caught,
        "capture_rate": round(caught / len(ok), 4) if ok else nan,
        "rate_lo": round(lo, 4), "rate_hi": round(hi, 4),
        "median_s": round(med[0], 2), "median_lo": round(med[1], 2), "median_hi": round(med[2], 2),
        "blamed_contacts": sum(int(r["robot_person_contacts"]) for r in ok),
        "person_contacts_all": sum(int(r["robot_person_contacts_all"]) for r in ok),
        "robot_robot": sum(int(r["robot_robot_collisions"]) for r in ok),
        "ospa_m": round(ospa / n_ospa, 4) if n_ospa else nan,
        "id_switches": _nansum(ok, "evader_id_switches") if ok else nan,
        "id_regains": _nansum(ok, "evader_id_regains") if ok else nan,
        "in_range_share": round(sum(int(r["in_range_near"]) for r in ok) / n_in, 4) if n_in else nan,
        "false_tracks_per_min": round(false / minutes, 3) if minutes and not math.isnan(false) else nan,
        "reacq_median_s": round(float(np.median(reacq)), 2) if reacq else nan,
        "reacq_episodes": len(episodes),
        "reacq_censored": sum(1 for e in episodes if e.censored == "limit"),
        "reacq_cut": sum(1 for e in episodes if e.censored == "end"),
        "tracker_p50_ms": round(percentile_ms(tracker, 50), 3),
        "tracker_p99_ms": round(percentile_ms(tracker, 99), 3),
        "step_p50_ms": round(percentile_ms(step, 50), 3),
        "step_p99_ms": round(percentile_ms(step, 99), 3),
        "cpu_s": round(sum(float(r.get("cpu_s", 0.0)) for r in ok), 1),
    }


def _f(v: Any, fmt: str) -> str:
    x = float(v)
    return format(x, fmt) if not math.isnan(x) else format("-", ">" + fmt.split(".")[0].lstrip(">"))


def print_table(lines: list[Row], max_time_s: float) -> None:
    print(f"capture: rate [95 % Wilson]; median s over all games, none = {max_time_s:.0f} s "
          "[95 % bootstrap]; in0.5: share of in-range time the team estimate is within 0.5 m;\n"
          "reacq: median s (episodes/censored at 20 s); CPU per pursuer tick, p99 ms")
    head = (f"{'map':10s} {'ppl':>3s} {'estimator':9s} {'games':>5s} {'capture':>16s} {'median s':>21s} "
            f"{'blame':>5s} {'r-r':>3s} {'ospa':>5s} {'idsw':>4s} {'in0.5':>5s} {'false/m':>7s} "
            f"{'reacq':>14s} {'trk p99':>7s} {'step p99':>8s}")
    print(head)
    print("-" * len(head))
    for s in lines:
        text = f"{s['map']!s:10s} {s['people']!s:>3s} {s['estimator']!s:9s} {s['games']!s:>5s} "
        if not s["games"]:
            print(text + f"ERROR ({s['errors']} games)")
            continue
        print(text
              + f"{float(s['capture_rate']):4.0%} [{float(s['rate_lo']):3.0%},{float(s['rate_hi']):4.0%}] "
              f"{float(s['median_s']):6.1f} [{float(s['median_lo']):5.1f},{float(s['median_hi']):6.1f}] "
              f"{s['blamed_contacts']!s:>5s} {s['robot_robot']!s:>3s} {_f(s['ospa_m'], '5.2f')} "
              f"{_f(s['id_switches'], '4.0f')} {_f(s['in_range_share'], '5.2f')} "
              f"{_f(s['false_tracks_per_min'], '7.2f')} "
              f"{_f(s['reacq_median_s'], '5.1f')} ({s['reacq_episodes']!s:>3s}/{s['reacq_censored']!s:>2s}) "
              f"{_f(s['tracker_p99_ms'], '7.2f')} {_f(s['step_p99_ms'], '8.2f')}"
              + (f"  ({s['errors']} errors)" if s["errors"] else ""))


def plot(path: Path, lines: list[Row], max_time_s: float) -> None:
    """Median capture time (with its bootstrap interval) and in-range share by people count,
    tracker vs baseline; a column per map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = list(dict.fromkeys(s["map"] for s in lines if s["games"]))
    if not maps:
        return
    fig, axes = plt.subplots(2, len(maps), figsize=(4.6 * len(maps), 6.6), squeeze=False)
    for k, m in enumerate(maps):
        top, bottom = axes[0][k], axes[1][k]
        counts = sorted({int(s["people"]) for s in lines if s["map"] == m})
        span = float(max(counts) - min(counts)) or 10.0
        for i, est in enumerate(ESTIMATORS):
            ss = sorted((s for s in lines if s["map"] == m and s["estimator"] == est and s["games"]),
                        key=lambda s: int(s["people"]))
            if not ss:
                continue
            x = np.array([int(s["people"]) for s in ss]) + (i - 0.5) * 0.04 * span  # side by side
            med = np.array([float(s["median_s"]) for s in ss])
            err = np.array([[med[j] - float(s["median_lo"]), float(s["median_hi"]) - med[j]]
                            for j, s in enumerate(ss)]).T
            top.errorbar(x, med, yerr=err, marker="o", capsize=3, label=f"{est} ({ss[0]['games']} games)")
            bottom.plot(x, [float(s["in_range_share"]) for s in ss], marker="o", label=est)
        top.axhline(max_time_s, color="0.5", linestyle=":", linewidth=1)  # no capture counts as this
        top.set_title(m, fontsize=10)
        top.set_ylabel("median capture time (s)")
        top.set_ylim(0.0, max_time_s * 1.05)
        top.legend(fontsize=7)
        bottom.set_xlabel("people")
        bottom.set_ylabel("in-range share within 0.5 m")
        bottom.set_ylim(0.0, 1.02)
        for ax in (top, bottom):
            ax.set_xticks(counts)
            ax.set_xlim(min(counts) - 0.2 * span, max(counts) + 0.2 * span)
            ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _maps(names: list[str]) -> list[tuple[str, str]]:
    """(short name, spec) of the maps asked for; a default's short name (``AMROffice``) stands for it."""
    by_short = {_short(m): m for m in DEFAULT_MAPS}
    return resolve_maps([by_short.get(n, n) for n in names])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_agent.benchmarks.bench_tracking", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3,
                   help="seeds per cell (default 3; the issue's target is 30)")
    p.add_argument("--maps", type=lambda s: s.split(","), nargs="+", default=None,
                   help="map names (corridor, AMROffice, office) or paths under the data folder's maps/, "
                        "space or comma separated (default: all three)")
    p.add_argument("--people", type=lambda s: [int(v) for v in s.split(",")], default=list(DEFAULT_PEOPLE),
                   help="walker counts, comma separated (default 0,5,10)")
    p.add_argument("--estimators", type=lambda s: s.split(","), default=list(ESTIMATORS),
                   help="tracker, baseline or both, comma separated (default both)")
    p.add_argument("--max-time", type=float, default=MAX_TIME_S, help="game time limit in s (default 300)")
    p.add_argument("--detector", choices=SIM_DETECTORS, default="camera",
                   help="camera (rendered images and the marker detector, the default) or oracle")
    p.add_argument("--evader-sensing", choices=EVADER_SENSING, default="laser",
                   help="what the evader knows of the pursuers: its own laser tracks (default) "
                        "or the team's shared states")
    executor.add_arguments(p)
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks"),
                   help="output folder (default docs/benchmarks/)")
    args = p.parse_args(argv)
    run_on = executor.from_args(args, p)
    bad = [e for e in args.estimators if e not in ESTIMATORS]
    if bad or args.seeds < 1 or any(n < 0 for n in args.people):
        p.error(f"bad --estimators {bad}" if bad else "--seeds must be >= 1 and --people >= 0")
    names = [m for group in args.maps for m in group] if args.maps else [_short(m) for m in DEFAULT_MAPS]
    maps = _maps(names)
    if not maps:
        print(f"{p.prog}: no map found", file=sys.stderr)
        return 2
    todo = [(Cell(name, n, est), spec) for name, spec in maps for n in args.people for est in args.estimators]
    games = sorted(((c, spec, s) for c, spec in todo for s in range(args.seeds)), key=lambda g: -g[0].people)
    jobs = [executor.Job((c, s), play, (c, spec, s, args.max_time, args.detector, args.evader_sensing),
                         _label(c, s)) for c, spec, s in games]  # the most people first: the longest games
    t0 = time.perf_counter()
    try:
        outcomes = executor.run_all(jobs, run_on)
    except executor.ExecutorError as e:
        print(f"{p.prog}: {e}", file=sys.stderr)
        return 2
    groups: dict[Cell, list[Row]] = {c: [] for c, _ in todo}
    failed: list[tuple[Cell, int, str]] = []
    for key, out in outcomes.items():
        cell, seed = cast(tuple[Cell, int], key)
        groups[cell].append(out.value if out.ok else error_row(cell, seed, out))
        if not out.ok:
            failed.append((cell, seed, out.error))
    for rows in groups.values():
        rows.sort(key=lambda r: r["seed"])
    lines = [summarise(c, rows, args.max_time) for c, rows in groups.items()]
    print_table(lines, args.max_time)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = [r for rows in groups.values() for r in rows]
    keys = list(dict.fromkeys(k for r in runs for k in r if not k.startswith("_")))  # error rows lack most
    _write_csv(args.out / "tracking_games_runs.csv", [{k: r.get(k, "") for k in keys} for r in runs])
    _write_csv(args.out / "tracking_games.csv", lines)
    plot(args.out / "tracking_games.png", lines, args.max_time)
    for cell, seed, error in failed:
        print(f"  failed: {_label(cell, seed)}: {error}")
    print(f"{len(jobs) - len(failed)} of {len(jobs)} games in {time.perf_counter() - t0:.0f} s "
          f"({args.detector} detector, evader sensing {args.evader_sensing}); wrote "
          + ", ".join(str(args.out / f) for f in ("tracking_games_runs.csv", "tracking_games.csv",
                                                    "tracking_games.png")))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
