"""``pe-agent emulate`` (or ``python -m sim_agent.emulate``): a stand-in robot on TCP ports.

    pe-agent emulate --p2os tcp:8101 --sick tcp:8102 --map corridor
    pe-agent --role pursuer --id 1 --base socket://127.0.0.1:8101 --laser socket://127.0.0.1:8102
    pe-agent emulate --robots 3 --p2os tcp:8101 --map corridor      (8101, 8102, 8103, as MobileSim)
    pe-agent team --mobilesim 127.0.0.1:8101 --pursuers 2 --evaders 1 --map corridor

One robot in a simulated building (unicycle physics at 10 Hz, the simulator's laser and
odometry noise), served byte for byte by the project's P2OS robot emulator
(:class:`~sim_agent.emulators.p2os.P2osEmulator`, MobileSim-like, including MobileSim's laser
over the P2OS link: ``--laser mobilesim``) and optionally a SICK LMS 200 emulator
(:class:`~sim_agent.emulators.sick_lms.SickLmsEmulator`, powering up at 9600 baud as a real
one), wired as the tests and the ``--sim --base p2os --laser sick`` world do. So robot mode,
``pe-agent teleop`` and the drivers can be tried without hardware or MobileSim.

Ports: ``tcp:PORT`` (on 127.0.0.1), ``tcp:HOST:PORT`` (another interface: anyone who reaches
it drives the emulated robot), ``tcp:0`` (a free port, printed), ``pty`` (a pseudo-terminal,
like the robot's serial cable; its path is printed) or ``none``. The robot starts at the map's
``RobotHome`` named after it (``pursuer1``). ``--robots N`` serves N robots of one world on
consecutive ports (MobileSim's ``-r p2dx:r1 -r p2dx:r2 ...``): they start 1 m apart from the
map's first ``RobotHome`` as MobileSim starts them, see each other in their lasers, report
SIMSTAT truth, and SIM_SET_POSE teleports them (what ``pe-agent team`` does first). Runs until
Ctrl-C or SIGTERM (or ``--max-time`` seconds). Exit codes: 0 stopped, 2 a bad argument, map or busy port.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.config import load_config
from agent.errors import MapFormatError
from agent.maps.grid import OccupancyGrid
from agent.maps.loader import load_map
from agent.maps.regions import clearance_m
from agent.types import Pose2, RobotId
from sim_agent.emulators.p2os import P2osEmulator
from sim_agent.emulators.sick_lms import SickLmsEmulator
from sim_agent.world import scenario
from sim_agent.world.port import WorldRobotPort
from sim_agent.world.simulator import DT_S, World

LOOPBACK = "127.0.0.1"


@dataclass(frozen=True, slots=True)
class PortSpec:
    """Where one emulator serves: ``kind`` tcp, pty or none; host and port for tcp."""

    kind: str
    host: str = LOOPBACK
    port: int = 0


def parse_port(text: str, flag: str) -> PortSpec:
    """``tcp:PORT``, ``tcp:HOST:PORT``, ``pty`` or ``none``; raises ValueError naming ``flag``."""
    t = text.strip().lower()
    if t in ("none", "pty"):
        return PortSpec(t)
    kind, _, rest = t.partition(":")
    host, _, port = rest.rpartition(":")
    if kind != "tcp" or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"{flag}: expected tcp:PORT, tcp:HOST:PORT, pty or none, got {text!r}")
    return PortSpec("tcp", host or LOOPBACK, int(port))


class TeleportingPort(WorldRobotPort):
    """A world robot that MobileSim's SIM_SET_POSE can move (:class:`TeleportPort`)."""

    def __init__(self, world: World, rid: RobotId, lock: threading.Lock) -> None:
        super().__init__(world, rid, lock)
        self._w, self._id, self._l = world, rid, lock

    def teleport(self, pose: Pose2) -> None:
        with self._l:
            body = self._w.robots[self._id]
            body.pose = pose  # the world's robot is its mutable shell; odometry is left alone
            body.touching = ""
            self._w.scan(self._id)  # the next laser packet sees from the new pose


