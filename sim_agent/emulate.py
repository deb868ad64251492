"""``pe-agent emulate`` (or ``python -m sim_agent.emulate``): a stand-in robot on TCP ports.

    pe-agent emulate --p2os tcp:8101 --sick tcp:8102 --map corridor
    pe-agent --role pursuer --id 1 --base socket://127.0.0.1:8101 --laser socket://127.0.0.1:8102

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
``RobotHome`` named after it (``pursuer1``), as MobileSim does. Runs until Ctrl-C or SIGTERM
(or ``--max-time`` seconds). Exit codes: 0 stopped, 2 a bad argument, map or busy port.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from agent.config import load_config
from agent.errors import MapFormatError
from agent.maps.loader import load_map
from agent.types import RobotId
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


class Emulation:
    """The world of one robot, its physics thread and its emulators."""

    def __init__(self, map_spec: str, robot: RobotId, seed: int) -> None:
        config = load_config(None)
        grid = load_map(map_spec, config.sim.map_resolution_m)
        rng = np.random.default_rng(seed)
        start = scenario.start_poses(grid, [robot], rng, config.robot.radius_m)[robot]
        self.config, self.robot, self.start_pose = config, robot, start
        self.world = World(grid, [(robot, start)], config.sim, config.robot, rng)
        self.lock = threading.Lock()
        self.port = WorldRobotPort(self.world, robot, self.lock)
        self.emulators: list[P2osEmulator | SickLmsEmulator] = []
        self.urls: dict[str, str] = {}
        self._stop = threading.Event()
        self._physics: threading.Thread | None = None

    def serve_p2os(self, spec: PortSpec) -> str:
        r = self.config.robot
        emu = P2osEmulator(
            self.port,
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
        self.urls["p2os"] = emu.url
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
        w, rid = self.world, self.robot
        with self.lock:
            w.scan(rid)  # a scan from the first moment: the drivers never wait for physics
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            with self.lock:
                w.step()
                if w.laser_due():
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
    p.add_argument("--robot", default="pursuer/1", help="which robot: pursuer/N or evader/0 (its start pose)")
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
        robot = RobotId.parse(args.robot)
    except ValueError as e:
        p.error(str(e))
    if robot.role.value not in ("pursuer", "evader"):
        p.error(f"--robot must be pursuer/N or evader/0, not {args.robot!r}")
    if p2os.kind == "none" and sick.kind == "none":
        p.error("nothing to serve: give --p2os and/or --sick")
    if args.max_time is not None and args.max_time <= 0:
        p.error("--max-time must be positive")
    stop = _stop_on_signals()
    try:
        emu = Emulation(args.map, robot, args.seed)
    except (MapFormatError, OSError, ValueError) as e:
        print(f"pe-agent emulate: error: --map {args.map}: {e}", file=sys.stderr)
        return 2
    try:
        try:
            if p2os.kind != "none":
                emu.serve_p2os(p2os)
            if sick.kind != "none":
                emu.serve_sick(sick, args.sick_baud)
        except OSError as e:
            why = e.strerror or e
            print(f"pe-agent emulate: error: cannot serve ({why}); pick another port", file=sys.stderr)
            return 2
        emu.run()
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
