"""The ``pe-agent --sim`` entry points: a whole game, the world alone, one agent, lock-step.

``run_game`` starts a world process and one agent process per robot (this same program with
``--world-only`` and ``--role/--id``), all over Zenoh on loopback with multicast scouting off:
the world listens on a free local port and everyone else connects to it. It shows the game's
progress from the world's status messages, prints a summary, and ends every child by PID.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any

import msgpack
import zenoh

from agent.config import Config
from agent.maps.loader import load_map
from agent.ports import Visualizer
from agent.protocol import keys
from agent.runtime import map_path_for, save_team_map
from agent.transport.session import ZenohFlags, open_session
from agent.types import RobotId, Role
from agent.viz.sink import RerunSink, open_recording
from sim_agent.run.lockstep import LockstepGame, Progress
from sim_agent.world import scenario
from sim_agent.world.referee import EXPLORED, GameResult

log = logging.getLogger(__name__)

# agent.cli's exit codes: the game's goal reached (capture, or exploration in an
# exploration-only game), time-out, error
EXIT_CAPTURE, EXIT_TIMEOUT, EXIT_ERROR = 0, 1, 2
STARTUP_TIMEOUT_S = 120.0


def exit_code(result: GameResult) -> int:
    """0 when the game reached its goal (capture, or explored), 1 on time-out."""
    return EXIT_CAPTURE if result.captured or result.reason == EXPLORED else EXIT_TIMEOUT


def _outcome(result: GameResult, explore_target: float | None) -> str:
    if result.reason == EXPLORED:
        target = f"{explore_target:.0%}" if explore_target is not None else f"{result.explored_fraction:.0%}"
        return f"explored {target} at {result.explore_time_s:.0f} s"
    if explore_target is not None:
        return f"not explored to {explore_target:.0%}: {result.reason} at t={result.sim_time_s:.1f} s"
    if result.captured:
        return (
            f"CAPTURED by {result.captured_by} at t={result.capture_time_s:.1f} s "
            f"(announced by {result.announced_by}, true distance {result.true_distance_m} m)"
        )
    return f"not captured: {result.reason} at t={result.sim_time_s:.1f} s"


def summary(result: GameResult, explore_target: float | None = None) -> str:
    """A few human lines about a finished game; ``explore_target`` for an exploration-only game."""
    marks = ", ".join(
        f"{k} s {v:.0%}" for k, v in sorted(result.explored_fraction_at.items(), key=lambda kv: float(kv[0]))
        if v is not None
    )
    lines = [
        f"map {result.map}, seed {result.seed}, {result.pursuers} pursuers, "
        + (f"prior map {result.prior_map}" if result.prior_map else "blank maps")
        + (f", {result.people} people" if result.people else "")
        + f"; {result.detector} detector, "
        + ("JPDAF tracker" if result.tracking else "latest sighting")
        + f", evader senses by {'its laser' if result.evader_sensing == 'laser' else 'the team bus'}",
        _outcome(result, explore_target),
        f"explored {result.explored_fraction:.0%} of the building" + (f" ({marks})" if marks else ""),
        f"collisions: robot-wall {result.robot_wall_collisions}, "
        f"robot-robot {result.robot_robot_collisions}; "
        f"closest pursuers {result.min_pursuer_separation_m} m"
        + (
            f"; robot-person {result.robot_person_contacts_all} "
            f"({result.robot_person_contacts} the robot's fault)" if result.people else ""
        )
        + "".join(
            f"; contact {c['robot']}-{c['other']} at t={c['t_s']} s" for c in result.robot_robot_contacts
        ),
        "path length: " + ", ".join(f"{k} {v:.1f} m" for k, v in sorted(result.path_length_m.items())),
    ]
    return "\n".join(lines)


def _sink(args: argparse.Namespace, save_suffix: str = "") -> RerunSink:
    save = args.save
    if save is not None and save_suffix:
        save = save.with_name(f"{save.stem}.{save_suffix}{save.suffix or '.rrd'}")
    return RerunSink(spawn=args.spawn, connect_url=args.connect_viewer, save_path=save, serve=args.serve)


def _explore_target(config: Config) -> float | None:
    """The target of an exploration-only game (None: a pursuit game)."""
    return config.game.explore_target if scenario.exploration_only(config) else None


def _progress_line(
    t: float, phases: dict[str, str], dist: dict[str, float], explored: float | None = None
) -> str:
    parts = [f"t={t:6.1f} s"] + ([f"explored {explored:.0%}"] if explored is not None else [])
    for rid in sorted(phases):
        d = dist.get(rid)
        parts.append(f"{rid} {phases[rid]}" + (f" d={d:.1f}m" if d is not None else ""))
    return " | ".join(parts)


class _Printer:
    """Progress on stderr: one rewritten line on a terminal, a line every 10 s otherwise."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last = -1e9

    def show(self, t: float, line: str) -> None:
        if self.tty:
            sys.stderr.write("\r" + line[:160].ljust(160))
            sys.stderr.flush()
        elif t - self.last >= 10.0:
            sys.stderr.write(line + "\n")
            self.last = t

    def done(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


# ---------------------------------------------------------------- lock-step


def run_lockstep(config: Config, args: argparse.Namespace) -> int:
    """World and agents in one process; same seed, same game, bit for bit."""
    viz: Visualizer | None = None
    world_viz = None
    opened = open_recording(f"{config.game.game_id}-{config.sim.seed}", _sink(args))
    if opened is not None:
        from agent.viz.rerun_viz import RerunViz, log_map
        from sim_agent.world.viz import WorldViz

        rec, url = opened
        if url:
            print(f"Rerun: serving at {url}", file=sys.stderr)
        log_map(rec, load_map(config.game.map, config.sim.map_resolution_m))
        viz, world_viz = RerunViz(rec), WorldViz(rec)
    game = LockstepGame(config, localization=args.localization, viz=viz, world_viz=world_viz)
    printer = _Printer()

    def progress(p: Progress) -> None:
        printer.show(
            p.sim_time_s,
            _progress_line(
                p.sim_time_s,
                {str(k): v for k, v in p.phases.items()},
                {str(k): v for k, v in p.distances_m.items()},
                p.explored,
            ),
        )

    t0 = time.perf_counter()
    result = game.run(progress)
    printer.done()
    result.extra["wall_time_s"] = round(time.perf_counter() - t0, 3)
    if args.save_map is not None:
        for rid, runner in sorted(game.runners.items()):
            if rid.role is Role.PURSUER:
                save_team_map(runner.state, map_path_for(args.save_map, rid, several=True))
    if viz is not None:
        viz.close()
    return _finish(result, args, _explore_target(config))


def _finish(result: GameResult, args: argparse.Namespace, explore_target: float | None = None) -> int:
    print(summary(result, explore_target))
    if args.result_json:
        result.write(args.result_json)
    return exit_code(result)


# ---------------------------------------------------------------- multi-process parts


def _stop_on_signals() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def run_world(config: Config, args: argparse.Namespace) -> int:
    """The world process: wait for every robot's agent, play, report."""
    from sim_agent.run.world_server import WorldServer

    stop = _stop_on_signals()
    session = open_session(config.zenoh, args)
    world_viz = None
    opened = open_recording(config.game.game_id, _sink(args, "world"))
    if opened is not None:
        from agent.viz.rerun_viz import log_map
        from sim_agent.world.viz import WorldViz

        log_map(opened[0], load_map(config.game.map, config.sim.map_resolution_m))
        world_viz = WorldViz(opened[0])
    server = WorldServer(config, session, world_viz)
    try:
        missing = server.wait_for_robots(STARTUP_TIMEOUT_S)
        if missing:
            print(
                f"pe-agent: error: robots never came up: {', '.join(map(str, sorted(missing)))}",
                file=sys.stderr,
            )
            return EXIT_ERROR
        result = server.run(stop)
    finally:
        server.close()
        if opened is not None:
            opened[0].flush(timeout_sec=2.0)
        session.close()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped
    if args.result_json:
        result.write(args.result_json)
    return exit_code(result)


def run_agent(config: Config, args: argparse.Namespace, me: RobotId) -> int:
    """One agent with simulated drivers, attached to a running world."""
    from sim_agent.run.agent_process import run_sim_agent

    stop = _stop_on_signals()
    viz = None
    opened = open_recording(config.game.game_id, _sink(args, f"{me.role.value}{me.number}"))
    if opened is not None:
        from agent.viz.rerun_viz import RerunViz

        viz = RerunViz(opened[0])
    session = open_session(config.zenoh, args)
    save = map_path_for(args.save_map, me, several=False) if args.save_map is not None else None
    return run_sim_agent(config, me, session, stop, args.localization, viz, save)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _child_args(args: argparse.Namespace, config: Config, game: str) -> list[str]:
    """Flags every child shares: the game, the world, the viewer sink."""
    out = [
        "--sim",
        "--game",
        game,
        "--map",
        config.game.map,
        "--seed",
        str(config.sim.seed),
        "--pursuers",
        str(config.sim.pursuers),
        "--max-time",
        str(config.game.max_time_s),
        "--speed",
        str(config.sim.speed),
        "--localization",
        args.localization,
        "--policy",
        config.game.policy,
        "--evader-policy",
        config.game.evader_policy,
        "--base",
        config.sim.base,
        "--laser",
        config.sim.laser,
        "--detector",
        config.sim.detector,
        "--people",
        str(config.sim.people),
        "--no-multicast-scouting",
    ]
    if config.game.prior_map is not None:
        out += ["--prior-map", config.game.prior_map]
    out += ["--explore-target", repr(config.game.explore_target)]
    if args.config:
        out += ["--config", str(args.config)]
    for c in args.cfg:
        out += ["--cfg", c]
    out += ["-v"] * args.verbose
    return out


def run_game(config: Config, args: argparse.Namespace) -> int:
    """A whole game: a world process and one agent process per robot, over Zenoh on loopback."""
    game = config.game.game_id if args.game else f"sim{os.getpid()}{uuid.uuid4().hex[:6]}"
    config = replace(config, game=replace(config.game, game_id=game))
    port = _free_port()
    seed_ep = f"tcp/127.0.0.1:{port}"
    common = _child_args(args, config, game)
    exe = [sys.executable, "-m", "agent.cli"]
    viewer_args: list[str] = []
    opened = None
    if args.spawn or args.serve or args.connect_viewer:
        # one viewer for everyone: the launcher spawns or serves, the children stream to it
        opened = open_recording(game, _sink(args))
        url = (
            opened[1]
            if opened and opened[1]
            else (args.connect_viewer or "rerun+http://127.0.0.1:9876/proxy")
        )
        if opened and opened[1]:
            print(f"Rerun: serving at {url}", file=sys.stderr)
        viewer_args = ["--connect-viewer", url]
    elif args.save:
        viewer_args = ["--save", str(args.save)]
    # the world also writes the result to a file, in case its last status is missed
    scratch = tempfile.TemporaryDirectory(prefix="pe-agent-")
    result_path = args.result_json or Path(scratch.name) / "result.json"
    procs: dict[str, subprocess.Popen[bytes]] = {}
    world_cmd = [*exe, *common, "--world-only", "--listen", seed_ep, "--result-json", str(result_path),
                 *viewer_args]
    procs["world"] = subprocess.Popen(world_cmd)
    for rid in scenario.game_team(config):  # no evader process in an exploration-only game
        cmd = [
            *exe,
            *common,
            "--role",
            rid.role.value,
            "--id",
            str(rid.number),
            "--connect",
            seed_ep,
            "--listen",
            "tcp/127.0.0.1:0",
            *viewer_args,
        ]
        if args.save_map is not None and rid.role is Role.PURSUER:
            cmd += ["--save-map", str(map_path_for(args.save_map, rid, several=True))]
        procs[str(rid)] = subprocess.Popen(cmd)
    print(f"pe-agent: game {game}: world + {len(procs) - 1} agents on {seed_ep}", file=sys.stderr)
    stop = _stop_on_signals()
    try:
        final = _watch(config, args, seed_ep, procs, stop, Path(result_path))
    finally:
        if stop.is_set():  # pass the interrupt on: each agent stops its robot and exits
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
        _end_children(procs)
        scratch.cleanup()
        if opened is not None:
            opened[0].flush(timeout_sec=2.0)
    if final is None:
        why = "interrupted, no result" if stop.is_set() else "the world ended without a result"
        print(f"pe-agent: error: {why}", file=sys.stderr)
        return EXIT_ERROR
    result = GameResult(**{k: v for k, v in json.loads(final).items()})
    print(summary(result, _explore_target(config)))
    if args.save and not (args.spawn or args.serve or args.connect_viewer):
        _merge_recordings(args.save)
    return exit_code(result)


def _watch(
    config: Config,
    args: argparse.Namespace,
    seed_ep: str,
    procs: dict[str, subprocess.Popen[bytes]],
    stop: threading.Event,
    result_path: Path,
) -> str | None:
    """Follow the world's status until it reports a result (returned as JSON text)."""
    session = open_session(config.zenoh, ZenohFlags(connect=(seed_ep,), no_multicast_scouting=True))
    latest: dict[str, Any] = {}
    got = threading.Event()

    def on_status(sample: zenoh.Sample) -> None:
        try:
            d = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:
            return
        if isinstance(d, dict):
            latest.clear()
            latest.update(d)
            if d.get("result"):
                got.set()

    sub = session.declare_subscriber(keys.sim_status(config.game.game_id), on_status)
    printer = _Printer()
    deadline_wall = time.monotonic() + STARTUP_TIMEOUT_S + config.game.max_time_s / config.sim.speed * 3 + 60
    try:
        while not got.is_set() and not stop.is_set():
            got.wait(0.5)
            if latest.get("t") is not None:
                printer.show(
                    float(latest["t"]),
                    _progress_line(
                        float(latest["t"]),
                        latest.get("phases", {}),
                        latest.get("dist", {}),
                        latest.get("explored"),
                    ),
                )
            world = procs["world"]
            if world.poll() is not None and not got.is_set():
                got.wait(1.0)
                break
            if time.monotonic() > deadline_wall:
                print("pe-agent: error: the game did not finish in time", file=sys.stderr)
                break
    finally:
        printer.done()
        sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped
        session.close()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped
    if latest.get("result"):
        return str(latest["result"])
    if stop.is_set():  # interrupted: the world is still playing, there is no result to wait for
        return None
    # the status may have been missed; the world also wrote the result file
    with contextlib.suppress(subprocess.TimeoutExpired):
        procs["world"].wait(timeout=10)
    return result_path.read_text() if result_path.is_file() else None


def _end_children(procs: dict[str, subprocess.Popen[bytes]], grace_s: float = 5.0) -> None:
    """Wait briefly for every child, then terminate and finally kill the stragglers by PID."""
    deadline = time.monotonic() + grace_s
    for p in procs.values():
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.terminate()
    for p in procs.values():
        try:
            p.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=3.0)


def _merge_recordings(save: Path) -> None:
    """Each process saved its own part; merge them into ``save`` with the rerun CLI."""
    parts = sorted(save.parent.glob(f"{save.stem}.*{save.suffix or '.rrd'}"))
    exe = Path(sys.executable).with_name("rerun")
    if not parts:
        return
    if not exe.exists():
        print(f"Rerun parts saved as {', '.join(map(str, parts))} (open them together)", file=sys.stderr)
        return
    with save.open("wb") as out:
        ok = (
            subprocess.run([str(exe), "rrd", "merge", *map(str, parts)], stdout=out, check=False).returncode
            == 0
        )
    if ok:
        for p in parts:
            p.unlink()
        print(f"Rerun recording saved to {save}", file=sys.stderr)
    else:
        print(f"could not merge Rerun parts; they are in {save.parent}", file=sys.stderr)
