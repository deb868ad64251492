"""The world process of a multi-process simulation (``pe-agent --sim --world-only``).

It owns the ground truth and the referee, serves every robot's simulated sensors over Zenoh
each 100 ms cycle (paced to wall time times ``sim.speed``), applies the velocity commands the
robots' simulated drivers send, and publishes a status summary every simulated second for
launchers and dashboards. It starts the clock once every robot's liveliness token is up, and
takes a robot out of the game when its token disappears.

No received message can stop it: whatever a callback, the decoder or the referee raises on
one message is caught, counted (``invalid_messages``, ``failed_messages`` in the result's
``extra``) and logged once.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import zenoh

from agent.config import Config
from agent.maps.loader import load_map
from agent.protocol import keys
from agent.protocol import messages as wire
from agent.transport.zenoh_bus import wait_for_tokens
from agent.types import RobotId, Role
from sim_agent.drivers.sensor_frames import FrameError, SensorFrame, decode_command, encode_frame
from sim_agent.emulators.p2os import P2osEmulator
from sim_agent.emulators.sick_lms import SickLmsEmulator
from sim_agent.world import scenario
from sim_agent.world.port import WorldRobotPort
from sim_agent.world.referee import GameResult, Referee
from sim_agent.world.simulator import DT_S, World

log = logging.getLogger(__name__)

STOP_POLL_S = 0.2
"""How often a wait for the robots looks at its stop event (s): Ctrl-C answered at once."""


class WorldServer:
    """Runs one simulated game over an open Zenoh session."""

    def __init__(
        self, config: Config, session: zenoh.Session, world_viz: Callable[[World], None] | None = None
    ) -> None:
        self.config = config
        self.session = session
        self.game = config.game.game_id
        grid = load_map(config.game.map, config.sim.map_resolution_m)
        rng = np.random.default_rng(config.sim.seed)
        robots = scenario.game_team(config)
        self.starts = scenario.start_poses(
            grid, robots, rng, config.robot.radius_m, config.game.clearance_margin_m
        )
        self.world = World(grid, [(r, self.starts[r]) for r in robots], config.sim, config.robot, rng,
                           config.game.marker_hues)
        self.referee = Referee(config, self.world, config.game.map, self.starts)
        self.world_viz = world_viz
        self._world_lock = threading.Lock()
        self._emulators: list[P2osEmulator | SickLmsEmulator] = []
        self.ports: dict[RobotId, dict[str, str]] = {r: {} for r in robots}
        self._start_emulators()
        self._lock = threading.Lock()
        self._commands: deque[tuple[RobotId, bytes]] = deque(maxlen=4096)
        self._msgs: deque[bytes] = deque(maxlen=4096)
        self._lost: deque[RobotId] = deque(maxlen=64)
        self.invalid = 0
        self.failed = 0  # messages whose handling raised (callbacks, referee): contained, counted
        self._pubs = {
            r: session.declare_publisher(keys.sim_topic(self.game, r, "sensors"), express=True)
            for r in robots
        }
        self._status = session.declare_publisher(keys.sim_status(self.game))
        self._events = session.declare_publisher(
            keys.events(self.game), congestion_control=zenoh.CongestionControl.BLOCK, express=True
        )
        self._subs = [
            session.declare_subscriber(f"{keys.ROOT}/{self.game}/sim/*/*/cmd", self._on_cmd),
            session.declare_subscriber(keys.all_robots_topic(self.game, "state"), self._on_msg),
            # the pursuers' maps, for the referee's explored fraction
            session.declare_subscriber(keys.all_robots_topic(self.game, "map"), self._on_msg),
            session.declare_subscriber(keys.events(self.game), self._on_msg),
            session.liveliness().declare_subscriber(keys.alive_all(self.game), self._on_alive),
        ]

    def _start_emulators(self) -> None:
        """Serve each robot's base over P2OS and/or its laser as a SICK LMS, on loopback."""
        sim = self.config.sim
        for rid in self.world.robots:
            port = WorldRobotPort(self.world, rid, self._world_lock)
            if sim.base == "p2os":
                # the emulator runs on wall time: its SIP cycle and watchdog follow the sim speed
                emu = P2osEmulator(
                    port,
                    transport="tcp",
                    max_v_mps=self.config.robot.max_v_mps,
                    max_w_radps=self.config.robot.max_w_radps,
                    sip_period_s=DT_S / sim.speed,
                    watchdog_s=sim.watchdog_s / sim.speed,
                )
                emu.start()
                self._emulators.append(emu)
                self.ports[rid]["base"] = emu.url
                if sim.laser == "mobilesim":
                    self.ports[rid]["laser"] = "mobilesim"
            if sim.laser == "sick":
                lms = SickLmsEmulator(port, baud=9600, speedup=sim.speed)
                lms.start_tcp()
                self._emulators.append(lms)
                self.ports[rid]["laser"] = lms.url

    def _contain(self, what: str, e: BaseException) -> None:
        """Count a failure on one message; log the first (a flood must not flood the log)."""
        with self._lock:
            self.failed += 1
            first = self.failed == 1
        if first:
            log.warning("%s failed on a message (%s: %.200s); such failures are counted",
                        what, type(e).__name__, e)

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        try:
            rid = keys.robot_from_key(str(sample.key_expr))
            if rid is not None:
                payload = sample.payload.to_bytes()
                with self._lock:
                    self._commands.append((rid, payload))
        except Exception as e:
            self._contain("command callback", e)

    def _on_msg(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload.to_bytes()
            with self._lock:
                self._msgs.append(payload)
        except Exception as e:
            self._contain("message callback", e)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            rid = keys.robot_from_key(str(sample.key_expr))
            if rid is not None and sample.kind == zenoh.SampleKind.DELETE:
                with self._lock:
                    self._lost.append(rid)
        except Exception as e:
            self._contain("liveliness callback", e)

    def wait_for_robots(self, timeout_s: float, stop: threading.Event | None = None) -> set[RobotId]:
        """Block until every robot's agent is up, ``timeout_s`` passes or ``stop`` is set (a
        signal handler's event: checked every STOP_POLL_S, since a signal does not end a wait);
        returns the missing ones (empty = all)."""
        expected = set(self.world.robots)
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            wait_s = remaining if stop is None else min(remaining, STOP_POLL_S)
            seen = wait_for_tokens(self.session, self.game, expected, wait_s)
            if expected <= seen or wait_s >= remaining or (stop is not None and stop.is_set()):
                return expected - seen

    def _apply_inputs(self) -> None:
        with self._lock:
            cmds, msgs, lost = list(self._commands), list(self._msgs), list(self._lost)
            self._commands.clear()
            self._msgs.clear()
            self._lost.clear()
        for rid, payload in cmds:
            if rid not in self.world.robots:
                continue
            try:
                vel, pan = decode_command(payload)
            except FrameError:
                self.invalid += 1
                continue
            except Exception as e:  # the codec's own error is FrameError; anything else is contained
                self._contain("command decoder", e)
                continue
            with self._world_lock:
                # robots on the P2OS emulator take their velocity from it, not from here
                if vel is not None and "base" not in self.ports[rid]:
                    self.world.command(rid, *vel)
                if pan is not None:
                    self.world.set_camera_pan(rid, pan)
        for payload in msgs:
            try:
                msg = wire.decode(payload, self.game)
            except wire.MessageError:
                self.invalid += 1
                continue
            except Exception as e:  # decode raises only MessageError; this is the last guard
                self._contain("message decoder", e)
                continue
            try:
                self.referee.observe([msg])
            except Exception as e:
                self._contain("referee", e)
        for rid in lost:
            if self.referee.over is None and rid in self.world.robots and self.world.robots[rid].active:
                log.warning("%s left the game (liveliness token gone)", rid)
                with self._world_lock:
                    self.world.deactivate(rid)

    def _publish_frames(self) -> None:
        w = self.world
        laser, camera = w.laser_due(), w.camera_due()
        frames = []
        with self._world_lock:
            for rid in self._pubs:
                if not w.robots[rid].active and rid not in w.left:  # a captured evader hears its end
                    continue
                scan = w.scan(rid) if laser else None  # also feeds the laser emulators
                frames.append(
                    (
                        rid,
                        SensorFrame(
                            w.time_s,
                            self.starts[rid],
                            w.odometry(rid),
                            scan if self.config.sim.laser == "sim" else None,
                            w.camera(rid) if camera and rid.role is Role.PURSUER else None,
                            self.ports[rid],
                        ),
                    )
                )
        for rid, frame in frames:
            self._pubs[rid].put(encode_frame(frame))

    def status(self, result: GameResult | None = None) -> dict[str, Any]:
        w = self.world
        return {
            "v": 1,
            "t": w.time_s,
            "phases": {str(k): v for k, v in self.referee.phases.items()},
            "dist": {str(k): round(v, 2) for k, v in w.evader_distances().items()},
            "active": [str(r) for r, s in w.robots.items() if s.active],
            "path_m": {str(r): round(s.path_length_m, 2) for r, s in w.robots.items()},
            "over": self.referee.over is not None,
            # exploration-only games score the team map every cycle anyway (lazily, on new maps)
            "explored": round(self.referee.coverage.fraction(), 3) if self.referee.explore else None,
            "result": result.to_json() if result else None,
        }

    def run(
        self, stop: threading.Event, on_status: Callable[[dict[str, Any]], None] | None = None
    ) -> GameResult:
        """Play the game at ``sim.speed`` times wall time until it ends or ``stop`` is set;
        ``on_status`` gets every status message (once a simulated second), e.g. for progress."""
        period = DT_S / self.config.sim.speed
        self._publish_frames()
        t0 = time.monotonic()
        k = 0
        linger = 0
        while not stop.is_set():
            k += 1
            delay = t0 + k * period - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            self._apply_inputs()
            if self.referee.over is not None:
                linger += 1
                if linger > 3:  # the robots heard it and stopped where they were
                    break
            with self._world_lock:
                self.world.step()
            over = self.referee.check()
            if over is not None:  # time-out or explored: the world tells every agent
                self._events.put(wire.encode(over, self.game))
            self._publish_frames()
            if self.world_viz is not None:
                self.world_viz(self.world)
            if self.world.steps % 10 == 0:
                status = self.status()
                self._status.put(msgpack.packb(status, use_bin_type=True))
                if on_status is not None:
                    on_status(status)
        result = self.referee.result()
        result.extra["invalid_messages"] = self.invalid
        if self.failed:
            result.extra["failed_messages"] = self.failed
        self._status.put(msgpack.packb(self.status(result), use_bin_type=True))
        return result

    def close(self) -> None:
        for emu in self._emulators:
            try:
                emu.stop()
            except Exception:
                log.debug("emulator stop failed", exc_info=True)
        for s in self._subs:
            try:
                s.undeclare()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped
            except Exception:
                log.debug("undeclare failed", exc_info=True)
