"""Platform benchmark: ``python -m sim_agent.benchmarks.platform``.

Prints, for the default game (2 pursuers, 1 evader, built-in corridor map, blank maps; the
step time also with the map given in advance):
  * lock-step real-time factor (simulated s per wall s, one process, one core) and agent step
    time, median and p99 (the pure core only, over the last ``agent.runtime.STEP_WINDOW`` ticks
    of every agent: all of them in this game) and max (every tick), with ground-truth poses (the
    coordination alone) and with every robot running SLAM;
  * one-way message latency between two agent processes over Zenoh on loopback;
  * peak RSS of one agent process in a multi-process game, without Rerun;
  * capture rate and median capture time over N seeds (lock-step, on both cores).
Targets: real-time factor >= 50, step p99 <= 10 ms on a given map and <= 20 ms on a map being
built (issue 12: the planning graph and belief cells are rebuilt as it grows), RSS <= 250 MB.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

from agent.config import load_config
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


def _game(
    seed: int, max_time_s: float = 300.0, localization: str = "truth", prior_map: str | None = None
) -> dict[str, object]:
    cfg = load_config(None, sim={"seed": seed}, game={"max_time_s": max_time_s, "prior_map": prior_map})
    game = LockstepGame(cfg, localization=localization)
    t0 = time.perf_counter()
    result = asdict(game.run())
    result["wall_s"] = time.perf_counter() - t0
    times = [r.step_times for r in game.runners.values()]
    result["steps_s"] = [t for st in times for t in st.recent_s]
    result["steps_count"] = sum(st.count for st in times)
    result["steps_max_s"] = max((st.max_s for st in times), default=0.0)
    return result


def lockstep_speed(seed: int, localization: str, prior_map: str | None = None) -> None:
    r = _game(seed, localization=localization, prior_map=prior_map)
    steps = np.asarray(r["steps_s"]) * 1e3
    max_ms = float(r["steps_max_s"]) * 1e3  # type: ignore[arg-type]
    rtf = float(r["sim_time_s"]) / float(r["wall_s"])  # type: ignore[arg-type]
    print(
        f"lock-step default game (seed {seed}, localization {localization}, "
        f"{'prior map ' + prior_map if prior_map else 'blank maps'}): {r['sim_time_s']:.1f} sim s "
        f"in {r['wall_s']:.2f} wall s -> real-time factor {rtf:.1f}x"
        + (" (target >= 50x)" if localization == "truth" else "")
    )
    print(
        f"  agent step time over {r['steps_count']} ticks: median {np.median(steps):.3f} ms, "
        f"p99 {np.percentile(steps, 99):.3f} ms, max {max_ms:.2f} ms "
        f"(target p99 <= {'10' if prior_map else '20'} ms)"
    )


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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sim_agent.benchmarks.platform",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seeds", type=int, default=20, help="games for the capture statistics (default 20)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 2, help="parallel lock-step games")
    p.add_argument("--messages", type=int, default=500, help="round trips for the latency figure")
    p.add_argument(
        "--skip",
        action="append",
        default=[],
        choices=["speed", "latency", "memory", "capture"],
        help="leave out one part (repeatable)",
    )
    args = p.parse_args(argv)
    if "speed" not in args.skip:
        lockstep_speed(1, "truth")  # the platform's figure: coordination without estimation
        lockstep_speed(1, "truth", "corridor")  # the same game on a map given in advance
        lockstep_speed(1, "slam")  # every robot running SLAM (the default pose source)
    if "latency" not in args.skip:
        message_latency(args.messages)
    if "memory" not in args.skip:
        agent_memory(60.0)
    if "capture" not in args.skip:
        capture_stats(args.seeds, args.workers)
    return 0


if __name__ == "__main__":
    sys.exit(main())
