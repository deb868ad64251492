"""Unknown-start games (issue 15): ``python -m sim_agent.benchmarks.unknown_starts``.

Seeded lock-step games on blank maps with SLAM, improved global-max, 2 pursuers against the
default evader, each seed played in every mode of ``--modes``: known start poses (one team
frame), unknown ones (``game.unknown_starts``: each pursuer in its own frame until map
registration or rendezvous links the frames), and unknown ones linked by map registration
only or by rendezvous only (``game.frame_sources``). Same seed, same start poses and evader in
every mode.

Per map and mode: capture rate, median capture time with its 95 % bootstrap interval (a game
without capture counts as the time limit), robot-robot contacts; for unknown starts also the
share of games in which every pursuer linked every teammate, the median time to that, the
worst link error at the end (m, degrees) and how many links were off by more than 0.2 m / 3 deg.
Outputs in ``--out`` (default ``docs/benchmarks/``): ``unknown_starts.csv`` (the table),
``unknown_starts_games.csv`` (one row per game) and ``unknown_starts.png``. Progress on stderr.

Quick run: ``python -m sim_agent.benchmarks.unknown_starts --seeds 2 --maps corridor``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from agent.config import load_config
from agent.maps.loader import BUILTIN_MAPS
from sim_agent.benchmarks import executor
from sim_agent.benchmarks.games import _bootstrap, _data_dir, _short, _write_csv
from sim_agent.run.lockstep import LockstepGame

DEFAULT_MAPS = ("corridor", "aria/AMROffice.map", "aria/office.map")
MAX_TIME_S = 300.0
GOOD_M, GOOD_DEG = 0.2, 3.0  # the bound on an accepted transform's error

Row = dict[str, Any]


MODES = {
    "known": (False, "map+rendezvous"),
    "unknown": (True, "map+rendezvous"),
    "unknown-map": (True, "map"),
    "unknown-rendezvous": (True, "rendezvous"),
}
"""Mode -> (game.unknown_starts, game.frame_sources)."""


def play(map_spec: str, mode: str, seed: int, max_time_s: float) -> Row:
    """One lock-step game with SLAM on a blank map; the fields the table needs."""
    unknown, sources = MODES[mode]
    config = load_config(
        None,
        sim={"seed": seed},
        game={"map": map_spec, "unknown_starts": unknown, "frame_sources": sources, "max_time_s": max_time_s},
    )
    r = LockstepGame(config, localization="slam").run()
    times = list(r.merge_time_s.values())
    errs_m = [e for e in r.merge_error_m.values() if e is not None]
    errs_deg = [e for e in r.merge_error_deg.values() if e is not None]
    return {
        "map": _short(map_spec),
        "mode": mode,
        "seed": seed,
        "captured": r.captured,
        "capture_time_s": r.capture_time_s,
        "contacts": r.robot_robot_collisions,
        "merged": bool(times) and all(t is not None for t in times),
        "merge_time_s": max(t for t in times if t is not None) if times and None not in times else None,
        "merge_error_m": max(errs_m) if errs_m else None,
        "merge_error_deg": max(errs_deg) if errs_deg else None,
    }


def summarise(rows: list[Row], max_time_s: float) -> Row:
    """One line of the table: a map and a mode."""
    rng = np.random.default_rng(12345)
    t = np.array([r["capture_time_s"] if r["captured"] else max_time_s for r in rows], dtype=np.float64)
    med, lo, hi = _bootstrap(t, "median", rng)
    merged = [r for r in rows if r["merged"]]
    mt = np.array([r["merge_time_s"] for r in merged], dtype=np.float64)
    em = [r["merge_error_m"] for r in rows if r["merge_error_m"] is not None]
    ed = [r["merge_error_deg"] for r in rows if r["merge_error_deg"] is not None]
    bad = sum(
        1 for r in rows if (r["merge_error_m"] or 0.0) > GOOD_M or (r["merge_error_deg"] or 0.0) > GOOD_DEG
    )
    return {
        "map": rows[0]["map"],
        "mode": rows[0]["mode"],
        "games": len(rows),
        "capture_rate": round(sum(r["captured"] for r in rows) / len(rows), 3),
        "median_capture_s": round(med, 1),
        "ci95_lo_s": round(lo, 1),
        "ci95_hi_s": round(hi, 1),
        "contacts": sum(r["contacts"] for r in rows),
        "merged_share": round(len(merged) / len(rows), 3) if rows[0]["mode"] != "known" else "",
        "median_merge_s": round(float(np.median(mt)), 1) if len(mt) else "",
        "worst_error_m": round(max(em), 3) if em else "",
        "worst_error_deg": round(max(ed), 2) if ed else "",
        "links_off": bad if rows[0]["mode"] != "known" else "",
    }


def _plot(path: Path, groups: dict[tuple[str, str], list[Row]], max_time_s: float) -> None:
    """Share of games captured by time t, known (dashed) and unknown (solid) starts per map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    maps = sorted({m for m, _ in groups})
    fig, axes = plt.subplots(1, len(maps), figsize=(4.2 * len(maps), 3.4), squeeze=False)
    for ax, m in zip(axes[0], maps, strict=True):
        for mode, style in (
            ("known", "--"),
            ("unknown", "-"),
            ("unknown-map", ":"),
            ("unknown-rendezvous", "-."),
        ):
            rows = groups.get((m, mode), [])
            if not rows:
                continue
            t = np.sort([r["capture_time_s"] for r in rows if r["captured"]])
            y = np.arange(1, len(t) + 1) / len(rows)
            ax.step(np.r_[0.0, t], np.r_[0.0, y], style, where="post", label=f"{mode} starts")
        ax.set(title=m, xlabel="time (s)", ylabel="share captured", xlim=(0, max_time_s), ylim=(0, 1.02))
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--maps",
        nargs="+",
        default=list(DEFAULT_MAPS),
        help="built-in names or paths under ../shared/data/maps",
    )
    p.add_argument("--seeds", type=int, default=10, help="seeds per map and mode (default 10)")
    p.add_argument("--max-time", type=float, default=MAX_TIME_S, help="time limit per game (s)")
    p.add_argument(
        "--modes",
        nargs="+",
        choices=list(MODES),
        default=list(MODES),
        help="known starts, unknown with both link sources, map registration only, rendezvous only",
    )
    p.add_argument("--out", type=Path, default=Path("docs/benchmarks"), help="output folder")
    executor.add_arguments(p)
    args = p.parse_args(argv)
    if not args.out.is_dir():
        p.error(f"--out {args.out}: no such folder")
    config = executor.from_args(args, p)
    jobs = []
    for m in args.maps:
        spec = m if m in BUILTIN_MAPS else str(_data_dir() / m)
        for mode in args.modes:
            for seed in range(args.seeds):
                jobs.append(
                    executor.Job(
                        (m, mode, seed),
                        play,
                        (spec, mode, seed, args.max_time),
                        f"{_short(m)} {mode} seed {seed}",
                    )
                )
    outcomes = list(executor.run_all(jobs, config).values())
    rows = [o.value for o in outcomes if o.ok]
    for o in outcomes:
        if not o.ok:
            print(f"error in {o.key}: {o.error}", file=sys.stderr)
    if not rows:
        return 1
    groups: dict[tuple[str, str], list[Row]] = {}
    for r in rows:
        groups.setdefault((r["map"], r["mode"]), []).append(r)
    table = [summarise(v, args.max_time) for _, v in sorted(groups.items())]
    _write_csv(
        args.out / "unknown_starts_games.csv", sorted(rows, key=lambda r: (r["map"], r["mode"], r["seed"]))
    )
    _write_csv(args.out / "unknown_starts.csv", table)
    _plot(args.out / "unknown_starts.png", groups, args.max_time)
    for t in table:
        print(", ".join(f"{k}={v}" for k, v in t.items()))
    return 0 if all(o.ok for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
