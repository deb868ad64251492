"""The P2OS link: one session with a Pioneer (or MobileSim) over a pyserial URL.

:class:`P2osConnection` owns the port: it runs the SYNC0/1/2 handshake, OPEN and ENABLE, a
reader thread that reassembles packets and dispatches them to the views registered on it
(:class:`~agent.drivers.p2os.P2osBase`, :class:`~agent.drivers.p2os.MobileSimLaser`, a PTZ
camera on AUX), keep-alive PULSEs inside the 2 s firmware watchdog, and reconnection with
exponential back-off after a lost link. :class:`P2osConfig` says how to reach and drive the base.
The URL may be a serial device (the robot), ``socket://host:8101`` (MobileSim / AMRISim or
``sim_agent.emulators.p2os``) or ``loop://``. The bytes come from :mod:`agent.wire.p2os`.
"""

from __future__ import annotations

import atexit
import logging
import math
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import serial

from agent.drivers.link import close_quietly, open_serial_url
from agent.ports import DriverError, ProtocolError
from agent.wire.mobilesim import SimStat, decode_simstat
from agent.wire.p2os import (
    P2DX,
    Cmd,
    P2osDecodeError,
    PacketReader,
    PacketType,
    RobotConfig,
    RobotIdentity,
    RobotParams,
    command,
    decode_config,
    decode_seraux,
    decode_sync2,
    is_sip_type,
)
from agent.wire.p2os_sip import robot_packet_fits

log = logging.getLogger(__name__)

MOBILESIM_HINT = (
    "start MobileSim or the P2OS emulator, or check the host and port (MobileSim's first robot is on 8101)"
)
"""What to do when nothing listens at a ``socket://`` URL."""

PacketHandler = Callable[[bytes, float], None]
"""Called from the reader thread with (payload, receive time in the connection's clock)."""

ZERO_VELOCITY = command(Cmd.VEL, 0) + command(Cmd.RVEL, 0)
"""VEL 0 and RVEL 0: what goes out whenever the robot must stop."""


@dataclass(frozen=True, slots=True)
class P2osConfig:
    """How to reach and drive one P2OS base. Times in s, speeds in SI units."""

    url: str
    """pyserial URL: ``/dev/ttyUSB0``, ``socket://127.0.0.1:8101`` or ``loop://``."""
    baud: int = 9600
    """Host port speed; a P2OS boots at 9600 (ignored over TCP)."""
    max_v_mps: float = 0.75
    """Forward speed clamp; MobileSim's p2dx model tops out at 0.75 m/s."""
    max_w_radps: float = math.radians(100.0)
    """Turn rate clamp; the p2dx model's limit is about 100 deg/s."""
    use_vel2: bool = False
    """Drive with per-wheel VEL2 (20 mm/s steps) instead of VEL + RVEL (1 mm/s, 1 deg/s)."""
    keepalive_s: float = 0.25
    """Longest silence towards the robot; PULSE fills gaps. Must stay well under the 2 s
    firmware watchdog (project rule: <= 0.5 s, never 1 s)."""
    command_timeout_s: float | None = 1.0
    """Deadman: a non-zero velocity not refreshed by the caller for this long is replaced by
    zero, so a stalled control loop stops the robot even though keep-alives continue."""
    min_command_interval_s: float = 0.05
    """Velocity updates closer than this are coalesced (a 9600 baud link carries ~50/s)."""
    link_timeout_s: float = 1.0
    """No valid packet for this long means the link is lost (SIPs come every 100 ms)."""
    sync_timeout_s: float = 1.0
    """Wait for each SYNC echo before restarting the handshake at SYNC0."""
    sync_attempts: int = 4
    reconnect_min_s: float = 0.25
    """First reconnect back-off; doubles per failure up to ``reconnect_max_s``."""
    reconnect_max_s: float = 5.0
    enable_sonar: bool = False
    """Sonar costs ~48 SIP bytes per cycle, too much for 9600 baud together with the rest."""
    sim_truth: bool = False
    """Ask a simulator (MobileSim, the emulator) for SIMSTAT every cycle and fill
    ``Odometry.truth``; each reading is held until its cycle's SIMSTAT (or the next SIP)
    arrives. Real robots ignore the request."""
    trans_accel_mmps2: int | None = None
    trans_decel_mmps2: int | None = None
    rot_accel_degps2: int | None = None
    rot_decel_degps2: int | None = None
    queue_size: int = 256
    """Odometry readings kept for poll(); the oldest are dropped when the caller lags."""
    params: RobotParams = P2DX

    def __post_init__(self) -> None:
        if not 0.0 < self.keepalive_s <= 0.5:
            raise ValueError("keepalive_s must be in (0, 0.5] to stay inside the firmware watchdog")
        if self.max_v_mps <= 0.0 or self.max_w_radps <= 0.0:
            raise ValueError("velocity limits must be positive")
        if not 0.0 < self.reconnect_min_s <= self.reconnect_max_s:
            raise ValueError("need 0 < reconnect_min_s <= reconnect_max_s")
        if self.link_timeout_s <= 0.0 or self.sync_timeout_s <= 0.0 or self.sync_attempts < 1:
            raise ValueError("link/sync timeouts must be positive and sync_attempts >= 1")
        if self.queue_size < 1:
            raise ValueError("queue_size must be >= 1")

    @property
    def poll_s(self) -> float:
        """Reader-thread wake-up period: also the granularity of keep-alive and deadman."""
        return min(0.05, self.keepalive_s / 4.0)


