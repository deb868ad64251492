"""Recovery when a robot cannot make progress (issue 17): ``python -m sim_agent.benchmarks.no_progress``.

Seeded lock-step games, one row per game (appended to ``--out``, a CSV):

* ``kill``: the default game (``--prior`` gives the pursuers the corridor map), pursuer 1 killed
  at ``--kill-at`` s (21 s: the seed-4 deadlock of issue 17); its body stays where it stopped;
* ``amroffice``: AMROffice with the prior map, SLAM, the camera detector and the JPDAF, no
  people (the issue-14 cell of :mod:`sim_agent.benchmarks.bench_tracking`);
* ``default``: the default game.

Per game: capture, capture time, the seconds a live pursuer spent stalled (true speed below
0.02 m/s while the game ran: waiting, turning on the spot, pushing into a wall) and the CPU
time (``time.process_time``) of the game.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path

from agent.config import load_config
from agent.types import RobotId, Role
from sim_agent.benchmarks.blank_maps import resolve_maps
from sim_agent.run.lockstep import LockstepGame

STALL_MPS = 0.02  # a pursuer slower than this (true speed) is not making progress
FIELDS = ("label", "scenario", "seed", "localization", "prior", "captured", "capture_time_s", "reason",
          "stalled_s", "cpu_s")


def play(scenario: str, seed: int, localization: str, prior: bool, kill_at_s: float,
         max_time_s: float) -> dict[str, object]:
    """One game of ``scenario``; the row's fields but the label."""
    game: dict[str, object] = {"max_time_s": max_time_s}
    sim: dict[str, object] = {"seed": seed}
    if scenario == "amroffice":
        ((_, spec),) = resolve_maps(["aria/AMROffice.map"])
        sim |= {"pursuers": 2, "people": 0, "detector": "camera"}
        game |= {"map": spec, "prior_map": spec, "tracking": True, "evader_sensing": "laser"}
    elif prior:
        game["prior_map"] = "corridor"
    cfg = load_config(None, sim=sim, game=game)
    c0 = time.process_time()
    g = LockstepGame(cfg, localization=localization)
    victim = RobotId(Role.PURSUER, 1)
    stalled_s, killed = 0.0, scenario != "kill"
    while True:
        over = g.referee.over is not None
        if not killed and g.world.time_s >= kill_at_s - 1e-9:
            g.kill(victim)
            killed = True
        g.cycle()
        for rid, r in g.world.robots.items():
            if rid.role is Role.PURSUER and rid in g.runners and abs(r.v_mps) < STALL_MPS:
                stalled_s += 0.1
        if over:
            break
    res = g.referee.result()
    t = res.capture_time_s
    return {"scenario": scenario, "seed": seed, "localization": localization,
            "prior": prior or scenario == "amroffice", "captured": res.captured,
            "capture_time_s": "" if t is None or math.isnan(t) else round(t, 1), "reason": res.reason,
            "stalled_s": round(stalled_s, 1), "cpu_s": round(time.process_time() - c0, 1)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_agent.benchmarks.no_progress", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", choices=("kill", "amroffice", "default"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--localization", choices=("truth", "slam", "odometry"), default="slam")
    p.add_argument("--prior", action="store_true", help="kill/default: the pursuers get the corridor map")
    p.add_argument("--kill-at", type=float, default=21.0, help="kill: pursuer 1 dies at this time (s)")
    p.add_argument("--max-time", type=float, default=300.0, help="game time-out (s)")
    p.add_argument("--label", default="", help="a name for the build measured (before, after)")
    p.add_argument("--out", type=Path, help="CSV to append the rows to")
    a = p.parse_args(argv)
    for seed in a.seeds:
        row = {"label": a.label, **play(a.scenario, seed, a.localization, a.prior, a.kill_at, a.max_time)}
        print(",".join(str(row[k]) for k in FIELDS), flush=True)
        if a.out is not None:
            new = not a.out.exists()
            with a.out.open("a", newline="") as f:
                w = csv.DictWriter(f, FIELDS)
                if new:
                    w.writeheader()
                w.writerow(row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