def mobilesim_starts(grid: OccupancyGrid, n: int, radius_m: float, fallback: Pose2) -> list[Pose2]:
    """Where MobileSim puts ``n`` robots: the first at the map's ``RobotHome`` (or ``Dock``;
    ``fallback`` without either), each further one 1 m from the previous (to the home's left,
    else right, behind or ahead: the first direction with room)."""
    cairns = [p.pose for kind in ("RobotHome", "Dock") for p in grid.poses if p.kind == kind]
    home = cairns[0] if cairns else fallback
    clear = clearance_m(grid, unknown_is_obstacle=False)

    def free(x: float, y: float) -> bool:
        c = int((x - grid.origin_x_m) / grid.resolution_m)
        r = int((y - grid.origin_y_m) / grid.resolution_m)
        inside = 0 <= r < clear.shape[0] and 0 <= c < clear.shape[1]
        return inside and float(clear[r, c]) > radius_m + 0.05

    out = [home]
    th = home.theta_rad
    dirs = [th + math.pi / 2, th - math.pi / 2, th + math.pi, th]
    for _ in range(1, n):
        prev = out[-1]
        for d in dirs:
            x, y = prev.x_m + math.cos(d), prev.y_m + math.sin(d)
            if free(x, y) and all(math.hypot(x - p.x_m, y - p.y_m) > 0.9 for p in out):
                out.append(Pose2(x, y, th))
                break
        else:
            raise ValueError(f"no room for {n} robots 1 m apart around ({home.x_m:.2f}, {home.y_m:.2f})")
    return out


def emulated_team(n: int) -> list[RobotId]:
    """The robots of ``--robots N`` on consecutive ports, as ``pe-agent team`` assigns them:
    pursuers 1..N-1, then the evader."""
    return scenario.team(n - 1, evader=True)


