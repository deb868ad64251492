"""The ``pe-agent --sim`` entry points: a whole game, the world alone, one agent, lock-step.

``run_game`` starts a world process and one agent process per robot (this same program with
``--world-only`` and ``--role/--id``), all over Zenoh on loopback with multicast scouting off:
the world listens on a free local port and everyone else connects to it. It shows the game's
progress from the world's status messages, prints a summary, and ends every child by PID.
With ``--tls`` every process is on mutual TLS with the team's access control list, on
throw-away certificates and configs (:func:`agent.tools.certs.sim_tls`) in the private scratch.

Everything that can be checked is checked before any process starts (:func:`preflight`: seed,
team size, maps, Zenoh flags). A recording saved by several processes is written in parts to a
private temporary folder and merged from there into ``--save`` (also after Ctrl-C); with
``--serve`` the recording stays served after the game until Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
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

from agent.config import Config, ConfigError
from agent.maps.loader import load_map
from agent.ports import Visualizer
from agent.protocol import keys
from agent.runtime import map_path_for, save_team_map
from agent.tools import certs
from agent.transport.session import ZenohFlags, open_session
from agent.types import RobotId, Role
from agent.viz.sink import DEFAULT_VIEWER_URL, RerunSink, open_recording, viewer_executable
from agent.viz.terminal import ProgressPrinter, progress_line
from sim_agent.run.lockstep import LockstepGame, Progress
from sim_agent.world import scenario
from sim_agent.world.referee import EXPLORED, GameResult

log = logging.getLogger(__name__)

# agent.cli's exit codes: the game's goal reached (capture, or exploration in an
# exploration-only game), time-out, error
EXIT_CAPTURE, EXIT_TIMEOUT, EXIT_ERROR = 0, 1, 2
STARTUP_TIMEOUT_S = 120.0
WAIT_REPORT_S = 5.0  # how often a process waiting for its peers says who it still waits for
MAX_SIM_PURSUERS = 19  # with the evader, the 20-robot team the design plans for (one process each)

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



# ---------------------------------------------------------------- checks before anything starts


def _zenoh_flags_given(args: argparse.Namespace) -> list[str]:
    given = [("-e/--connect", args.connect), ("-l/--listen", args.listen), ("-m/--mode", args.mode),
             ("--cfg", args.cfg), ("--zenoh-config", args.zenoh_config)]
    return [name for name, value in given if value]


def preflight(config: Config, args: argparse.Namespace) -> None:
    """Fail with one clear ConfigError before any process starts: seed, team size, the maps,
    and the Zenoh flags this kind of run cannot honour (or a Zenoh config that does not build)."""
    if config.sim.seed < 0:
        raise ConfigError(f"--seed must be a non-negative integer, got {config.sim.seed}")
    if config.sim.pursuers > MAX_SIM_PURSUERS:
        raise ConfigError(
            f"--pursuers {config.sim.pursuers}: at most {MAX_SIM_PURSUERS} (MAX_SIM_PURSUERS: with the "
            "evader, the largest team the agents are designed for)"
        )
    load_map(config.game.map, config.sim.map_resolution_m)
    if config.game.prior_map is not None:
        load_map(config.game.prior_map, config.sim.map_resolution_m)
    given = _zenoh_flags_given(args)
    if args.lockstep and given:
        raise ConfigError(f"--lockstep plays in one process without Zenoh: drop {', '.join(given)}")
    whole = not (args.lockstep or args.world_only or args.role)
    endpoints = [g for g in given if g in ("-e/--connect", "-l/--listen", "-m/--mode")]
    if whole and endpoints:
        raise ConfigError(
            f"a whole simulated game runs its processes on loopback, so {', '.join(endpoints)} cannot "
            "apply; to play over a network run 'pe-agent --sim --world-only -l ...' and "
            "'pe-agent --sim --role R --id N -e ...' (--cfg and --zenoh-config are passed on)"
        )
    if getattr(args, "tls", False):
        if not whole:
            raise ConfigError("--tls makes throw-away certificates for a whole game: drop --lockstep, "
                              "--world-only and --role (give those --zenoh-config FILE)")
        if args.zenoh_config:
            raise ConfigError("--tls writes each process's Zenoh config: drop --zenoh-config")
        try:
            import cryptography  # noqa: F401
        except ImportError:
            raise ConfigError("--tls needs the 'cryptography' package: "
                              "pip install 'pe-agent[field]'") from None
    if not args.lockstep:
        ZenohFlags.from_args(args).config(config.zenoh)  # a ZenohSetupError naming the flag or key


def _sink(args: argparse.Namespace, save_suffix: str = "") -> RerunSink:
    save = args.save
    if save is not None and save_suffix:
        save = save.with_name(f"{save.stem}.{save_suffix}{save.suffix or '.rrd'}")
    return RerunSink(spawn=args.spawn, connect_url=args.connect_viewer, save_path=save, serve=args.serve)


def _viewer_url(args: argparse.Namespace) -> str:
    return str(args.connect_viewer or DEFAULT_VIEWER_URL)


def _serve_until_interrupted(url: str, stop: threading.Event | None = None) -> None:
    """After the game: keep the recording served for viewers until Ctrl-C."""
    print(f"Rerun: the game is over; still serving the recording at {url} until Ctrl-C", file=sys.stderr,
          flush=True)
    if stop is None:
        stop = threading.Event()
        signal.signal(signal.SIGINT, lambda *_: stop.set())
    stop.wait()


def _explore_target(config: Config) -> float | None:
    """The target of an exploration-only game (None: a pursuit game)."""
    return config.game.explore_target if scenario.exploration_only(config) else None


def _cameras(config: Config) -> bool:
    return config.sim.detector == "camera"


# ---------------------------------------------------------------- lock-step


def run_lockstep(config: Config, args: argparse.Namespace) -> int:
    """World and agents in one process; same seed, same game, bit for bit."""
    preflight(config, args)
    viz: Visualizer | None = None
    world_viz = None
    team = scenario.game_team(config)
    opened = open_recording(f"{config.game.game_id}-{config.sim.seed}", _sink(args), team, _cameras(config))
    if opened is not None:
        from agent.viz.rerun_viz import RerunViz, log_map
        from sim_agent.world.viz import WorldViz

        rec, url = opened
        if url:
            print(f"Rerun: serving at {url}", file=sys.stderr)
        log_map(rec, load_map(config.game.map, config.sim.map_resolution_m))
        viz, world_viz = RerunViz(rec), WorldViz(rec)
    game = LockstepGame(config, localization=args.localization, viz=viz, world_viz=world_viz)
    printer = ProgressPrinter(args.quiet)

    def progress(p: Progress) -> None:
        printer.show(
            p.sim_time_s,
            progress_line(
                p.sim_time_s,
                {str(k): v for k, v in p.phases.items()},
                {str(k): v for k, v in p.distances_m.items()},
                p.explored,
            ),
        )

    t0 = time.perf_counter()
    try:
        result = game.run(progress)
    finally:
        printer.done()
        if viz is not None:
            viz.close()
    result.extra["wall_time_s"] = round(time.perf_counter() - t0, 3)
    if args.save_map is not None:
        for rid, runner in sorted(game.runners.items()):
            if rid.role is Role.PURSUER:
                save_team_map(runner.state, map_path_for(args.save_map, rid, several=True))
    code = _finish(result, args, _explore_target(config))
    if opened is not None and opened[1]:
        _serve_until_interrupted(opened[1])
    return code


def _finish(result: GameResult, args: argparse.Namespace, explore_target: float | None = None) -> int:
    if not args.quiet:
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


def _say(args: argparse.Namespace, text: str) -> None:
    if not args.quiet:
        print(text, file=sys.stderr, flush=True)


def run_world(config: Config, args: argparse.Namespace) -> int:
    """The world process: wait for every robot's agent (saying who it waits for), play with
    progress on the terminal, print the summary."""
    from sim_agent.run.world_server import WorldServer

    preflight(config, args)
    stop = _stop_on_signals()
    session = open_session(config.zenoh, args)
    world_viz = None
    # the world's part lays the recording out (a launcher serving or spawning already did)
    opened = open_recording(config.game.game_id, _sink(args, "world"), scenario.game_team(config),
                            _cameras(config), layout=args.save is not None or args.serve)
    if opened is not None:
        from agent.viz.rerun_viz import close_stream, log_map
        from sim_agent.world.viz import WorldViz

        if opened[1]:
            print(f"Rerun: serving at {opened[1]}", file=sys.stderr)
        log_map(opened[0], load_map(config.game.map, config.sim.map_resolution_m))
        world_viz = WorldViz(opened[0])
    server = WorldServer(config, session, world_viz)
    printer = ProgressPrinter(args.quiet)
    try:
        missing = _wait_for_robots(server, args, stop)
        if stop.is_set():
            print("pe-agent: error: interrupted while waiting for the robots", file=sys.stderr)
            return EXIT_ERROR
        if missing:
            print(f"pe-agent: error: robots never came up: {', '.join(map(str, sorted(missing)))}",
                  file=sys.stderr)
            return EXIT_ERROR
        _say(args, f"world: every robot is up; playing game {config.game.game_id}")
        result = server.run(stop, printer.status)
    finally:
        printer.done()
        server.close()
        if opened is not None:
            close_stream(opened[0])
        session.close()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped
    code = _finish(result, args, _explore_target(config))
    if opened is not None and opened[1] and not stop.is_set():
        _serve_until_interrupted(opened[1], stop)
    return code


def _wait_for_robots(server: Any, args: argparse.Namespace, stop: threading.Event) -> set[RobotId]:
    """Wait up to STARTUP_TIMEOUT_S for every robot, naming the missing ones every WAIT_REPORT_S."""
    expected = set(server.world.robots)
    game = server.game
    _say(args, f"world: game {game}: waiting for {', '.join(map(str, sorted(expected)))}")
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    missing = expected
    while not stop.is_set() and time.monotonic() < deadline:
        missing = server.wait_for_robots(min(WAIT_REPORT_S, max(0.1, deadline - time.monotonic())), stop)
        if not missing:
            return set()
        up = sorted(expected - missing)
        _say(args, f"world: still waiting for {', '.join(map(str, sorted(missing)))}"
                   + (f" (up: {', '.join(map(str, up))})" if up else ""))
    return set(missing)


def run_agent(config: Config, args: argparse.Namespace, me: RobotId) -> int:
    """One agent with simulated drivers, attached to a running world."""
    from sim_agent.run.agent_process import run_sim_agent

    preflight(config, args)
    stop = _stop_on_signals()
    viz = None
    opened = open_recording(config.game.game_id, _sink(args, f"{me.role.value}{me.number}"), layout=False)
    if opened is not None:
        from agent.viz.rerun_viz import RerunViz

        viz = RerunViz(opened[0])
    session = open_session(config.zenoh, args)
    save = map_path_for(args.save_map, me, several=False) if args.save_map is not None else None
    return run_sim_agent(config, me, session, stop, args.localization, viz, save,
                         report_wait=not args.quiet)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _child_args(args: argparse.Namespace, config: Config, game: str) -> list[str]:
    """Flags every child shares: the game, the world, Zenoh's --cfg and --zenoh-config, the
    log level; children are --quiet (the launcher shows progress and the summary)."""
    out = [
        "--sim", "--quiet",
        "--game", game,
        "--map", config.game.map,
        "--seed", str(config.sim.seed),
        "--pursuers", str(config.sim.pursuers),
        "--evaders", str(config.game.evaders),
        "--max-time", str(config.game.max_time_s),
        "--speed", str(config.sim.speed),
        "--localization", args.localization,
        "--policy", config.game.policy,
        "--evader-policy", config.game.evader_policy,
        "--base", config.sim.base,
        "--laser", config.sim.laser,
        "--detector", config.sim.detector,
        "--people", str(config.sim.people),
        "--no-multicast-scouting",
    ]  # fmt: skip
    if config.game.prior_map is not None:
        out += ["--prior-map", config.game.prior_map]
    if config.game.unknown_starts:
        out.append("--unknown-starts")
    out += ["--explore-target", repr(config.game.explore_target)]
    if args.config:
        out += ["--config", str(args.config)]
    for c in args.cfg:
        out += ["--cfg", c]
    if args.zenoh_config:
        out += ["--zenoh-config", str(args.zenoh_config)]
    if args.force:
        out.append("--force")
    out += ["--log-level", args.log_level] if args.log_level else ["-v"] * args.verbose
    return out


def run_game(config: Config, args: argparse.Namespace) -> int:
    """A whole game: a world process and one agent process per robot, over Zenoh on loopback."""
    preflight(config, args)
    game = config.game.game_id if args.game else f"sim{os.getpid()}{uuid.uuid4().hex[:6]}"
    config = replace(config, game=replace(config.game, game_id=game))
    team = scenario.game_team(config)  # no evader process in an exploration-only game
    port = _free_port()
    scheme = "tls" if getattr(args, "tls", False) else "tcp"  # --tls: mutual TLS + the team's ACL
    seed_ep = f"{scheme}/127.0.0.1:{port}"
    common = _child_args(args, config, game)
    exe = [sys.executable, "-m", "agent.cli"]
    stop = _stop_on_signals()
    viewer_args: list[str] = []
    opened = None
    # private scratch: the world's result file and the recording's parts (never the user's folder)
    scratch = Path(tempfile.mkdtemp(prefix="pe-agent-"))
    parts = scratch / "parts"
    if args.spawn or args.serve or args.connect_viewer:
        # one viewer for everyone: the launcher spawns, serves or checks it, the children stream to it
        opened = open_recording(game, _sink(args), team, _cameras(config))
        if opened is not None:
            if opened[1]:
                print(f"Rerun: serving at {opened[1]}", file=sys.stderr)
            viewer_args = ["--connect-viewer", opened[1] or _viewer_url(args)]
    elif args.save:
        parts.mkdir()
        viewer_args = ["--save", str(parts / f"{args.save.stem}.rrd")]
    result_path = scratch / "result.json"
    # --tls: throw-away certificates and one Zenoh config per process, in the private scratch
    tls = certs.sim_tls(scratch / "tls", [certs.robot_name(r.role.value, r.number) for r in team]) \
        if scheme == "tls" else {}

    def own(rid: RobotId | None) -> list[str]:
        """A child's own Zenoh config with --tls (the world's for None)."""
        name = certs.REFEREE if rid is None else certs.robot_name(rid.role.value, rid.number)
        return ["--zenoh-config", str(tls[name])] if tls else []

    procs: dict[str, subprocess.Popen[bytes]] = {}
    final: str | None = None
    try:
        world = ["--world-only", "--listen", seed_ep, "--result-json", str(result_path)]
        procs["world"] = subprocess.Popen([*exe, *common, *world, *viewer_args, *own(None)])
        for rid in team:
            cmd = [*exe, *common, "--role", rid.role.value, "--id", str(rid.number), "--connect", seed_ep,
                   "--listen", f"{scheme}/127.0.0.1:0", *viewer_args, *own(rid)]
            if args.save_map is not None and rid.role is Role.PURSUER:
                cmd += ["--save-map", str(map_path_for(args.save_map, rid, several=True))]
            procs[str(rid)] = subprocess.Popen(cmd)
        _say(args, f"pe-agent: game {game}: world + {len(procs) - 1} agents on {seed_ep}")
        watcher = str(tls[certs.OPERATOR]) if tls else None
        final = _watch(config, args, seed_ep, procs, stop, result_path, watcher)
    finally:
        if stop.is_set():  # pass the interrupt on: each agent stops its robot and exits
            for p in procs.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
        _end_children(procs)
        if opened is not None:
            from agent.viz.rerun_viz import close_stream

            close_stream(opened[0])
        if parts.is_dir():
            _merge_parts(parts, args.save)
        shutil.rmtree(scratch, ignore_errors=True)  # the parts were moved out if they were kept
    if final is None:
        why = "interrupted, no result" if stop.is_set() else "the world ended without a result"
        print(f"pe-agent: error: {why}", file=sys.stderr)
        return EXIT_ERROR
    result = GameResult(**{k: v for k, v in json.loads(final).items()})
    code = _finish(result, args, _explore_target(config))
    if opened is not None and opened[1] and not stop.is_set():
        _serve_until_interrupted(opened[1], stop)
    return code


def _watch(
    config: Config,
    args: argparse.Namespace,
    seed_ep: str,
    procs: dict[str, subprocess.Popen[bytes]],
    stop: threading.Event,
    result_path: Path,
    zenoh_config: str | None = None,
) -> str | None:
    """Follow the world's status until it reports a result (returned as JSON text);
    ``zenoh_config`` replaces ``--zenoh-config`` (the launcher's own with ``--tls``)."""
    import zenoh

    flags = ZenohFlags(connect=(seed_ep,), no_multicast_scouting=True, cfg=tuple(args.cfg),
                       config_file=zenoh_config or args.zenoh_config)
    session = open_session(config.zenoh, flags)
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
    printer = ProgressPrinter(args.quiet)
    deadline_wall = time.monotonic() + STARTUP_TIMEOUT_S + config.game.max_time_s / config.sim.speed * 3 + 60
    try:
        while not got.is_set() and not stop.is_set():
            got.wait(0.5)
            printer.status(dict(latest))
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


def _merge_parts(parts_dir: Path, save: Path) -> bool:
    """Merge the processes' parts (every ``.rrd`` in the private ``parts_dir``, nothing else)
    into ``save`` with ``rerun rrd merge``; when that cannot be done, move the parts folder next
    to ``save`` and say where. True when ``save`` was written."""
    parts = sorted(parts_dir.glob("*.rrd"))
    if not parts:
        print("pe-agent: no Rerun recording parts were written", file=sys.stderr)
        return False
    exe = viewer_executable()
    merged = parts_dir.parent / "merged.rrd"
    ok = False
    if exe is not None:
        with merged.open("wb") as out:
            run = subprocess.run([exe, "rrd", "merge", *map(str, parts)], stdout=out, stderr=subprocess.PIPE,
                                 check=False)
        ok = run.returncode == 0 and merged.stat().st_size > 0
    if ok:
        shutil.move(str(merged), str(save))
        print(f"Rerun recording saved to {save}", file=sys.stderr)
        return True
    kept = save.with_name(f"{save.stem}.parts")
    n = 1
    while kept.exists():  # never overwrite: a fresh name
        n += 1
        kept = save.with_name(f"{save.stem}.parts{n}")
    shutil.move(str(parts_dir), str(kept))
    why = "no 'rerun' program found" if exe is None else "'rerun rrd merge' failed"
    print(f"pe-agent: could not merge the Rerun recording ({why}); its parts are in {kept} "
          "(open them together in the viewer)", file=sys.stderr)
    return False
