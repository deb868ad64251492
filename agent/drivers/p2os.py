"""The P2OS device drivers: the Pioneer base, MobileSim's simulated laser, and signal handling.

:class:`P2osBase` is the :class:`~agent.ports.BaseDriver` of a Pioneer 2DX (or MobileSim, or
``sim_agent.emulators.p2os``); :class:`MobileSimLaser` the :class:`~agent.ports.LaserDriver`
of MobileSim's laser. Both are views on one :class:`~agent.drivers.p2os_link.P2osConnection`
(the port, handshake, reader thread and reconnect); the packets come from ``agent.wire``.
Everything handed out is SI (m, m/s, rad, rad/s, V, s); the wire carries mm, mm/s, degrees
and firmware units.
"""

from __future__ import annotations

import logging
import math
import signal
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import replace
from types import FrameType
from typing import Any, Protocol

import numpy as np

from agent.drivers.p2os_link import ZERO_VELOCITY, P2osConfig, P2osConnection
from agent.types import BeamFlag, LaserScan, Odometry, Pose2, readonly
from agent.wire.mobilesim import decode_sim_laser, decode_simstat
from agent.wire.p2os import (
    ARG_INT,
    SIP_TYPES,
    Cmd,
    PacketType,
    RobotIdentity,
    build_packet,
    command,
    vel2,
    wheel_units,
)
from agent.wire.p2os_sip import Sip, SipOdometry, decode_sip

log = logging.getLogger(__name__)


def sim_set_pose_packet(pose: Pose2) -> bytes:
    """MobileSim's SIM_SET_POSE (224) for a true pose in the simulator's world frame: the type
    byte 0x3B, then x and y in mm and the heading in whole degrees as int32 little-endian (two's
    complement, unlike the 16-bit sign-and-magnitude ints of other commands)."""
    th_deg = round(math.degrees(math.remainder(pose.theta_rad, math.tau)))
    body = struct.pack("<iii", round(pose.x_m * 1000.0), round(pose.y_m * 1000.0), th_deg)
    return build_packet(bytes((Cmd.SIM_SET_POSE, ARG_INT)) + body)


def _clamp(value: float, limit: float) -> float:
    if not math.isfinite(value):
        return 0.0
    return max(-limit, min(limit, value))


