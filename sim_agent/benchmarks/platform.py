"""Platform benchmark: ``python -m sim_agent.benchmarks.platform``.

Measures the default game (2 pursuers, 1 evader, built-in corridor map, blank maps, SLAM) in CPU
time, which a loaded machine does not inflate (wall time is printed beside it):
  * **speed**: after a warm-up game, lock-step games on ``--seeds`` seeds with ground-truth poses
    and with SLAM: real-time factor (simulated s per CPU s of the whole process: world and
    agents on one core) and the CPU time of the pursuers' ticks, p50 / p99 / max;
  * **scaling**: fixed-length exploration games (no evader, ``--scaling-time`` simulated s) with
    2, 3, 4, 6 and 8 pursuers on corridor and Willow: CPU ms per simulated second per pursuer,
    the world's, the pursuers' tick p99, and team traffic per pursuer (map messages and all
    messages, kbit/s of encoded payload);
  * **startup**: import time of ``agent.cli`` (``--help``) and of ``agent.robot`` (a robot's
    start) in fresh interpreters;
  * **latency**: one-way message latency between two agent processes over Zenoh on loopback;
  * **memory**: peak RSS of one agent process in a multi-process game, without Rerun;
  * **capture**: capture rate and times over N seeds (lock-step, on both cores).
With ``--out DIR`` the speed and scaling rows go to ``platform_speed.csv`` and
``platform_scaling.csv`` (``--label`` names the checkout measured), and ``--merge DIR...``
prints one side-by-side table and draws ``platform_scaling.png`` from several labelled runs,
e.g. an older checkout measured by this file: ``PYTHONPATH=<old clone> python
sim_agent/benchmarks/platform.py --label before --out A``.
Targets (issue 13): lock-step >= 50x with SLAM and >= 150x with truth; pursuer tick p99 <=
10 ms CPU; CPU per pursuer grows <= 10 % from 2 to 8 pursuers on Willow; map traffic <= 30
kbit/s per pursuer at 8; RSS <= 250 MB; ``import agent.cli`` < 0.3 s.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import socket
import statistics
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from agent.config import load_config
from sim_agent.benchmarks import platform_runs as runs
from sim_agent.run.lockstep import LockstepGame

PING = """
import sys, time, zenoh
from agent.transport.session import make_zenoh_config
from agent.transport.zenoh_bus import ZenohBus
from agent.protocol.messages import RobotState
from agent.types import Role, RobotId
conf = make_zenoh_config(connect=[sys.argv[1]], listen=["tcp/127.0.0.1:0"], no_multicast_scouting=True)
s = zenoh.open(conf)
bus = ZenohBus(s, "bench", RobotId(Role.PURSUER, 2))
end = time.monotonic() + float(sys.argv[2])
while time.monotonic() < end:
    for m in bus.drain().messages:
        if isinstance(m, RobotState):
            bus.publish(RobotState(bus.me, m.stamp_s, m.pose, 0.0, 0.0, "search"))
    time.sleep(0.0002)
