"""``pe-agent team``: a whole team of robot-mode agents on one MobileSim world.

    MobileSim -m MAP -r p2dx:r1 -r p2dx:r2 -r p2dx:r3         (robots on 8101, 8102, 8103)
    pe-agent team --mobilesim 127.0.0.1:8101 --pursuers 2 --evaders 1 --map MAP --seed 3

MobileSim serves its robots on consecutive ports and starts each 1 m from the previous one.
The launcher first puts them at the game's seeded start poses with MobileSim's SIM_SET_POSE
(pursuers at the map's ``RobotHome`` cairns ``pursuer<N>`` or in a seeded cluster, the evader at
a seeded point far from them: the simulator's own sampling, ``sim_agent.world.scenario``) and
checks each by SIMSTAT. Then it starts one robot-mode agent process per robot, exactly as on
the robots (``python -m agent.cli --role ... --base socket://HOST:PORT --laser mobilesim``) plus
the stand-in camera (``--camera mobilesim``), each told its start pose in a small config file,
all over Zenoh on loopback (this process listens, the agents connect to it; multicast scouting
off). It waits for the team's GameOver, stops every agent (SIGINT by PID: each stops its robot
and writes its ``--result-json``), and prints a summary with the simulator's truth beside the
agents' view. Ctrl-C stops every robot. Exit codes: 0 capture, 1 no capture (time-out), 2 error.
Port N+i is robot i of the team: pursuers 1..P first, then the evader (``pe-agent emulate
--robots`` names its robots in that order).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agent.types import Pose2, RobotId, Role

START_TIMEOUT_S = 20.0  # a MobileSim handshake takes 0.4 s; a loaded machine, a retry or two
PLACE_TOLERANCE_M = 0.05  # SIMSTAT reports whole mm; a teleport lands exactly
# a capture counts when the truth puts the pursuer within r_s plus this, as the simulator's
# referee judges (sim_agent.world.referee.CAPTURE_TOLERANCE_M): the pursuer decides on its own
# estimates, a few cm off the truth, and the evader moves on for a tick before it hears
CAPTURE_TOLERANCE_M = 0.1
GRACE_S = 1.0  # after GameOver, so every agent has heard it before it is stopped


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pe-agent team",
        description=(
            "Play a whole game on one MobileSim (or AMRISim, or 'pe-agent emulate --robots N') world: "
            "place the robots at the game's seeded starts with SIM_SET_POSE, start one robot-mode agent "
            "per robot (P2OS driver, MobileSim laser, the stand-in camera, Zenoh on loopback), wait for "
            "the end, print a summary. Ctrl-C stops every robot."
        ),
        epilog="Exit codes: 0 capture, 1 no capture, 2 error.",
    )
    p.add_argument(
        "--mobilesim",
        default="127.0.0.1:8101",
        metavar="HOST:PORT",
        help="the first robot's port (default 127.0.0.1:8101); robot i is on PORT+i",
    )
    p.add_argument("--pursuers", type=int, default=2, help="pursuers (default 2): the first ports")
    p.add_argument(
        "--evaders", type=int, default=1, choices=[1], help="evaders (1): the port after the pursuers"
    )
    p.add_argument(
        "--map",
        required=True,
        help="the map MobileSim was started with (ARIA .map, or a built-in name for the emulator): "
        "start poses, and the evader's map of its building",
    )
    p.add_argument(
        "--pursuer-prior",
        action="store_true",
        help="give the pursuers the map too (default: they start blank and map, as in the paper)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the start poses and the agents (default 0)")
    p.add_argument(
        "--max-time", type=float, default=300.0, help="the game's time limit in seconds (default 300)"
    )
    p.add_argument(
        "--localization",
        choices=["slam", "odometry", "truth"],
        default="slam",
        help="the agents' pose source (default slam; truth: MobileSim's SIMSTAT, for comparisons)",
    )
    p.add_argument("--game", help="game id (default: one per launch)")
    p.add_argument("--result-dir", type=Path, help="write each agent's result (ROLEN.json) and log here")
    p.add_argument("--no-place", action="store_true", help="leave the robots where MobileSim put them")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more agent log output")
    return p


def parse_hostport(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or a bare port on 127.0.0.1); raises ValueError."""
    host, _, port = text.strip().rpartition(":")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--mobilesim: expected HOST:PORT, got {text!r}")
    return host or "127.0.0.1", int(port)


def team_of(pursuers: int, evaders: int) -> list[RobotId]:
    """The robots in port order: pursuers 1..P, then evaders 0..E-1."""
    return [RobotId(Role.PURSUER, i) for i in range(1, pursuers + 1)] + [
        RobotId(Role.EVADER, i) for i in range(evaders)
    ]


def game_starts(map_spec: str, robots: list[RobotId], seed: int) -> dict[RobotId, Pose2]:
    """The seeded start poses of the game, as the simulator samples them (world frame)."""
    import numpy as np

    from agent.config import load_config
    from agent.maps.loader import load_map

    try:  # the simulator's sampling; sim_agent sits above agent, so only ever lazily
        from sim_agent.world import scenario
    except ImportError as e:  # pragma: no cover - the package ships both
        raise RuntimeError("pe-agent team needs the sim_agent package for the start poses") from e
    config = load_config(None)
    grid = load_map(map_spec, config.sim.map_resolution_m)
    return scenario.start_poses(grid, robots, np.random.default_rng(seed), config.robot.radius_m)