class P2osBase:
    """The :class:`~agent.ports.BaseDriver` of a P2OS robot (or MobileSim).

    ``command_velocity`` clamps to the configured limits and sends VEL + RVEL (or VEL2) at
    once, coalescing bursts; unchanged commands are refreshed by the reader thread while the
    robot moves. Each SIP becomes one :class:`Odometry` (pose continuous across reconnects,
    stall = either wheel, battery in V, ``truth`` from SIMSTAT when ``sim_truth`` is set).
    """

    def __init__(
        self,
        source: P2osConnection | P2osConfig | str,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Wrap an existing connection (shared with other views) or own a new one.

        Args:
            source: a connection, or a config / URL for a connection this base owns and closes.
            clock: time source for a connection created here (stamps, keep-alive, deadman).
        """
        if isinstance(source, P2osConnection):
            self._conn, self._owns = source, False
        else:
            cfg = P2osConfig(source) if isinstance(source, str) else source
            self._conn, self._owns = P2osConnection(cfg, clock=clock), True
        cfg = self._conn.config
        self._cfg = cfg
        self._lock = threading.Lock()
        self._queue: deque[Odometry] = deque(maxlen=cfg.queue_size)
        self._odometry = SipOdometry(cfg.params)
        self._held: Odometry | None = None
        self._last_sip: Sip | None = None
        self._target = (0.0, 0.0)
        self._pending = False
        self._last_cmd_s = 0.0
        self._last_vel_tx_s = -math.inf
        self._closed = False
        self._removers = [
            self._conn.subscribe(SIP_TYPES, self._on_sip),
            self._conn.subscribe((PacketType.SIM_STAT,), self._on_simstat),
            self._conn.on_session(self._on_session),
            self._conn.on_tick(self._on_tick),
        ]

    @classmethod
    def open(
        cls, source: P2osConfig | str, *, clock: Callable[[], float] = time.monotonic, **overrides: Any
    ) -> P2osBase:
        """Make and connect a base that owns its connection: ``P2osBase.open("socket://...")``;
        ``clock`` as for the constructor."""
        cfg = (
            P2osConfig(source, **overrides)
            if isinstance(source, str)
            else replace(source, **overrides)
        )
        base = cls(cfg, clock=clock)
        try:
            base.connect()
        except BaseException:
            base.close()
            raise
        return base

    @property
    def connection(self) -> P2osConnection:
        """The underlying connection, to attach more views (e.g. :class:`MobileSimLaser`)."""
        return self._conn

    @property
    def identity(self) -> RobotIdentity | None:
        return self._conn.identity

    @property
    def fault(self) -> str | None:
        return "closed" if self._closed else self._conn.fault

    @property
    def last_sip(self) -> Sip | None:
        """The most recent SIP (flags, bumpers, sonar...) for diagnostics."""
        return self._last_sip

    def connect(self) -> RobotIdentity:
        """Connect the underlying connection (idempotent); see :meth:`P2osConnection.connect`."""
        return self._conn.connect()

    def command_velocity(self, v_mps: float, w_radps: float) -> None:
        """Ask for v (m/s) and w (rad/s, CCW+), clamped to the configured limits."""
        target = (_clamp(v_mps, self._cfg.max_v_mps), _clamp(w_radps, self._cfg.max_w_radps))
        now = self._conn.now()
        with self._lock:
            if self._closed:
                return
            self._last_cmd_s = now
            if target != self._target:
                self._target = target
                self._pending = True
            self._flush(now, force=False)

    def stop(self) -> None:
        """Command zero velocity now (no coalescing)."""
        with self._lock:
            self._target = (0.0, 0.0)
            self._pending = True
            self._flush(self._conn.now(), force=True)

    def estop(self) -> None:
        """Emergency stop (E_STOP: maximum deceleration) and a zero target."""
        with self._lock:
            self._target = (0.0, 0.0)
            self._pending = False
            self._last_vel_tx_s = self._conn.now()
        self._conn.send(command(Cmd.E_STOP))

    def sim_set_pose(self, pose: Pose2) -> bool:
        """Teleport the simulated robot to ``pose`` (world frame; MobileSim only: odometry is
        unchanged, a real robot ignores it). True if the packet went out."""
        return self._conn.send(sim_set_pose_packet(pose))

    def truth(self) -> Pose2 | None:
        """The simulator's latest ground-truth pose (needs SIMSTAT: ``sim_truth`` or a request)."""
        stat = self._conn.latest_sim_stat
        return None if stat is None else stat.truth

    def poll(self) -> list[Odometry]:
        """Odometry readings since the last poll, oldest first; never blocks."""
        out: list[Odometry] = []
        q = self._queue
        while q:
            out.append(q.popleft())
        return out

    def close(self) -> None:
        """Zero velocity, disable the motors and (if owned) close the connection. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._conn.send(ZERO_VELOCITY + command(Cmd.ENABLE, 0))
        for remove in self._removers:
            remove()
        if self._owns:
            self._conn.close()

    def __enter__(self) -> P2osBase:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reader-thread side -------------------------------------------------------------------

    def _velocity_packet(self) -> bytes:
        v, w = self._target
        if self._cfg.use_vel2:
            return vel2(*wheel_units(v, w, self._cfg.params))
        return command(Cmd.VEL, round(v * 1000.0)) + command(Cmd.RVEL, round(math.degrees(w)))

    def _flush(self, now: float, *, force: bool) -> None:
        """Send the pending target unless one went out less than the coalescing interval ago."""
        if not self._pending:
            return
        if not force and now - self._last_vel_tx_s < self._cfg.min_command_interval_s:
            return
        if self._conn.send(self._velocity_packet()):
            self._pending = False
            self._last_vel_tx_s = now

    def _on_tick(self, now: float) -> None:
        cfg = self._cfg
        with self._lock:
            if self._closed:
                return
            moving_cmd = self._target != (0.0, 0.0)
            timeout = cfg.command_timeout_s
            if moving_cmd and timeout is not None and now - self._last_cmd_s > timeout:
                log.warning(
                    "no velocity command for %.1f s: stopping the robot", now - self._last_cmd_s
                )
                self._target = (0.0, 0.0)
                self._pending = True
            if self._pending:
                self._flush(now, force=False)
                return
            sip = self._last_sip
            robot_moving = sip is not None and (sip.left_raw != 0 or sip.right_raw != 0)
            if (moving_cmd or robot_moving) and now - self._last_vel_tx_s >= cfg.keepalive_s:
                self._pending = True
                self._flush(now, force=True)

    def _on_session(self) -> None:
        with self._lock:
            self._odometry.rebase()
            self._target = (0.0, 0.0)
            self._pending = False
            self._held = None

    def _on_sip(self, payload: bytes, stamp_s: float) -> None:
        sip = decode_sip(payload, self._cfg.params)
        with self._lock:
            x, y, theta = self._odometry.update(sip)
            self._last_sip = sip
            odo = Odometry(
                stamp_s=stamp_s,
                pose=Pose2(x, y, theta),
                v_mps=sip.v_mps,
                w_radps=sip.w_radps,
                stalled=sip.stall_left or sip.stall_right,
                battery_v=sip.battery_v,
            )
            if not self._cfg.sim_truth:
                self._queue.append(odo)
                return
            # SIMSTAT follows the SIP of the same cycle: hold the reading until it comes.
            if self._held is not None:
                self._queue.append(self._held)
            self._held = odo

    def _on_simstat(self, payload: bytes, stamp_s: float) -> None:
        truth = decode_simstat(payload).truth
        with self._lock:
            if self._held is not None:
                self._queue.append(replace(self._held, truth=truth))
                self._held = None


P2DX_LASER_MOUNT = Pose2(0.017, 0.008, 0.0)
"""Where MobileSim's p2dx model carries its SICK laser (x, y in m on the robot)."""


class MobileSimLaser:
    """The :class:`~agent.ports.LaserDriver` of MobileSim's simulated SICK laser.

    Shares a :class:`P2osConnection` with the base. Each session sets the field of view and
    resolution (SIM_LRF_SET_FOV_START/END, SIM_LRF_SET_RES) and enables the stream
    (SIM_LRF_ENABLE 1 for 0x60 packets, 2 for 0x61). Readings are assembled into one
    :class:`LaserScan` per scan; beams at or beyond ``max_range_m`` are flagged NO_RETURN.
    While the session is up, no complete scan for ``stale_after_s`` (on the connection's clock)
    is a fault at once: the robot must not drive on an old clearance (MobileSim sends a scan
    every 100 ms cycle).
    """

    def __init__(
        self,
        connection: P2osConnection,
        *,
        extended: bool = False,
        fov_deg: float = 180.0,
        resolution_deg: float = 1.0,
        max_range_m: float = 32.767,
        mount: Pose2 = P2DX_LASER_MOUNT,
        queue_size: int = 16,
        stale_after_s: float = 0.3,
    ) -> None:
        if not 0.0 < resolution_deg <= fov_deg <= 360.0:
            raise ValueError("need 0 < resolution_deg <= fov_deg <= 360")
        self._conn = connection
        self._extended = extended
        self._fov_deg = fov_deg
        self._res_deg = resolution_deg
        self._max_range_m = max_range_m
        self._mount = mount
        self._queue: deque[LaserScan] = deque(maxlen=queue_size)
        self._lock = threading.Lock()
        self._parts: list[int] | None = None
        self._next = 0
        self._closed = False
        self._stale_after_s = stale_after_s
        self._fresh_until = math.inf  # connection time after which the newest scan is stale
        self.incomplete_scans = 0
        self._removers = [
            connection.subscribe((PacketType.SIM_LASER, PacketType.SIM_LASER_EXT), self._on_chunk),
            connection.on_session(self._on_session),
        ]

    @property
    def fault(self) -> str | None:
        if self._closed:
            return "closed"
        fault = self._conn.fault
        if fault is None and (late := self._conn.now() - self._fresh_until) > 0.0:
            return f"stale laser: no scan for {late + self._stale_after_s:.2f} s"
        return fault

    def poll(self) -> list[LaserScan]:
        """Complete scans since the last poll, oldest first; never blocks."""
        out: list[LaserScan] = []
        while self._queue:
            out.append(self._queue.popleft())
        return out

    def close(self) -> None:
        """Stop the laser stream; the connection stays open for the other views. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._conn.send(command(Cmd.SIM_LRF_ENABLE, 0))
        for remove in self._removers:
            remove()

    def _on_session(self) -> None:
        with self._lock:
            self._parts = None
        self._fresh_until = self._conn.now() + self._stale_after_s  # the first scan is due
        half = self._fov_deg / 2.0
        self._conn.send(
            command(Cmd.SIM_LRF_SET_FOV_START, round(-half))
            + command(Cmd.SIM_LRF_SET_FOV_END, round(half))
            + command(Cmd.SIM_LRF_SET_RES, round(self._res_deg * 100.0))
            + command(Cmd.SIM_LRF_ENABLE, 2 if self._extended else 1)
        )

    def _on_chunk(self, payload: bytes, stamp_s: float) -> None:
        chunk = decode_sim_laser(payload)
        with self._lock:
            if chunk.first == 0:
                if self._parts is not None:
                    self.incomplete_scans += 1
                self._parts = []
            elif self._parts is None or chunk.first != len(self._parts):
                if self._parts is not None:
                    self.incomplete_scans += 1
                self._parts = None
                return
            self._parts.extend(chunk.ranges_mm)
            if len(self._parts) < chunk.total:
                return
            ranges_mm, self._parts = self._parts[: chunk.total], None
        self._queue.append(self._scan(ranges_mm, stamp_s))
        self._fresh_until = self._conn.now() + self._stale_after_s

    def _scan(self, ranges_mm: list[int], stamp_s: float) -> LaserScan:
        ranges = np.asarray(ranges_mm, dtype=np.float64) / 1000.0
        no_return = ranges >= self._max_range_m
        ranges[no_return] = self._max_range_m
        flags = np.where(no_return, BeamFlag.NO_RETURN, BeamFlag.OK).astype(np.uint8)
        flags.flags.writeable = False
        return LaserScan(
            stamp_s=stamp_s,
            angle_min_rad=math.radians(-self._fov_deg / 2.0),
            angle_increment_rad=math.radians(self._res_deg),
            ranges_m=readonly(ranges),
            max_range_m=self._max_range_m,
            flags=flags,
            mount=self._mount,
        )


class _Closeable(Protocol):
    def close(self) -> None: ...


def close_on_signals(
    *closeables: _Closeable,
    signums: Iterable[int] = (signal.SIGTERM, signal.SIGHUP),
) -> Callable[[], None]:
    """Close drivers (robot stopped, motors off, CLOSE sent) when a signal arrives.

    After closing, the previous handler gets the signal, so the process still terminates the
    way it would have. Ctrl-C needs no handler: KeyboardInterrupt unwinds through the drivers'
    context managers. Main thread only. Returns a function restoring the previous handlers.
    """
    previous: dict[int, Any] = {}

    def restore() -> None:
        for signum, old in previous.items():
            signal.signal(signum, old if old is not None else signal.SIG_DFL)

    def handler(signum: int, _frame: FrameType | None) -> None:
        log.warning("signal %d: stopping the robot", signum)
        for c in closeables:
            try:
                c.close()
            except Exception:
                log.exception("closing %r on signal %d failed", c, signum)
        restore()
        signal.raise_signal(signum)

    for s in signums:
        previous[s] = signal.signal(s, handler)
    return restore