bus.close()
"""


def _game(seed: int, max_time_s: float = 300.0) -> dict[str, object]:
    """One default game for the capture statistics (ground-truth poses)."""
    cfg = load_config(None, sim={"seed": seed}, game={"max_time_s": max_time_s})
    return asdict(LockstepGame(cfg, localization="truth").run())


Row = dict[str, Any]


def speed(seeds: int, label: str) -> list[Row]:
    """Lock-step speed and the pursuers' tick CPU with truth and with SLAM (after a warm-up)."""
    runs.play(100, localization="slam", max_time_s=20.0)  # warm-up: imports, caches, allocator
    rows: list[Row] = []
    for loc in ("truth", "slam"):
        for seed in range(seeds):
            t0 = time.perf_counter()
            m = runs.play(seed, localization=loc)
            wall = time.perf_counter() - t0
            ticks = m.ticks_ms()
            rows.append(
                {
                    "label": label,
                    "localization": loc,
                    "seed": seed,
                    "sim_s": round(m.sim_s, 1),
                    "cpu_s": round(m.cpu_s, 3),
                    "wall_s": round(wall, 3),
                    "rtf_cpu": round(m.sim_s / m.cpu_s, 2),
                    "tick_p50_ms": round(float(np.percentile(ticks, 50)), 3),
                    "tick_p99_ms": round(float(np.percentile(ticks, 99)), 3),
                    "tick_max_ms": round(float(ticks.max()), 3),
                    "captured": m.captured,
                }
            )
            r = rows[-1]
            print(
                f"  {loc:5s} seed {seed}: {r['sim_s']:6.1f} sim s in {r['cpu_s']:6.2f} CPU s "
                f"({r['wall_s']:.2f} wall) -> {r['rtf_cpu']:6.1f}x; "
                f"pursuer tick p50 {r['tick_p50_ms']:.2f} ms, "
                f"p99 {r['tick_p99_ms']:.2f} ms, max {r['tick_max_ms']:.1f} ms",
                file=sys.stderr,
            )
    _print_speed(rows)
    return rows


def _print_speed(rows: list[Row]) -> None:
    """Median and range over seeds of the real-time factor and the tick p99, per checkout and
    pose source (targets: >= 150x with truth, >= 50x with SLAM, p99 <= 10 ms)."""
    for key in sorted({(str(r["label"]), str(r["localization"])) for r in rows}):
        mine = [r for r in rows if (r["label"], r["localization"]) == key]
        rtf = [float(r["rtf_cpu"]) for r in mine]
        p99 = [float(r["tick_p99_ms"]) for r in mine]
        print(
            f"speed {key[0]:>8s} {key[1]:5s} ({len(mine)} seeds): real-time factor (CPU) median "
            f"{statistics.median(rtf):.1f}x [{min(rtf):.1f}, {max(rtf):.1f}]; "
            f"pursuer tick p99 median {statistics.median(p99):.2f} ms [{min(p99):.2f}, {max(p99):.2f}]"
        )


SCALING_TEAMS = (2, 3, 4, 6, 8)


def scaling(maps: list[str], teams: list[int], sim_s: float, label: str, localization: str) -> list[Row]:
    """CPU per pursuer per simulated second and traffic per pursuer by team size."""
    rows: list[Row] = []
    for name in maps:
        spec = runs.shared_map(name)
        for n in teams:
            t0 = time.perf_counter()
            m = runs.play(
                0, localization=localization, map_spec=spec, pursuers=n, max_time_s=sim_s, explore=True
            )
            cpu = m.agent_cpu_ms_per_sim_s()
            ps = m.pursuers()
            ticks = m.ticks_ms()
            row: Row = {
                "label": label,
                "map": name,
                "pursuers": n,
                "localization": localization,
                "sim_s": round(m.sim_s, 1),
                "cpu_ms_per_sim_s_per_pursuer": round(statistics.mean(cpu[r] for r in ps), 2),
                "cpu_ms_per_sim_s_max": round(max(cpu[r] for r in ps), 2),
                "world_cpu_ms_per_sim_s": round(m.world_cpu_ms_per_sim_s(), 2),
                "tick_p99_ms": round(float(np.percentile(ticks, 99)), 3),
                "map_kbit_s_per_pursuer": round(statistics.mean(m.kbit_s(r, runs.MAP_KINDS) for r in ps), 2),
                "all_kbit_s_per_pursuer": round(
                    statistics.mean(m.kbit_s(r, tuple(m.sent_bytes.get(r, {}))) for r in ps), 2
                ),
                "wall_s": round(time.perf_counter() - t0, 1),
            }
            rows.append(row)
            print(
                f"  {name} x{n}: {row['cpu_ms_per_sim_s_per_pursuer']:.1f} CPU ms per sim s per pursuer "
                f"(max {row['cpu_ms_per_sim_s_max']:.1f}), "
                f"world {row['world_cpu_ms_per_sim_s']:.1f}; tick p99 "
                f"{row['tick_p99_ms']:.2f} ms; map {row['map_kbit_s_per_pursuer']:.1f} kbit/s per pursuer "
                f"(all {row['all_kbit_s_per_pursuer']:.1f}); {row['wall_s']:.0f} s wall",
                file=sys.stderr,
            )
    _print_scaling(rows)
    return rows