def place(url: str, pose: Pose2, timeout_s: float = START_TIMEOUT_S) -> Pose2:
    """Teleport the robot on ``url`` to ``pose`` with SIM_SET_POSE and return SIMSTAT's truth
    once it agrees (the connection is closed again: one client per MobileSim port)."""
    from agent.drivers.p2os import P2osBase
    from agent.errors import DriverError

    deadline = time.monotonic() + timeout_s
    while True:  # MobileSim may not have re-bound the port of a client that just left
        try:
            base = P2osBase.open(url, sim_truth=True)
            break
        except DriverError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)
    try:
        base.sim_set_pose(pose)
        truth: Pose2 | None = None
        while time.monotonic() < deadline:
            truth = base.truth()
            if truth is not None and truth.distance_to(pose) <= PLACE_TOLERANCE_M:
                return truth
            time.sleep(0.05)
        raise RuntimeError(
            f"{url}: SIM_SET_POSE to {_fmt(pose)} not confirmed (SIMSTAT {truth and _fmt(truth)})"
        )
    finally:
        base.close()


def _fmt(p: Pose2) -> str:
    return f"({p.x_m:.2f}, {p.y_m:.2f}, {math.degrees(p.theta_rad):.0f} deg)"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_config(pose: Pose2) -> str:
    """An agent's config file: its start pose in the team frame (MobileSim's world frame)."""
    return (
        "[robot]\n"
        f"start_x_m = {pose.x_m!r}\nstart_y_m = {pose.y_m!r}\n"
        f"start_theta_deg = {math.degrees(pose.theta_rad)!r}\n"
    )


def agent_command(
    args: argparse.Namespace, rid: RobotId, url: str, game: str, config: Path, result: Path, seed_ep: str
) -> list[str]:
    """The robot-mode command line of one agent (what a robot's systemd unit runs, plus the
    stand-in camera and the result file)."""
    cmd = [
        sys.executable,
        "-m",
        "agent.cli",
        "--role",
        rid.role.value,
        "--id",
        str(rid.number),
        "--base",
        url,
        "--laser",
        "mobilesim",
        "--camera",
        "mobilesim",
        "--config",
        str(config),
        "--game",
        game,
        "--seed",
        str(args.seed),
        "--max-time",
        repr(args.max_time),
        "--localization",
        args.localization,
        "--result-json",
        str(result),
        "--no-multicast-scouting",
        "--connect",
        seed_ep,
        "--listen",
        "tcp/127.0.0.1:0",
    ]
    if rid.role is Role.EVADER or args.pursuer_prior:
        cmd += ["--prior-map", args.map]
    return cmd + ["-v"] * args.verbose


def summary(results: dict[RobotId, dict[str, Any]], r_s: float) -> tuple[str, bool]:
    """The game as the agents saw it, with the simulator's truth: (text, captured and the
    capturing pursuer within r_s (+ ``CAPTURE_TOLERANCE_M``) of the evader by SIMSTAT)."""
    lines = []
    ends = [r for r in results.values() if r.get("reason")]
    captured_by = next((r["captured_by"] for r in ends if r.get("captured")), None)
    truth_d: float | None = None
    if captured_by is not None:
        by = next((r for r in results.values() if r["robot"] == captured_by), None)
        ev = next((r for r in results.values() if r["robot"].startswith("evader")), None)
        both = (
            by is not None
            and ev is not None
            and by.get("truth_at_game_over")
            and ev.get("truth_at_game_over")
        )
        key = "truth_at_game_over" if both else "truth"
        if by and ev and by.get(key) and ev.get(key):
            truth_d = math.hypot(by[key]["x_m"] - ev[key]["x_m"], by[key]["y_m"] - ev[key]["y_m"])
        when = next((r["game_over_s"] for r in ends if r.get("captured")), None)
        lines.append(
            f"CAPTURED by {captured_by} at t={when} s; SIMSTAT distance "
            + (f"{truth_d:.2f} m (r_s {r_s} m)" if truth_d is not None else "unknown")
        )
    else:
        reasons = sorted({str(r.get("reason")) for r in results.values()})
        lines.append(f"not captured ({', '.join(reasons)})")
    for rid in sorted(results, key=lambda r: (r.role is Role.EVADER, r.number)):
        r = results[rid]
        lines.append(
            f"  {r['robot']}: path {r.get('path_length_m')} m (true {r.get('true_path_length_m')} m), "
            f"estimate {r.get('pose')} vs SIMSTAT {r.get('truth')} ({r.get('pose_error_m')} m off)"
        )
    ok = captured_by is not None and truth_d is not None and truth_d <= r_s + CAPTURE_TOLERANCE_M
    return "\n".join(lines), ok