class Emulation:
    """The world of one robot or several (one port each), its physics thread and its emulators.

    One robot starts at its seeded game start (the map's ``RobotHome`` named after it); several
    start as MobileSim starts them (:func:`mobilesim_starts`). Every robot's P2OS port can be
    teleported with SIM_SET_POSE; the robots see each other's bodies in their lasers.
    """

    def __init__(self, map_spec: str, robot: RobotId | list[RobotId], seed: int) -> None:
        config = load_config(None)
        grid = load_map(map_spec, config.sim.map_resolution_m)
        rng = np.random.default_rng(seed)
        robots = [robot] if isinstance(robot, RobotId) else list(robot)
        if len(robots) == 1:
            starts = [scenario.start_poses(grid, robots, rng, config.robot.radius_m)[robots[0]]]
        else:
            first = scenario.start_poses(grid, [robots[0]], rng, config.robot.radius_m)[robots[0]]
            starts = mobilesim_starts(grid, len(robots), config.robot.radius_m, first)
        self.config, self.robots = config, robots
        self.robot, self.start_pose = robots[0], starts[0]
        self.start_poses = dict(zip(robots, starts, strict=True))
        self.world = World(grid, list(self.start_poses.items()), config.sim, config.robot, rng)
        self.lock = threading.Lock()
        self.ports = {rid: TeleportingPort(self.world, rid, self.lock) for rid in robots}
        self.port = self.ports[self.robot]
        self.emulators: list[P2osEmulator | SickLmsEmulator] = []
        self.urls: dict[str, str] = {}
        """``p2os`` and ``sick`` of the first robot; ``p2os:<robot>`` of every robot served."""
        self._stop = threading.Event()
        self._physics: threading.Thread | None = None

    def serve_p2os(self, spec: PortSpec, robot: RobotId | None = None) -> str:
        """Serve ``robot``'s P2OS port (default the first robot) at ``spec``; returns its URL."""
        rid = self.robot if robot is None else robot
        r = self.config.robot
        emu = P2osEmulator(
            self.ports[rid],
            transport="pty" if spec.kind == "pty" else "tcp",
            host=spec.host,
            tcp_port=spec.port,
            max_v_mps=r.max_v_mps,
            max_w_radps=r.max_w_radps,
            sip_period_s=DT_S,
            watchdog_s=self.config.sim.watchdog_s,
        )
        emu.start()
        self.emulators.append(emu)
        if rid == self.robot:
            self.urls["p2os"] = emu.url
        self.urls[f"p2os:{rid}"] = emu.url
        return emu.url

    def serve_sick(self, spec: PortSpec, baud: int) -> str:
        lms = SickLmsEmulator(self.port, baud=baud)
        self.emulators.append(lms)
        if spec.kind == "pty":
            url = lms.start_pty()
        else:
            host, port = lms.start_tcp(spec.host, spec.port)
            url = f"socket://{host}:{port}"
        self.urls["sick"] = url
        return url

    def run(self) -> None:
        """Step the physics at wall speed (one 100 ms step per 100 ms) in a daemon thread."""
        self._physics = threading.Thread(target=self._run, name="emulate-physics", daemon=True)
        self._physics.start()

    def _run(self) -> None:
        w = self.world
        with self.lock:
            for rid in self.robots:
                w.scan(rid)  # a scan from the first moment: the drivers never wait for physics
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            with self.lock:
                w.step()
                if w.laser_due():
                    for rid in self.robots:
                        w.scan(rid)
            k += 1
            delay = t0 + k * DT_S - time.monotonic()
            if delay < -1.0:  # stalled (suspended, loaded): resume from now, no burst
                t0, k = time.monotonic(), 0
            self._stop.wait(max(0.0, delay))

    def stop(self) -> None:
        """Stop the physics and every emulator (the robot stops, clients are dropped)."""
        self._stop.set()
        for e in self.emulators:
            e.stop()
        if self._physics is not None:
            self._physics.join(timeout=2.0)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="pe-agent emulate",
        description=(
            "Serve a simulated Pioneer over P2OS (MobileSim-like) and optionally a SICK LMS 200, "
            "byte for byte, so robot mode runs without hardware or MobileSim. Binds 127.0.0.1."
        ),
        epilog=(
            "Then: pe-agent --role pursuer --id 1 --base socket://127.0.0.1:8101 "
            "--laser socket://127.0.0.1:8102 (or --laser mobilesim without --sick)."
        ),
    )
    p.add_argument("--p2os", default="tcp:8101", metavar="SPEC",
                   help="the robot's P2OS port: tcp:PORT, tcp:HOST:PORT, pty or none (default tcp:8101)")
    p.add_argument("--sick", default="none", metavar="SPEC",
                   help="a SICK LMS 200 port, same forms (default none: use MobileSim's laser over P2OS)")
    p.add_argument("--sick-baud", type=int, default=9600, choices=[9600, 19200, 38400, 500000],
                   help="the LMS's rate at power-up (a real one: 9600; the driver switches it)")
    p.add_argument("--map", default="corridor",
                   help="the building: a built-in name (corridor) or an ARIA .map / ROS .yaml file")
    p.add_argument("--robot", help="which robot: pursuer/N or evader/0 (its start pose; default pursuer/1)")
    p.add_argument("--robots", type=int, default=1, metavar="N",
                   help="N robots in one world on consecutive ports from --p2os's "
                   "(MobileSim's -r ... -r ...): pursuers 1..N-1 then the evader, the order pe-agent "
                   "team uses; they start 1 m apart "
                   "from the map's RobotHome, as MobileSim starts them")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise (and of a start without a home)")
    p.add_argument("--max-time", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    return p


def _stop_on_signals() -> threading.Event:
    ev = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda _s, _f: ev.set())
    return ev


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    try:
        p2os, sick = parse_port(args.p2os, "--p2os"), parse_port(args.sick, "--sick")
        robot = RobotId.parse(args.robot or "pursuer/1")
    except ValueError as e:
        p.error(str(e))
    if robot.role.value not in ("pursuer", "evader"):
        p.error(f"--robot must be pursuer/N or evader/0, not {args.robot!r}")
    if args.robots < 1:
        p.error("--robots must be at least 1")
    if args.robots > 1 and (args.robot is not None or sick.kind != "none" or p2os.kind != "tcp"):
        p.error("--robots N serves N P2OS robots on TCP ports (MobileSim's laser over P2OS): "
                "drop --robot and --sick, give --p2os tcp:PORT")
    robots = [robot] if args.robots == 1 else emulated_team(args.robots)
    if p2os.kind == "none" and sick.kind == "none":
        p.error("nothing to serve: give --p2os and/or --sick")
    if args.max_time is not None and args.max_time <= 0:
        p.error("--max-time must be positive")
    stop = _stop_on_signals()
    try:
        emu = Emulation(args.map, robots, args.seed)
    except (MapFormatError, OSError, ValueError) as e:
        print(f"pe-agent emulate: error: --map {args.map}: {e}", file=sys.stderr)
        return 2
    try:
        try:
            if p2os.kind != "none":
                for i, rid in enumerate(robots):
                    step = i if p2os.port else 0  # tcp:0: a free port each
                    emu.serve_p2os(PortSpec(p2os.kind, p2os.host, p2os.port + step), rid)
            if sick.kind != "none":
                emu.serve_sick(sick, args.sick_baud)
        except OSError as e:
            why = e.strerror or e
            print(f"pe-agent emulate: error: cannot serve ({why}); pick another port", file=sys.stderr)
            return 2
        emu.run()
        if len(robots) > 1:
            for rid in robots:
                s = emu.start_poses[rid]
                where = f"({s.x_m:.2f}, {s.y_m:.2f}, {np.degrees(s.theta_rad):.0f} deg)"
                print(f"P2OS robot {rid} on {args.map} at {where}: {emu.urls[f'p2os:{rid}']}", flush=True)
            print(f"try: pe-agent team --mobilesim {p2os.host}:{p2os.port} --pursuers {len(robots) - 1} "
                  f"--evaders 1 --map {args.map}", flush=True)
            print("serving until Ctrl-C", flush=True)
            stop.wait(args.max_time)
            emu.stop()
            for rid in robots:
                b = emu.world.robots[rid]
                print(f"{rid} drove {b.path_length_m:.2f} m, {b.wall_collisions} wall contacts", flush=True)
            return 0
        s = emu.start_pose
        where = f"({s.x_m:.2f}, {s.y_m:.2f}, {np.degrees(s.theta_rad):.0f} deg)"
        print(f"{robot} on {args.map} at {where}", flush=True)
        for kind, spec in (("p2os", p2os), ("sick", sick)):
            if kind in emu.urls:
                label = "P2OS robot" if kind == "p2os" else f"SICK LMS 200 (at {args.sick_baud} baud)"
                print(f"{label}: {emu.urls[kind]}", flush=True)
                if spec.kind == "tcp" and spec.host not in (LOOPBACK, "localhost"):
                    print(f"  warning: {spec.host} is not loopback: anyone who reaches it drives this robot",
                          flush=True)
        laser = emu.urls.get("sick", "mobilesim" if "p2os" in emu.urls else "none")
        if "p2os" in emu.urls:
            print(
                f"try: pe-agent --role {robot.role.value} --id {robot.number} --base {emu.urls['p2os']} "
                f"--laser {laser}" + (" --prior-map " + args.map if robot.role.value == "evader" else ""),
                flush=True,
            )
        print("serving until Ctrl-C", flush=True)
        stop.wait(args.max_time)
        emu.stop()
        body = emu.world.robots[robot]
        print(f"{robot} drove {body.path_length_m:.2f} m, {body.wall_collisions} wall contacts", flush=True)
        return 0
    finally:
        emu.stop()


if __name__ == "__main__":
    sys.exit(main())