def _print_scaling(rows: list[Row]) -> None:
    print("scaling (CPU ms per simulated s per pursuer | tick p99 ms | map kbit/s per pursuer):")
    for key in sorted({(r["label"], r["map"]) for r in rows}):
        mine = sorted((r for r in rows if (r["label"], r["map"]) == key), key=lambda r: int(r["pursuers"]))
        cells = "  ".join(
            f"{r['pursuers']}: {float(r['cpu_ms_per_sim_s_per_pursuer']):.0f} | "
            f"{float(r['tick_p99_ms']):.1f} | "
            f"{float(r['map_kbit_s_per_pursuer']):.1f}"
            for r in mine
        )
        first, last = (
            float(mine[0]["cpu_ms_per_sim_s_per_pursuer"]),
            float(mine[-1]["cpu_ms_per_sim_s_per_pursuer"]),
        )
        span = f"{mine[0]['pursuers']}->{mine[-1]['pursuers']}"
        growth = f"; per-pursuer CPU {span}: {100 * (last / first - 1):+.0f} %"
        print(f"  {key[0]:>8s} {key[1]:>9s}  {cells}{growth if len(mine) > 1 else ''}")


def startup() -> None:
    """Import time in fresh interpreters, best of 5 (what --help and a robot's start wait for)."""
    for module in ("agent.cli", "agent.robot"):
        best = math.inf
        for _ in range(5):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-c", f"import {module}"], check=True)
            best = min(best, time.perf_counter() - t0)
        target = " (target < 0.3 s)" if module == "agent.cli" else ""
        print(f"start-up: python -c 'import {module}' {best:.3f} s wall, best of 5{target}")


def message_latency(n: int) -> None:
    import zenoh

    from agent.protocol.messages import RobotState
    from agent.transport.session import make_zenoh_config
    from agent.transport.zenoh_bus import ZenohBus
    from agent.types import Pose2, RobotId, Role

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    session = zenoh.open(make_zenoh_config(listen=[ep], no_multicast_scouting=True))
    bus = ZenohBus(session, "bench", RobotId(Role.PURSUER, 1))
    child = subprocess.Popen([sys.executable, "-c", PING, ep, str(30 + n * 0.01)])
    rtts: list[float] = []
    try:
        t_wait = time.monotonic() + 20
        while time.monotonic() < t_wait:  # wait until the peer echoes
            bus.publish(RobotState(bus.me, -1.0, Pose2(0, 0, 0), 0, 0, "search"))
            time.sleep(0.05)
            if bus.drain().messages:
                break
        for k in range(n):
            t0 = time.perf_counter()
            bus.publish(RobotState(bus.me, float(k), Pose2(0, 0, 0), 0, 0, "search"))
            deadline = t0 + 1.0
            done = False
            while not done and time.perf_counter() < deadline:
                done = any(m.stamp_s == float(k) for m in bus.drain().messages)
                if not done:
                    time.sleep(0.00005)
            if done:
                rtts.append(time.perf_counter() - t0)
    finally:
        child.terminate()
        child.wait(timeout=10)
        bus.close()
    one_way = np.asarray(rtts) / 2 * 1e3
    print(
        f"message latency between two agent processes (state message, loopback, {len(rtts)}/{n} echoed): "
        f"one-way median {np.median(one_way):.3f} ms, p99 {np.percentile(one_way, 99):.3f} ms"
    )