def _stop_children(procs: dict[RobotId, subprocess.Popen[bytes]], grace_s: float = 15.0) -> None:
    """SIGINT every child still running (each stops its robot), then SIGTERM, then SIGKILL, by PID."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + grace_s
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for p in procs.values():
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.send_signal(sig)
        deadline = time.monotonic() + 3.0
    for p in procs.values():
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.wait(timeout=3.0)


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    try:
        host, port = parse_hostport(args.mobilesim)
    except ValueError as e:
        p.error(str(e))
    if args.pursuers < 1:
        p.error("--pursuers must be at least 1")
    if args.max_time <= 0:
        p.error("--max-time must be positive")
    robots = team_of(args.pursuers, args.evaders)
    urls = {rid: f"socket://{host}:{port + i}" for i, rid in enumerate(robots)}
    game = args.game or f"ms{os.getpid()}{uuid.uuid4().hex[:6]}"
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda _n, _f: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    scratch = tempfile.TemporaryDirectory(prefix="pe-team-")
    out_dir = args.result_dir or Path(scratch.name)
    out_dir.mkdir(parents=True, exist_ok=True)
    procs: dict[RobotId, subprocess.Popen[bytes]] = {}
    try:
        try:
            starts = game_starts(args.map, robots, args.seed)
        except (OSError, ValueError, RuntimeError) as e:
            print(f"pe-agent team: error: --map {args.map}: {e}", file=sys.stderr)
            return 2
        if not args.no_place:
            for rid in robots:
                try:
                    truth = place(urls[rid], starts[rid])
                except Exception as e:
                    print(f"pe-agent team: error: placing {rid} on {urls[rid]}: {e}", file=sys.stderr)
                    return 2
                print(f"{rid} placed at {_fmt(truth)} (SIMSTAT) on {urls[rid]}", flush=True)
        if stop.is_set():
            print("pe-agent team: interrupted before the game", file=sys.stderr)
            return 2
        return _play(args, robots, urls, starts, game, out_dir, procs, stop)
    finally:
        _stop_children(procs)
        for s, h in previous.items():
            signal.signal(s, h)
        scratch.cleanup()


def _play(
    args: argparse.Namespace,
    robots: list[RobotId],
    urls: dict[RobotId, str],
    starts: dict[RobotId, Pose2],
    game: str,
    out_dir: Path,
    procs: dict[RobotId, subprocess.Popen[bytes]],
    stop: threading.Event,
) -> int:
    from agent.config import load_config
    from agent.protocol import keys
    from agent.protocol import messages as wire
    from agent.protocol.messages import GameOver
    from agent.transport.session import ZenohFlags, open_session

    seed_ep = f"tcp/127.0.0.1:{_free_port()}"
    session = open_session(None, ZenohFlags(listen=(seed_ep,), no_multicast_scouting=True))
    over: list[GameOver] = []
    ended = threading.Event()

    def on_event(sample: Any) -> None:
        try:
            msg = wire.decode(sample.payload.to_bytes(), game)
        except Exception:
            return
        if isinstance(msg, GameOver):
            over.append(msg)
            ended.set()

    sub = session.declare_subscriber(keys.events(game), on_event)
    logs = []
    try:
        for rid in robots:
            name = f"{rid.role.value}{rid.number}"
            cfg = out_dir / f"{name}.toml"
            cfg.write_text(start_config(starts[rid]))
            log = (out_dir / f"{name}.log").open("wb")
            logs.append(log)
            cmd = agent_command(args, rid, urls[rid], game, cfg, out_dir / f"{name}.json", seed_ep)
            procs[rid] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        print(f"pe-agent team: game {game}: {len(robots)} agents on {seed_ep}", flush=True)
        deadline = time.monotonic() + args.max_time + 60.0  # starting agents, then the game
        while not ended.is_set() and not stop.is_set() and time.monotonic() < deadline:
            ended.wait(0.5)
            dead = [rid for rid, pr in procs.items() if pr.poll() is not None]
            if dead:
                print(
                    f"pe-agent team: error: {', '.join(map(str, dead))} stopped (see its log)",
                    file=sys.stderr,
                )
                return 2
        if ended.is_set():
            time.sleep(GRACE_S)
            first = over[0]
            print(
                f"game over: {first.reason}" + (f" by {first.captured_by}" if first.captured_by else ""),
                flush=True,
            )
        elif stop.is_set():
            print("pe-agent team: interrupted; stopping every robot", file=sys.stderr)
        else:
            print("pe-agent team: no end of the game in time; stopping every robot", file=sys.stderr)
        _stop_children(procs)
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped
        session.close()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped
        for f in logs:
            f.close()
    results: dict[RobotId, dict[str, Any]] = {}
    for rid in robots:
        path = out_dir / f"{rid.role.value}{rid.number}.json"
        if path.is_file():
            results[rid] = json.loads(path.read_text())
    if not results:
        print("pe-agent team: error: no agent wrote a result", file=sys.stderr)
        return 2
    text, ok = summary(results, load_config(None).game.capture_radius_m)
    print(text, flush=True)
    if stop.is_set() and not ended.is_set():
        return 2
    return 0 if ok else 1
