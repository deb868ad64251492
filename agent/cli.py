"""``pe-agent``: run one robot's agent, or a whole simulated game.

    pe-agent --role pursuer --id 1 --base /dev/ttyS0     one agent on a robot
    pe-agent --sim                                       a whole game, one process per robot
    pe-agent --sim --world-only                          just the simulated world
    pe-agent --sim --role evader --id 0                  one agent attached to that world
    pe-agent --sim --lockstep --seed 3                   world + agents in one process, fast

Exit codes: 0 the evader was captured (with --evaders N: every one), the building explored
(--evader-policy none) or a robot agent stopped cleanly; 1 time-out; 2 error.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

import agent
from agent import tools
from agent.config import (
    EVADER_POLICIES,
    MAX_SIM_PEOPLE,
    PURSUIT_POLICIES,
    SIM_DETECTORS,
    SIM_LASERS,
    Config,
    ConfigError,
    load_config,
)
from agent.errors import DriverError, MapFormatError
from agent.transport.session import ZenohFlags
from agent.types import RobotId, Role

EXIT_CAPTURE, EXIT_TIMEOUT, EXIT_ERROR = 0, 1, 2
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")

log = logging.getLogger("pe-agent")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pe-agent",
        description=(
            "Decentralized pursuit-evasion agent for Pioneer-class robots. Each robot runs one "
            "agent; agents talk only over Eclipse Zenoh. With --sim the same agents play "
            "against a simulated world (default: 2 pursuers, 1 evader, built-in corridor map)."
        ),
        epilog=(
            "Zenoh flags follow the zenoh examples; Rerun flags follow the Rerun examples, except "
            "that connecting to a viewer is --connect-viewer (--connect is Zenoh's). "
            "Exit codes: 0 capture or explored, 1 time-out, 2 error.\n\n"
            "Field kit subcommands (pe-agent NAME --help): certs, router, stop, teleop, emulate, team\n"
            + tools.summary()
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"pe-agent {agent.__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-v info, -vv debug)")
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress line and no summary (the exit code and --result-json still tell)")
    p.add_argument("--log-level", type=str.upper, choices=LOG_LEVELS,
                   help="log level (default WARNING; overrides -v)")
    g = p.add_argument_group("what to run")
    g.add_argument("--sim", action="store_true", help="play against the simulator instead of hardware")
    g.add_argument(
        "--role", choices=[Role.PURSUER.value, Role.EVADER.value], help="run one agent with this role"
    )
    g.add_argument("--id", type=int, help="the robot's id within its role (pursuers 1..N, evader 0)")
    g.add_argument("--world-only", action="store_true", help="with --sim: run only the simulated world")
    g.add_argument(
        "--lockstep",
        action="store_true",
        help="with --sim: world and agents in one process, no Zenoh, as fast as possible",
    )
    g = p.add_argument_group("game")
    g.add_argument(
        "--config", type=Path, help="TOML config file ([game], [robot], [sim], [laser], [camera], [zenoh])"
    )
    g.add_argument(
        "--map",
        help="--sim: the simulated world's building, a built-in map name (corridor) or an ARIA .map / "
        "ROS .yaml file; the pursuers do not get it (they start blank and map it)",
    )
    g.add_argument(
        "--prior-map",
        metavar="FILE",
        help="a map the pursuers are given in advance (ARIA .map, ROS .yaml or a built-in name), for "
        "comparisons and buildings mapped before; without it they start on a blank map, on a "
        "robot too",
    )
    g.add_argument(
        "--explore-target",
        type=float,
        help="with --evader-policy none: end the exploration game at this explored fraction (default 0.9)",
    )
    g.add_argument("--pursuers", type=int, help="number of pursuers in a simulated game (default 2)")
    g.add_argument("--evaders", type=int, help="number of evaders, each its own marker colour (default 1)")
    g.add_argument("--seed", type=int, help="seed of the simulated world (default 0)")
    g.add_argument(
        "--people",
        type=int,
        metavar="N",
        help=f"--sim: N seeded people (0..{MAX_SIM_PEOPLE}, default 0) walking between random points "
        "of the building with pauses; the lasers see them, they hide the evader from the cameras, "
        "block robots, and the result counts the robot-person contacts",
    )
    g.add_argument(
        "--unknown-starts",
        action="store_const",
        const=True,
        help="the pursuers do not know each other's start poses: each maps in its own frame and "
        "the team's frames are found from the maps (registration) and from seeing each other "
        "(rendezvous) before maps, poses and sightings are shared; needs blank maps",
    )
    g.add_argument("--max-time", type=float, help="time limit in simulated seconds (default 300)")
    g.add_argument("--game", help="game id: the Zenoh key prefix pe/<game>/... (default: per launch)")
    g.add_argument("--speed", type=float, help="simulated seconds per wall second (default 1)")
    g.add_argument("--policy", choices=PURSUIT_POLICIES, help="pursuit policy (default improved-global-max)")
    g.add_argument(
        "--evader-policy",
        choices=EVADER_POLICIES,
        help="evasion policy (default limit-cycle); none: no evader, an exploration-only game",
    )
    g.add_argument(
        "--localization",
        choices=["slam", "odometry", "truth"],
        default="slam",
        help="pose source: SLAM (FastSLAM with line landmarks on laser and odometry; the "
        "default), odometry alone from the start pose, or ground truth (simulator or MobileSim "
        "only), for comparisons",
    )
    g.add_argument(
        "--save-map",
        type=Path,
        metavar="PATH.yaml",
        help="when the agent stops, write its team map (own map merged with the ones its "
        "teammates shared) as a ROS map, PATH.yaml + PATH.pgm; with --sim every pursuer writes "
        "PATH.pursuerN.yaml",
    )
    g.add_argument("--result-json", type=Path, help="write the game's result as JSON here")
    g.add_argument(
        "--force",
        action="store_true",
        help="overwrite existing --result-json, --save and --save-map files (without it an existing "
        "file is an error; the folder of every output must exist and be writable, all checked "
        "before the game starts)",
    )
    g = p.add_argument_group("drivers")
    g.add_argument(
        "--base",
        help="robot: the P2OS port (device path, socket://host:8101 for MobileSim); "
        "--sim: 'p2os' drives the robots through the P2OS driver and robot emulators",
    )
    g.add_argument(
        "--laser",
        help="robot: 'mobilesim' (laser over the P2OS link), a SICK LMS port (overrides [laser] "
        "port; the rest of [laser] still applies) or 'none'; "
        "--sim: sim (default), mobilesim or sick (the SICK driver and emulator)",
    )
    g.add_argument(
        "--camera",
        metavar="DEVICE",
        help="robot: the PTZ camera's video source (index, /dev/videoN or URL; overrides [camera] "
        "video, the control line comes from [camera] control), 'none', or 'mobilesim': a STAND-IN "
        "detector for simulators without a camera (MobileSim, pe-agent emulate) fed by SIMSTAT "
        "ground truth, refused on a real robot",
    )
    g.add_argument(
        "--detector",
        choices=SIM_DETECTORS,
        help="--sim: evader detection from rendered camera images through the marker detector "
        "(camera, default: the path a robot runs) or from the world's detector model (oracle, "
        "for comparisons)",
    )
    g = p.add_argument_group("Zenoh (as in the zenoh examples)")
    ZenohFlags.add_arguments(g)
    g.add_argument("--tls", action="store_true",
                   help="with --sim: play the whole game over mutual TLS with the team's access control "
                        "list, on throw-away certificates (needs pe-agent[field])")
    g = p.add_argument_group("Rerun viewer (as in the Rerun examples)")
    g.add_argument("--spawn", action="store_true", help="start a Rerun viewer and stream to it")
    g.add_argument(
        "--connect-viewer",
        nargs="?",
        const="rerun+http://127.0.0.1:9876/proxy",
        metavar="URL",
        help="stream to a running viewer (default URL rerun+http://127.0.0.1:9876/proxy)",
    )
    g.add_argument("--save", type=Path, metavar="FILE.rrd", help="save the recording to a file")
    g.add_argument("--serve", action="store_true", help="serve the recording for viewers to connect to")
    g.add_argument("--headless", action="store_true", help="no viewer (the default)")
    return p


def _config_from_args(args: argparse.Namespace) -> Config:
    game = {
        "map": args.map,
        "prior_map": args.prior_map,
        "explore_target": args.explore_target,
        "max_time_s": args.max_time,
        "game_id": args.game,
        "policy": args.policy,
        "evader_policy": args.evader_policy,
        "unknown_starts": args.unknown_starts,
        "evaders": args.evaders,
    }
    sim = {
        "seed": args.seed,
        "pursuers": args.pursuers,
        "speed": args.speed,
        "detector": args.detector,
        "people": args.people,
    }
    if args.sim:
        if args.base not in (None, "sim", "p2os"):
            raise ConfigError("with --sim, --base is 'sim' or 'p2os' (a port URL is for robot mode)")
        if args.laser not in (None, *SIM_LASERS):
            raise ConfigError(f"with --sim, --laser is one of {', '.join(SIM_LASERS)}")
        sim |= {"base": args.base, "laser": args.laser}
    return load_config(args.config, game=game, sim=sim)


def _check_args(p: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    if (args.role is None) != (args.id is None):
        p.error("--role and --id go together")
    if args.id is not None and args.id < 0:
        p.error("--id must be non-negative")
    if args.world_only and args.role:
        p.error("--world-only runs no agent: drop --role/--id")
    if (args.world_only or args.lockstep) and not args.sim:
        p.error("--world-only and --lockstep need --sim")
    if args.lockstep and (args.world_only or args.role):
        p.error("--lockstep runs the whole game in one process: drop --world-only/--role")
    if args.lockstep and (args.base not in (None, "sim") or args.laser not in (None, "sim")):
        p.error(
            "--lockstep uses simulated drivers only; the P2OS and SICK drivers need the multi-process --sim"
        )
    if args.sim and args.camera is not None:
        p.error("--camera is for robot mode; with --sim use --detector camera")
    if (args.camera or "").strip().lower() == "mobilesim" and (args.laser or "").strip().lower() == "none":
        p.error("--camera mobilesim (the simulators' stand-in camera) needs the laser: --laser mobilesim")
    if not args.sim and args.map is not None:
        p.error("--map is the simulated world's building; on a robot give the map it may use as --prior-map")
    if args.explore_target is not None and not 0.0 < args.explore_target <= 1.0:
        p.error("--explore-target must be in (0, 1]")
    if not args.sim and args.role is None:
        p.error("give --sim for a simulated game, or --role and --id to run one robot's agent")
    if args.pursuers is not None and args.pursuers < 1:
        p.error("--pursuers must be at least 1")
    if args.people is not None and not args.sim:
        p.error("--people is for a simulated game (--sim)")
    if args.people is not None and not 0 <= args.people <= MAX_SIM_PEOPLE:
        p.error(f"--people must be in 0..{MAX_SIM_PEOPLE} (walkers in the simulated world): {args.people}")
    if args.max_time is not None and args.max_time <= 0:
        p.error("--max-time must be positive")


def _output_files(args: argparse.Namespace, config: Config) -> list[tuple[str, Path]]:
    """Every file this run will write, with the flag that asked for it."""
    from agent.runtime import map_path_for

    out: list[tuple[str, Path]] = []
    if args.result_json is not None:
        out.append(("--result-json", args.result_json))
    if args.save is not None:
        out.append(("--save", args.save))
    if args.save_map is not None:
        if args.sim and args.role is None:  # every pursuer of the game writes PATH.pursuerN.yaml
            team = [RobotId(Role.PURSUER, i) for i in range(1, config.sim.pursuers + 1)]
            yamls = [map_path_for(args.save_map, rid, several=True) for rid in team]
        else:
            yamls = [map_path_for(args.save_map, RobotId(Role(args.role), args.id), several=False)]
        out += [("--save-map", f) for y in yamls for f in (y, y.with_suffix(".pgm"))]
    return out


def _check_outputs(args: argparse.Namespace, config: Config) -> None:
    """Before anything runs: every output's folder exists and is writable, and no output exists
    already unless --force (a game's result is never lost to a bad path, nor a file overwritten)."""
    import os

    for flag, f in _output_files(args, config):
        folder = f.parent
        if not folder.is_dir():
            raise ConfigError(f"{flag} {f}: the folder {folder} does not exist (create it first)")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise ConfigError(f"{flag} {f}: the folder {folder} is not writable")
        if f.is_dir():
            raise ConfigError(f"{flag} {f}: is a folder, not a file")
        if f.exists() and not args.force:
            raise ConfigError(f"{flag} {f}: the file exists (give --force to overwrite it)")


def _install_signal_handlers(stop: threading.Event) -> None:
    def handler(signum: int, _frame: object) -> None:
        log.warning("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in tools.SUBCOMMANDS:
        return tools.run(argv[0], argv[1:])
    p = build_parser()
    args = p.parse_args(argv)
    _check_args(p, args)
    level = args.log_level or logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        config = _config_from_args(args)
        _check_outputs(args, config)
        if args.sim:
            from sim_agent.run import launcher

            if args.lockstep:
                return launcher.run_lockstep(config, args)
            if args.world_only:
                return launcher.run_world(config, args)
            if args.role:
                return launcher.run_agent(config, args, RobotId(Role(args.role), args.id))
            return launcher.run_game(config, args)
        return _run_robot(config, args)
    except (ConfigError, MapFormatError, DriverError, ValueError) as e:
        print(f"pe-agent: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        return EXIT_ERROR


def _run_robot(config: Config, args: argparse.Namespace) -> int:
    """One agent on real hardware (drivers from the robot's config and the command line)."""
    if not args.base:
        raise ConfigError("robot mode needs the base port: --base /dev/ttyS0 (or socket://host:8101)")
    from agent.robot import run_robot

    stop = threading.Event()
    _install_signal_handlers(stop)
    return run_robot(config, args, RobotId(Role(args.role), args.id), stop)


if __name__ == "__main__":
    sys.exit(main())