def agent_memory(max_time_s: float) -> None:
    """Peak RSS (VmHWM) of each process of a short multi-process game, no Rerun."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ep = f"tcp/127.0.0.1:{port}"
    cli = [sys.executable, "-m", "agent.cli"]
    common = [
        "--sim",
        "--game",
        f"mem{os.getpid()}",
        "--seed",
        "1",
        "--speed",
        "4",
        "--max-time",
        str(max_time_s),
        "--no-multicast-scouting",
    ]
    procs = {"world": subprocess.Popen([*cli, *common, "--world-only", "--listen", ep])}
    for role, n in (("pursuer", 1), ("pursuer", 2), ("evader", 0)):
        procs[f"{role}/{n}"] = subprocess.Popen(
            [*cli, *common, "--role", role, "--id", str(n), "--connect", ep, "--listen", "tcp/127.0.0.1:0"]
        )
    peak: dict[str, int] = {k: 0 for k in procs}
    deadline = time.monotonic() + max_time_s / 4 + 120
    while any(p.poll() is None for p in procs.values()) and time.monotonic() < deadline:
        for k, p in procs.items():
            try:
                for line in Path(f"/proc/{p.pid}/status").read_text().splitlines():
                    if line.startswith("VmHWM:"):
                        peak[k] = max(peak[k], int(line.split()[1]))
            except OSError:
                pass
        time.sleep(0.2)
    for p in procs.values():
        if p.poll() is None:
            p.terminate()
        p.wait(timeout=10)
    agents = {k: v for k, v in peak.items() if k != "world"}
    print(
        "peak RSS of one agent process (no Rerun): "
        + ", ".join(f"{k} {v / 1024:.0f} MB" for k, v in agents.items())
        + f"; world {peak['world'] / 1024:.0f} MB (target <= 250 MB per agent)"
    )


def capture_stats(seeds: int, workers: int) -> None:
    t0 = time.perf_counter()
    results: list[dict[str, object]] = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for k, r in enumerate(pool.map(_game, range(seeds))):
            results.append(r)
            print(f"\r  games {k + 1}/{seeds}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    caught = [r for r in results if r["captured"]]
    times = sorted(float(r["capture_time_s"]) for r in caught)  # type: ignore[arg-type]
    rr = sum(int(r["robot_robot_collisions"]) for r in results)  # type: ignore[call-overload]
    rw = sum(int(r["robot_wall_collisions"]) for r in results)  # type: ignore[call-overload]
    sep = min(float(r["min_pursuer_separation_m"]) for r in results)  # type: ignore[arg-type]
    print(
        f"default game over {seeds} seeds (0..{seeds - 1}): capture rate {len(caught)}/{seeds} "
        f"= {len(caught) / seeds:.0%} within 300 s; capture time median "
        f"{statistics.median(times) if times else float('nan'):.1f} s, mean "
        f"{statistics.mean(times) if times else float('nan'):.1f} s; robot-robot collisions {rr}, "
        f"robot-wall stalls {rw}, closest pursuers {sep:.2f} m ({time.perf_counter() - t0:.0f} s wall)"
    )
    if caught:
        print("  capture times: " + ", ".join(f"{t:.0f}" for t in times))


def _write(path: Path, rows: list[Row]) -> None:
    if not rows:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {path}", file=sys.stderr)


def _read(path: Path) -> list[Row]:
    with path.open() as f:
        return list(csv.DictReader(f))


def merge(dirs: list[Path], out: Path) -> None:
    """One side-by-side table and plot from several labelled runs."""
    speed_rows = [
        r for d in dirs if (d / "platform_speed.csv").exists() for r in _read(d / "platform_speed.csv")
    ]
    scale_rows = [
        r for d in dirs if (d / "platform_scaling.csv").exists() for r in _read(d / "platform_scaling.csv")
    ]
    _print_speed(speed_rows)
    _write(out / "platform_speed.csv", speed_rows)
    if scale_rows:
        _print_scaling(scale_rows)
        _write(out / "platform_scaling.csv", scale_rows)
        _plot(out / "platform_scaling.png", scale_rows)


def _plot(path: Path, rows: list[Row]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for key in sorted({(r["label"], r["map"]) for r in rows}):
        mine = sorted((r for r in rows if (r["label"], r["map"]) == key), key=lambda r: int(r["pursuers"]))
        n = [int(r["pursuers"]) for r in mine]
        style = "--" if key[0].startswith("before") else "-"
        for ax, col in zip(
            axes, ("cpu_ms_per_sim_s_per_pursuer", "tick_p99_ms", "map_kbit_s_per_pursuer"), strict=True
        ):
            ax.plot(n, [float(r[col]) for r in mine], style, marker="o", label=f"{key[1]} ({key[0]})")
    axes[0].set_ylabel("CPU ms per simulated s, per pursuer")
    axes[1].set_ylabel("pursuer tick CPU p99 (ms)")
    axes[1].axhline(10.0, color="grey", lw=0.8, ls=":")
    axes[2].set_ylabel("map traffic per pursuer (kbit/s)")
    axes[2].axhline(30.0, color="grey", lw=0.8, ls=":")
    for ax in axes:
        ax.set_xlabel("pursuers")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Team scaling: exploration games, SLAM, lock-step (one core)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}", file=sys.stderr)


PARTS = ("speed", "scaling", "startup", "latency", "memory", "capture")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sim_agent.benchmarks.platform",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seeds", type=int, default=3, help="seeds of the speed games (default 3)")
    p.add_argument(
        "--capture-seeds", type=int, default=20, help="games for the capture statistics (default 20)"
    )
    p.add_argument(
        "--workers", type=int, default=os.cpu_count() or 2, help="parallel games for the capture part"
    )
    p.add_argument("--messages", type=int, default=500, help="round trips for the latency figure")
    p.add_argument(
        "--scaling-maps", nargs="+", default=["corridor", "willow"], help="maps of the scaling table"
    )
    p.add_argument("--scaling-teams", nargs="+", type=int, default=list(SCALING_TEAMS), help="team sizes")
    p.add_argument(
        "--scaling-time", type=float, default=60.0, help="simulated s per scaling game (default 60)"
    )
    p.add_argument("--scaling-localization", default="slam", choices=["slam", "truth"])
    p.add_argument("--only", nargs="+", choices=PARTS, help="run only these parts")
    p.add_argument(
        "--skip", action="append", default=[], choices=PARTS, help="leave out one part (repeatable)"
    )
    p.add_argument("--label", default="this checkout", help="names the measured checkout in the CSV")
    p.add_argument("--out", type=Path, help="write platform_speed.csv and platform_scaling.csv here")
    p.add_argument(
        "--merge", type=Path, nargs="+", metavar="DIR", help="merge earlier --out folders into --out"
    )
    args = p.parse_args(argv)
    if args.merge:
        merge(args.merge, args.out or Path("."))
        return 0
    parts = [x for x in (args.only or PARTS) if x not in args.skip]
    if "speed" in parts:
        rows = speed(args.seeds, args.label)
        if args.out:
            _write(args.out / "platform_speed.csv", rows)
    if "scaling" in parts:
        rows = scaling(
            args.scaling_maps, args.scaling_teams, args.scaling_time, args.label, args.scaling_localization
        )
        if args.out:
            _write(args.out / "platform_scaling.csv", rows)
            _plot(args.out / "platform_scaling.png", rows)
    if "startup" in parts:
        startup()
    if "latency" in parts:
        message_latency(args.messages)
    if "memory" in parts:
        agent_memory(60.0)
    if "capture" in parts:
        capture_stats(args.capture_seeds, args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