class _LinkLost(Exception):
    """Internal: the session with the robot ended."""


class _Stopped(Exception):
    """Internal: close() was called while connecting."""


class P2osConnection:
    """One session with a P2OS robot: port, handshake, reader thread, keep-alive, reconnect.

    Views (:class:`P2osBase`, :class:`MobileSimLaser`, a PTZ camera on AUX) register packet
    handlers, session hooks (re-run after every reconnect) and tick hooks (run by the reader
    thread every ``config.poll_s``). Constructing a connection does no I/O; :meth:`connect`
    opens the port and raises typed errors. On link loss the robot is told to stop, the port is
    closed and reopened with exponential back-off; each new session re-enables the motors.
    :meth:`close` zeroes the velocity, disables the motors and sends CLOSE.
    """

    def __init__(self, config: P2osConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._lock = threading.RLock()
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._port: serial.SerialBase | None = None
        self._session = False
        self._closed = False
        self._fault: str | None = "not connected"
        self._link_error: str | None = None
        self._reader = PacketReader(robot_packet_fits)  # a frame must fit its type's layout
        self._last_rx = 0.0
        self._last_tx = 0.0
        self._handlers: dict[int, list[PacketHandler]] = {}
        self._session_hooks: list[Callable[[], None]] = []
        self._tick_hooks: list[Callable[[float], None]] = []
        self.identity: RobotIdentity | None = None
        self.robot_config: RobotConfig | None = None
        """The robot's CONFIG packet, requested once per session (arrives asynchronously)."""
        self.latest_sim_stat: SimStat | None = None
        self.reconnects = 0
        self.undecodable = 0

    # -- lifecycle ----------------------------------------------------------------------------

    @property
    def fault(self) -> str | None:
        """None while a session is up, otherwise what is wrong (and that it is being fixed)."""
        return self._fault

    @property
    def is_connected(self) -> bool:
        return self._session

    def now(self) -> float:
        """The connection's clock (s): the time base of stamps, keep-alive and deadman."""
        return self._clock()

    @property
    def reader(self) -> PacketReader:
        """Framing statistics (bad checksums, lengths and layouts, dropped bytes) of the current port."""
        return self._reader

    def connect(self) -> RobotIdentity:
        """Open the port, handshake, OPEN, ENABLE, wait for the first SIP; start the reader.

        Raises:
            DeviceNotFound: no such serial device, or nothing listens at the TCP address.
            PermissionDeniedOnPort: the device exists but this user may not open it.
            ProtocolError: the peer does not complete the P2OS handshake or sends no SIPs.
            DriverError: anything else that keeps the port from opening.
        """
        with self._lock:
            if self._closed:
                raise DriverError("this P2OS connection was closed; make a new one")
            if self._thread is not None and self.identity is not None:
                return self.identity
            self._stop.clear()
            port = self._open_port()
            try:
                identity = self._establish(port)
            except _Stopped as e:
                close_quietly(port)
                raise DriverError("closed while connecting") from e
            except BaseException:
                close_quietly(port)
                raise
            self._thread = threading.Thread(
                target=self._run, name=f"p2os-{self.config.url}", daemon=True
            )
            self._thread.start()
            atexit.register(self.close)
            return identity

    def close(self) -> None:
        """Zero velocity, disable motors, CLOSE, release the port. Idempotent."""
        self._stop.set()  # first, so a connect() in progress gives up and frees the lock
        with self._lock:
            if self._closed:
                return
            self._closed = True
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=2.0 + self.config.poll_s)
        port = self._port
        if port is not None:
            self._shutdown(port)
        self._session = False
        self._port = None
        self._fault = "closed"
        atexit.unregister(self.close)
        log.info("P2OS connection to %s closed", self.config.url)

    def __enter__(self) -> P2osConnection:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _shutdown(self, port: serial.SerialBase) -> None:
        """Leave the robot safe: zero velocity, motors off, CLOSE; then release the port."""
        if self._session:
            try:
                self._write(port, ZERO_VELOCITY + command(Cmd.ENABLE, 0) + command(Cmd.CLOSE))
                port.flush()
            except (serial.SerialException, OSError) as e:
                log.warning("could not send the shutdown sequence to %s: %s", self.config.url, e)
        self._session = False
        close_quietly(port)

    # -- registration -------------------------------------------------------------------------

    def subscribe(self, types: Iterable[int], handler: PacketHandler) -> Callable[[], None]:
        """Deliver payloads of the given type bytes to ``handler``; returns an unsubscribe."""
        keys = sorted({_route(t) for t in types})
        with self._lock:
            for k in keys:
                self._handlers.setdefault(k, []).append(handler)

        def unsubscribe() -> None:
            with self._lock:
                for k in keys:
                    if handler in self._handlers.get(k, []):
                        self._handlers[k].remove(handler)

        return unsubscribe

    def on_session(self, hook: Callable[[], None]) -> Callable[[], None]:
        """Run ``hook`` at the start of every session (now, if one is up); returns a remover.

        Hooks run after OPEN and ENABLE and before the session's first packet is dispatched, so
        they can re-send setup commands and reset per-session state.
        """
        with self._lock:
            self._session_hooks.append(hook)
            if self._session:
                hook()

        def remove() -> None:
            with self._lock:
                if hook in self._session_hooks:
                    self._session_hooks.remove(hook)

        return remove

    def on_tick(self, hook: Callable[[float], None]) -> Callable[[], None]:
        """Run ``hook(now)`` from the reader thread every ``config.poll_s`` while connected."""
        with self._lock:
            self._tick_hooks.append(hook)

        def remove() -> None:
            with self._lock:
                if hook in self._tick_hooks:
                    self._tick_hooks.remove(hook)

        return remove

    # -- sending ------------------------------------------------------------------------------

    def send(self, packet: bytes) -> bool:
        """Write complete packet(s); False (never an exception) when there is no session.

        A write failure marks the link lost; the reader thread then reconnects.
        """
        port = self._port
        if port is None or not self._session:
            return False
        try:
            self._write(port, packet)
        except (serial.SerialException, OSError) as e:
            self._link_error = f"write failed: {e}"
            return False
        return True

    def request_sim_stat(self, mode: int = 1) -> bool:
        """SIM_STAT: 1 = one SIMSTAT, 2 = one per cycle, 0 = stop (simulators only)."""
        return self.send(command(Cmd.SIM_STAT, mode))

    def send_aux(self, data: bytes, aux: int = 1) -> bool:
        """Write ``data`` to AUX1 (TTY2) or AUX2 (TTY3): the PTZ camera's control line."""
        return self.send(command(Cmd.TTY2 if aux == 1 else Cmd.TTY3, bytes(data)))

    def request_aux(self, count: int, aux: int = 1) -> bool:
        """Ask for up to ``count`` (1-200) buffered AUX bytes as SERAUX; 0 flushes the buffer."""
        return self.send(command(Cmd.GETAUX if aux == 1 else Cmd.GETAUX2, max(0, min(200, count))))

    def on_aux(self, handler: Callable[[bytes], None], aux: int = 1) -> Callable[[], None]:
        """Deliver the bytes of every SERAUX packet from AUX ``aux`` (camera replies)."""
        kind = PacketType.SERAUX if aux == 1 else PacketType.SERAUX2
        return self.subscribe((kind,), lambda payload, _stamp: handler(decode_seraux(payload).data))

    def _write(self, port: serial.SerialBase, data: bytes) -> None:
        with self._write_lock:
            port.write(data)
            self._last_tx = self._clock()

    # -- connecting ---------------------------------------------------------------------------

    def _open_port(self) -> serial.SerialBase:
        url = self.config.url
        return open_serial_url(
            url,
            self.config.baud,
            timeout_s=self.config.poll_s,
            write_timeout_s=1.0,
            exclusive=None if "://" in url else True,
            device="robot port",
            listener_hint=MOBILESIM_HINT,
        )

    def _read_packets(self, port: serial.SerialBase) -> list[bytes]:
        """Read what is available (waiting at most ``poll_s``) and return complete payloads."""
        data = port.read(1)
        if data:
            waiting = port.in_waiting
            if waiting:
                data += port.read(waiting)
        payloads = self._reader.feed(data) if data else []
        if payloads:
            self._last_rx = self._clock()
        return payloads

    def _handshake(self, port: serial.SerialBase) -> RobotIdentity:
        """SYNC0/1/2 with restarts; CLOSE a session left open by an earlier client."""
        cfg = self.config
        for attempt in range(1, cfg.sync_attempts + 1):
            port.reset_input_buffer()
            self._reader.reset()
            expect = 0
            self._write(port, command(Cmd.SYNC0))
            deadline = self._clock() + cfg.sync_timeout_s
            while self._clock() < deadline:
                if self._stop.is_set():
                    raise _Stopped
                for payload in self._read_packets(port):
                    kind = payload[0]
                    if kind == expect == PacketType.SYNC2:
                        return decode_sync2(payload)
                    if kind == expect:
                        expect += 1
                        self._write(port, command(expect))
                        deadline = self._clock() + cfg.sync_timeout_s
                    elif is_sip_type(kind) and expect == 0:
                        log.info("%s is still open from an earlier session; closing it", cfg.url)
                        self._write(port, command(Cmd.CLOSE))
                        self._stop.wait(0.3)
                        deadline = 0.0
                        break
            log.debug(
                "SYNC attempt %d/%d to %s: no complete answer", attempt, cfg.sync_attempts, cfg.url
            )
        raise ProtocolError(
            f"no P2OS handshake from {cfg.url} after {cfg.sync_attempts} attempts: is the robot "
            f"switched on, the baud rate ({cfg.baud}) right and no other client connected?"
        )

    def _establish(self, port: serial.SerialBase) -> RobotIdentity:
        """Run one session start on an open port; on success the session is live."""
        try:
            return self._start_session(port)
        except (serial.SerialException, OSError) as e:
            self._session = False
            raise DriverError(f"link to {self.config.url} failed while connecting: {e}") from e

    def _start_session(self, port: serial.SerialBase) -> RobotIdentity:
        cfg = self.config
        self._port = port
        self._link_error = None
        identity = self._handshake(port)
        self._reader.reset()
        setup = [command(Cmd.OPEN), command(Cmd.PULSE), command(Cmd.SONAR, int(cfg.enable_sonar))]
        for number, value in (
            (Cmd.SETA, cfg.trans_accel_mmps2),
            (Cmd.SETA, None if cfg.trans_decel_mmps2 is None else -abs(cfg.trans_decel_mmps2)),
            (Cmd.SETRA, cfg.rot_accel_degps2),
            (Cmd.SETRA, None if cfg.rot_decel_degps2 is None else -abs(cfg.rot_decel_degps2)),
        ):
            if value is not None:
                setup.append(command(number, value))
        setup += [command(Cmd.CONFIG, 1), command(Cmd.ENABLE, 1)]
        if cfg.sim_truth:
            setup.append(command(Cmd.SIM_STAT, 2))
        self._write(port, b"".join(setup))
        with self._lock:
            self.identity = identity
            self._session = True
            for hook in list(self._session_hooks):
                hook()
        got_sip = False
        deadline = self._clock() + cfg.link_timeout_s
        while not got_sip and self._clock() < deadline:
            if self._stop.is_set():
                raise _Stopped
            for payload in self._read_packets(port):
                got_sip = got_sip or is_sip_type(payload[0])
                self._dispatch(payload)
        if not got_sip:
            self._session = False
            raise ProtocolError(
                f"{cfg.url} answered the handshake as {identity.name!r} but sent no SIP within "
                f"{cfg.link_timeout_s} s of OPEN"
            )
        self._fault = None
        log.info(
            "connected to %s: %r, class %r, subclass %r",
            cfg.url,
            identity.name,
            identity.robot_class,
            identity.subclass,
        )
        return identity

    # -- reader thread ------------------------------------------------------------------------

    def _run(self) -> None:
        port = self._port
        while port is not None and not self._stop.is_set():
            try:
                self._serve(port)
                break
            except (_LinkLost, serial.SerialException, OSError) as e:
                reason = str(e) or type(e).__name__
            except Exception as e:  # a bug must not leave the robot driving
                log.exception("P2OS reader failed")
                reason = f"internal error {e!r}"
            self._lose_link(port, reason)
            port = self._reconnect()

    def _serve(self, port: serial.SerialBase) -> None:
        cfg = self.config
        self._last_rx = self._clock()
        while not self._stop.is_set():
            for payload in self._read_packets(port):
                self._dispatch(payload)
            now = self._clock()
            if self._link_error is not None:
                raise _LinkLost(self._link_error)
            if now - self._last_rx > cfg.link_timeout_s:
                raise _LinkLost(f"no packet from the robot for {now - self._last_rx:.1f} s")
            with self._lock:
                hooks = list(self._tick_hooks)
            for hook in hooks:
                hook(now)
            if now - self._last_tx >= cfg.keepalive_s:
                self.send(command(Cmd.PULSE))

    def _lose_link(self, port: serial.SerialBase, reason: str) -> None:
        """Tell the robot to stop (it may still hear us), then drop the port."""
        self._session = False
        try:
            self._write(port, ZERO_VELOCITY)
        except (serial.SerialException, OSError):
            log.debug("could not send stop on the lost link")
        with self._lock:
            self._fault = f"link to {self.config.url} lost ({reason}); reconnecting"
        log.warning("%s", self._fault)
        close_quietly(port)

    def _reconnect(self) -> serial.SerialBase | None:
        cfg = self.config
        delay = cfg.reconnect_min_s
        attempt = 0
        while not self._stop.wait(delay):
            attempt += 1
            port: serial.SerialBase | None = None
            try:
                port = self._open_port()
                self._establish(port)
            except _Stopped:
                if port is not None:
                    close_quietly(port)
                break
            except (DriverError, serial.SerialException, OSError) as e:
                if port is not None:
                    close_quietly(port)
                self._fault = f"link to {cfg.url} lost; reconnect attempt {attempt} failed: {e}"
                (log.warning if attempt == 1 else log.debug)("%s", self._fault)
                delay = min(2.0 * delay, cfg.reconnect_max_s)
                continue
            if self._stop.is_set():  # close() gave up waiting for us: do its job
                self._shutdown(port)
                break
            self.reconnects += 1
            return port
        self._port = None
        return None

    def _dispatch(self, payload: bytes) -> None:
        now = self._clock()
        kind = payload[0]
        try:
            if kind == PacketType.CONFIG:
                self.robot_config = decode_config(payload)
            elif kind == PacketType.SIM_STAT:
                self.latest_sim_stat = decode_simstat(payload)
        except P2osDecodeError as e:
            self.undecodable += 1
            log.debug("undecodable packet 0x%02x: %s", kind, e)
        with self._lock:
            handlers = list(self._handlers.get(_route(kind), ()))
        for handler in handlers:
            try:
                handler(payload, now)
            except P2osDecodeError as e:
                self.undecodable += 1
                log.debug("undecodable packet 0x%02x: %s", kind, e)
            except Exception:
                log.exception("handler for P2OS packet 0x%02x failed", kind)


def _route(packet_type: int) -> int:
    return 0x30 if is_sip_type(packet_type) else packet_type
