"""A Pioneer 2DX that speaks P2OS byte for byte, backed by a simulated robot.

One :class:`P2osEmulator` serves one :class:`~sim_agent.emulators.robot_port.SimRobotPort` over TCP
(like MobileSim: one port per robot, loopback only) or over a pseudo-terminal (like the
robot's serial cable), so the real driver in ``agent.drivers.p2os`` runs unchanged against it.

Behaviour follows MobileSim where it is documented (``mobilesim.md``): the SYNC0/1/2
handshake with the client's number adopted out of sequence; commands accepted after SYNC2;
SIPs every cycle after OPEN; motors disabled at every session start and motion commands
dropped (not latched) while they are off; VEL/RVEL clamped to the model's limits; ESTOP
ignoring motion until the robot has stopped; CLOSE ending the session (and the TCP link);
the simulated laser (0x60/0x61 packets after the SIP) and SIMSTAT ground truth (0x62).
Unlike MobileSim, and like real P2OS firmware, the 2 s watchdog is enforced: a silent client
gets its robot stopped. Differences from MobileSim worth knowing: heading is not quantised to
whole degrees, SIPs are typed 0x33 while moving (as a real P2OS does), there is no sonar
(count 0). SIM_SET_POSE teleports the true pose as MobileSim does (odometry unchanged, the
next 0x61 laser packet flags "moved") when the robot's port can teleport
(:class:`~sim_agent.emulators.robot_port.TeleportPort`; otherwise it is ignored); SIM_RESET is
ignored. TTY2 bytes can be answered by an optional AUX1 device function (a PTZ camera fake),
returned by GETAUX.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import select
import socket
import struct
import threading
import time
import tty
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType, TracebackType
from typing import Literal

from agent.types import Pose2
from agent.wire.p2os import MAX_PAYLOAD, P2DX, Cmd, PacketReader, RobotParams, build_packet
from sim_agent.emulators.p2os_readings import MOVING_EPS, laser_ranges_mm, simstat_reading, sip_reading
from sim_agent.emulators.p2os_robot_side import (
    Command,
    decode_command,
    encode_config,
    encode_seraux,
    encode_sim_laser,
    encode_simstat,
    encode_sip,
    encode_sync2,
    vel2_units,
)
from sim_agent.emulators.robot_port import SimRobotPort, TeleportPort

log = logging.getLogger(__name__)

_ESTOP_ALT = 57
"""MobileSim also treats command 57 as ESTOP."""


@dataclass(frozen=True, slots=True)
class EmulatorStats:
    """A snapshot of the emulator for tests: what the client made the robot do."""

    client_connected: bool
    sessions: int
    opened: bool
    motors_enabled: bool
    watchdog_trips: int
    packets: int
    bad_packets: int
    commands: Mapping[int, int]
    laser_mode: int
    target_v_mps: float
    target_w_radps: float
    recent: tuple[tuple[float, Command], ...]
    """The last commands received, as (receive time, command), oldest first."""


@dataclass(slots=True)
class _Session:
    """Per-session robot state; a fresh one at every connect, SYNC2 and CLOSE."""

    phase: int = 0
    """Next SYNC number expected; 3 once the handshake is done."""
    opened: bool = False
    motors: bool = False
    sonar: bool = True
    estop: bool = False
    v_mps: float = 0.0
    w_radps: float = 0.0
    laser_mode: int = 0
    laser_start_deg: float = -90.0
    laser_end_deg: float = 90.0
    laser_res_deg: float = 1.0
    simstat_mode: int = 0
    simstat_once: bool = False
    digout: int = 0xFF
    battery_dv: int | None = None
    origin: Pose2 = field(default_factory=lambda: Pose2(0.0, 0.0, 0.0))
    last_rx_s: float = 0.0
    watchdog_tripped: bool = False
    next_sip_s: float = 0.0
    last_cycle_s: float = 0.0
    last_scan_stamp_s: float | None = None
    aux: bytearray = field(default_factory=bytearray)


class P2osEmulator:
    """Serve one simulated robot as a P2OS peer over TCP (127.0.0.1) or a pty.

    Use as a context manager or with :meth:`start` / :meth:`stop`; it can be started again
    after stopping (TCP keeps its port, so a driver reconnects to the same URL; a pty gets a new
    device path). Connect a driver to :attr:`url`.
    """

    def __init__(
        self,
        robot: SimRobotPort,
        *,
        transport: Literal["tcp", "pty"] = "tcp",
        host: str = "127.0.0.1",
        tcp_port: int = 0,
        name: str = "MobileSim",
        robot_class: str = "Pioneer",
        subclass: str = "p2dx",
        sip_period_s: float = 0.1,
        watchdog_s: float = 2.0,
        max_v_mps: float = 0.75,
        max_w_radps: float = math.radians(100.0),
        params: RobotParams = P2DX,
        aux1: Callable[[bytes], bytes] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Prepare (no I/O until :meth:`start`).

        Args:
            robot: the simulated robot to drive and read.
            transport: ``"tcp"`` (MobileSim-like socket) or ``"pty"`` (a serial line).
            host, tcp_port: where to listen; port 0 picks a free one (see :attr:`address`).
            name, robot_class, subclass: the SYNC2 reply (MobileSim says ``MobileSim``).
            sip_period_s: SIP cycle (100 ms on P2OS and MobileSim).
            watchdog_s: stop the robot after this much client silence (P2OS default 2 s).
            max_v_mps, max_w_radps: the model's velocity limits (MobileSim p2dx: 0.75 m/s,
                about 100 deg/s); larger commands are clamped.
            params: firmware unit conversions for the SIP.
            aux1: device on AUX1: called with each TTY2 block, returns the bytes it answers
                (buffered for GETAUX, like the firmware). None ignores TTY2 as MobileSim does.
            clock: time source for the cycle and the watchdog.
        """
        if transport not in ("tcp", "pty"):
            raise ValueError(f"transport must be 'tcp' or 'pty', not {transport!r}")
        self._robot = robot
        self._transport = transport
        self._host = host
        self._tcp_port = tcp_port
        self._identity = encode_sync2(name, robot_class, subclass)
        self._config = encode_config(robot_type=robot_class, subtype=subclass, name=name)
        self._period_s = sip_period_s
        self._watchdog_s = watchdog_s
        self._max_v = max_v_mps
        self._max_w = max_w_radps
        self._params = params
        self._aux1 = aux1
        self._clock = clock
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._drop = threading.Event()
        self._drop_reason = ""
        self._thread: threading.Thread | None = None
        self._listener: socket.socket | None = None
        self._client: socket.socket | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._pty_path: str | None = None
        self._reader = PacketReader()
        self._s = _Session()
        self._sessions = 0
        self._watchdog_trips = 0
        self._commands: Counter[int] = Counter()
        self._recent: deque[tuple[float, Command]] = deque(maxlen=64)
        self._muted = False
        self._moved = False
        """Teleported since the last laser packet (MobileSim keeps it with the robot, not the
        session: the first packet of the next client still says so)."""
        self.teleports = 0

    # -- lifecycle ----------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """The bound TCP (host, port); valid after :meth:`start`."""
        if self._transport != "tcp" or self._tcp_port == 0:
            raise RuntimeError("the emulator is not listening on TCP (start it first)")
        return self._host, self._tcp_port

    @property
    def url(self) -> str:
        """What to give the driver: ``socket://127.0.0.1:PORT`` or the pty's device path."""
        if self._transport == "pty":
            if self._pty_path is None:
                raise RuntimeError("the emulator's pty exists only while it runs")
            return self._pty_path
        host, port = self.address
        return f"socket://{host}:{port}"

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> P2osEmulator:
        """Listen (or open the pty) and serve from a background thread. Idempotent."""
        if self.running:
            return self
        self._stop.clear()
        self._drop.clear()
        if self._transport == "tcp":
            listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                listener.bind((self._host, self._tcp_port))
            except OSError:
                listener.close()
                raise
            listener.listen(1)
            self._tcp_port = listener.getsockname()[1]
            self._listener = listener
        else:
            master, slave = os.openpty()
            tty.setraw(slave)
            os.set_blocking(master, False)
            self._master, self._slave = master, slave
            self._pty_path = os.ttyname(slave)
            self._new_link()
        self._thread = threading.Thread(target=self._serve, name="p2os-emulator", daemon=True)
        self._thread.start()
        log.info("P2OS emulator for %s serving at %s", self._robot.name, self.url)
        return self

    def stop(self) -> None:
        """Stop serving, drop the client, stop the robot. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._end_link("emulator stopped")
        for sock in (self._listener,):
            if sock is not None:
                sock.close()
        self._listener = None
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        self._pty_path = None

    def mute(self, muted: bool = True) -> None:
        """Stop (or resume) sending while still obeying commands: a robot whose transmit line
        broke. Lets tests exercise the driver's link-loss path while the robot still listens."""
        self._muted = muted

    def drop_client(self) -> None:
        """Cut the TCP link abruptly (no CLOSE), as a crashed network would."""
        self._drop_reason = "dropped on purpose"
        self._drop.set()

    def __enter__(self) -> P2osEmulator:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def stats(self) -> EmulatorStats:
        with self._lock:
            s = self._s
            return EmulatorStats(
                client_connected=self._client is not None or self._transport == "pty",
                sessions=self._sessions,
                opened=s.opened,
                motors_enabled=s.motors,
                watchdog_trips=self._watchdog_trips,
                packets=self._reader.packets,
                bad_packets=self._reader.bad_checksum + self._reader.bad_length,
                commands=MappingProxyType(dict(self._commands)),
                laser_mode=s.laser_mode,
                target_v_mps=s.v_mps,
                target_w_radps=s.w_radps,
                recent=tuple(self._recent),
            )

    # -- serving thread -----------------------------------------------------------------------

    def _serve(self) -> None:
        while not self._stop.is_set():
            if self._drop.is_set():
                self._drop.clear()
                self._end_link(self._drop_reason)
            readable = self._readable()
            timeout = 0.05
            with self._lock:
                if self._s.opened:
                    timeout = max(0.0, min(timeout, self._s.next_sip_s - self._clock()))
            try:
                ready, _, _ = select.select(readable, [], [], timeout)
            except (OSError, ValueError):
                return
            for r in ready:
                if r is self._listener:
                    self._accept()
                else:
                    self._receive()
            with self._lock:
                self._periodic(self._clock())

    def _readable(self) -> list[socket.socket | int]:
        if self._transport == "pty":
            return [] if self._master is None else [self._master]
        out: list[socket.socket | int] = []
        if self._listener is not None:
            out.append(self._listener)
        if self._client is not None:
            out.append(self._client)
        return out

    def _accept(self) -> None:
        assert self._listener is not None
        try:
            conn, peer = self._listener.accept()
        except OSError:
            return
        if self._client is not None:
            log.warning("refusing a second client %s: one client per robot port", peer)
            conn.close()
            return
        conn.settimeout(1.0)
        self._client = conn
        self._new_link()
        log.info("P2OS emulator: client %s connected", peer)

    def _receive(self) -> None:
        try:
            if self._transport == "tcp":
                assert self._client is not None
                data = self._client.recv(4096)
                if not data:
                    self._end_link("client disconnected")
                    return
            else:
                assert self._master is not None
                data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            self._end_link(f"read failed: {e}")
            return
        with self._lock:
            now = self._clock()
            for payload in self._reader.feed(data):
                try:
                    self._handle(payload, now)
                except Exception:  # a bad command must not take the robot down
                    log.exception("P2OS emulator failed on packet %s", payload.hex())

    def _send(self, data: bytes) -> None:
        if self._muted:
            return
        if self._transport == "tcp":
            if self._client is None:
                return
            try:
                self._client.sendall(data)
            except OSError as e:
                self._end_link(f"write failed: {e}")
            return
        if self._master is None:
            return
        view = memoryview(data)
        while view:
            try:
                written = os.write(self._master, view)
            except BlockingIOError:
                return  # nobody reads the line: the bytes are lost, as on a real cable
            except OSError as e:
                log.debug("pty write failed: %s", e)
                return
            view = view[written:]

    def _new_link(self) -> None:
        with self._lock:
            self._reader.reset()
            self._s = _Session(last_rx_s=self._clock())

    def _end_link(self, reason: str) -> None:
        """The session ends with the link: robot stopped, motors off (MobileSim's rule)."""
        with self._lock:
            had_session = self._s.phase == 3
            self._robot.command(0.0, 0.0)
            self._s = _Session(last_rx_s=self._clock())
            self._reader.reset()
        if self._client is not None:
            with contextlib.suppress(OSError):
                self._client.close()
            self._client = None
            log.info("P2OS emulator: link closed (%s)", reason)
        elif had_session:
            log.info("P2OS emulator: session ended (%s)", reason)

    # -- protocol (called with the lock held) -------------------------------------------------

    def _handle(self, payload: bytes, now: float) -> None:
        cmd = decode_command(payload)
        s = self._s
        s.last_rx_s = now
        if s.watchdog_tripped:
            s.watchdog_tripped = False
            log.info("P2OS emulator: client is back, watchdog cleared")
        self._commands[cmd.number] += 1
        self._recent.append((now, cmd))
        n = cmd.number
        if s.phase < 3:
            if n in (Cmd.SYNC0, Cmd.SYNC1, Cmd.SYNC2):
                self._sync(n, now)
            return
        value = cmd.value
        if n == Cmd.PULSE:
            return
        if n == Cmd.OPEN:
            if not s.opened:
                s.opened = True
                s.next_sip_s = now + self._period_s
                s.last_cycle_s = now
        elif n == Cmd.CLOSE:
            self._robot.command(0.0, 0.0)
            self._s = _Session(last_rx_s=now)
            if self._transport == "tcp":
                self._drop_reason = "client sent CLOSE"
                self._drop.set()  # MobileSim closes the socket after CLOSE
        elif n == Cmd.ENABLE:
            s.motors = bool(value)
            if not s.motors:
                self._set_motion(0.0, 0.0, force=True)
        elif n == Cmd.SETO:
            s.origin = self._robot.latest_odometry().pose
        elif n == Cmd.VEL and value is not None:
            self._set_motion(value / 1000.0, s.w_radps)
        elif n in (Cmd.RVEL, Cmd.ROTATE) and value is not None:
            self._set_motion(s.v_mps, math.radians(value))
        elif n == Cmd.VEL2 and value is not None:
            left, right = vel2_units(cmd)
            div = self._params.vel2_div_mmps
            v = 0.5 * (left + right) * div / 1000.0
            w = 0.5 * (right - left) * div * self._params.diff_conv_rad_per_mm
            self._set_motion(v, w)
        elif n == Cmd.STOP:
            self._set_motion(0.0, 0.0, force=True)
        elif n in (Cmd.E_STOP, _ESTOP_ALT):
            self._set_motion(0.0, 0.0, force=True)
            s.estop = True
        elif n == Cmd.SONAR and value is not None:
            s.sonar = bool(value)
        elif n == Cmd.CONFIG:
            self._send(build_packet(self._config))
        elif n in (Cmd.SIM_LRF_ENABLE, Cmd.OLD_LRF_ENABLE) and value is not None:
            s.laser_mode = value if value in (0, 1, 2) else 1
            s.last_scan_stamp_s = None
        elif n in (Cmd.SIM_LRF_SET_FOV_START, Cmd.OLD_LRF_CFG_START) and value is not None:
            s.laser_start_deg = float(value)
        elif n in (Cmd.SIM_LRF_SET_FOV_END, Cmd.OLD_LRF_CFG_END) and value is not None:
            s.laser_end_deg = float(value)
        elif n in (Cmd.SIM_LRF_SET_RES, Cmd.OLD_LRF_CFG_INC) and value is not None and value > 0:
            s.laser_res_deg = value / 100.0
        elif n == Cmd.SIM_STAT and value is not None:
            s.simstat_mode = 2 if value == 2 else 0
            s.simstat_once = value == 1
        elif n == Cmd.SIM_SET_POSE:
            self._teleport(cmd.raw)
        elif n == Cmd.DIGOUT and value is not None:
            mask, bits = (value >> 8) & 0xFF, value & 0xFF
            s.digout = (s.digout & ~mask & 0xFF) | (bits & mask)
        elif n == Cmd.BATTEST and value is not None:
            s.battery_dv = value or None
        elif n == Cmd.TTY2 and self._aux1 is not None:
            s.aux += self._aux1(cmd.data)
        elif n == Cmd.GETAUX and value is not None:
            if value <= 0:
                s.aux.clear()
            else:
                take = min(value, 200, MAX_PAYLOAD - 1, len(s.aux))
                data = bytes(s.aux[:take])
                del s.aux[:take]
                self._send(build_packet(encode_seraux(data)))
        else:
            log.debug("P2OS emulator ignores command %d", n)

    def _sync(self, n: int, now: float) -> None:
        """Echo SYNCn, adopting the client's number when it is out of sequence."""
        s = self._s
        if n != s.phase:
            log.warning("P2OS emulator: SYNC%d while expecting SYNC%d; adopting it", n, s.phase)
        if n < 2:
            s.phase = n + 1
            self._send(build_packet(bytes((n,))))
            return
        self._send(build_packet(self._identity))
        self._s = _Session(phase=3, last_rx_s=now, origin=self._robot.latest_odometry().pose)
        self._sessions += 1

    def _teleport(self, raw: bytes) -> None:
        """SIM_SET_POSE: type byte, then int32 x mm, y mm, heading deg (little-endian)."""
        if len(raw) < 13 or not isinstance(self._robot, TeleportPort):
            log.debug("P2OS emulator ignores SIM_SET_POSE (%d bytes)", len(raw))
            return
        x_mm, y_mm, th_deg = struct.unpack_from("<iii", raw, 1)
        self._robot.teleport(Pose2(x_mm / 1000.0, y_mm / 1000.0, math.radians(th_deg)))
        self._moved = True
        self.teleports += 1

    def _set_motion(self, v_mps: float, w_radps: float, *, force: bool = False) -> None:
        """Apply a motion command unless the motors are off or an ESTOP is still braking."""
        s = self._s
        if not force:
            if not s.motors:
                log.debug("P2OS emulator: motors disabled, motion command dropped")
                return
            if s.estop:
                odo = self._robot.latest_odometry()
                if abs(odo.v_mps) > MOVING_EPS or abs(odo.w_radps) > MOVING_EPS:
                    return
                s.estop = False
        s.v_mps = max(-self._max_v, min(self._max_v, v_mps))
        s.w_radps = max(-self._max_w, min(self._max_w, w_radps))
        self._robot.command(s.v_mps, s.w_radps)

    def _periodic(self, now: float) -> None:
        s = self._s
        if s.phase == 3 and not s.watchdog_tripped and now - s.last_rx_s > self._watchdog_s:
            s.watchdog_tripped = True
            self._watchdog_trips += 1
            log.warning("P2OS emulator: no client packet for %.1f s, stopping", self._watchdog_s)
            self._set_motion(0.0, 0.0, force=True)
        if s.opened and now >= s.next_sip_s:
            self._cycle(now)
            s.next_sip_s += self._period_s
            if s.next_sip_s <= now:
                s.next_sip_s = now + self._period_s

    def _cycle(self, now: float) -> None:
        """One P2OS cycle: the SIP, then the laser scan, then SIMSTAT (MobileSim's order)."""
        s = self._s
        odo = self._robot.latest_odometry()
        rel = s.origin.inverse().compose(odo.pose)
        sip = sip_reading(
            odo, rel, self._params, motors=s.motors, sonar=s.sonar, digout=s.digout, battery_dv=s.battery_dv
        )
        out = [build_packet(encode_sip(sip))]
        if s.laser_mode:
            scan = self._robot.latest_scan()
            if scan is not None and scan.stamp_s != s.last_scan_stamp_s:
                s.last_scan_stamp_s = scan.stamp_s
                pose = (
                    round(rel.x_m * 1000.0),
                    round(rel.y_m * 1000.0),
                    round(math.degrees(rel.theta_rad)),
                )
                payloads = encode_sim_laser(
                    laser_ranges_mm(scan, s.laser_start_deg, s.laser_end_deg, s.laser_res_deg),
                    extended=s.laser_mode == 2,
                    pose_mm_deg=pose,
                )
                if self._moved and s.laser_mode == 2:  # the first packet after a teleport says so
                    payloads[0] = payloads[0][:-1] + b"\x01"
                self._moved = False
                out += [build_packet(p) for p in payloads]
        if s.simstat_mode == 2 or s.simstat_once:
            s.simstat_once = False
            stat = simstat_reading(self._robot.truth(), self._period_s, now, s.last_cycle_s)
            out.append(build_packet(encode_simstat(stat)))
        s.last_cycle_s = now
        self._send(b"".join(out))
