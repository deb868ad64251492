"""An emulated SICK LMS 200 on a TCP socket or a pseudo-terminal, fed by a simulated robot.

The emulator answers the configuration telegrams of ``agent.drivers.sick_lms`` byte for
byte (ACK, then the reply telegram) and, in continuous mode, streams 0xB0 telegrams built
from ``SimRobotPort.latest_scan()`` resampled to the configured variant, measuring mode and
units. Telegrams are paced as the line would carry them: one scan per
max(telegram bytes × 10 / baud, mirror revolutions / 75 Hz), divided by ``speedup``.

Baud rates. A real LMS only understands a host that talks at its current rate, so the
emulator models the rate the host talks at (the *host rate*) and only listens and talks
when it matches the sensor's rate:

* pty: the host rate is read from the slave's termios, so it is exact (pyserial's
  ``baudrate`` assignment really changes it).
* TCP (``socket://``): the host cannot change a wire speed, so the host rate is the rate it
  last named in a baud telegram (``20 40/41/42/48``). A baud telegram is heard when it
  names the sensor's current rate (a probe at that rate: the driver's probes do exactly
  this) or when the host rate already matches (a real switch, answered at the old rate);
  any other telegram only when the host rate matches. Before a connection's first baud
  telegram the host rate is unknown and assumed right, so simple clients still work.

Output the host could not hear (stream, power-up telegram) is not sent at all. Variant and
configuration block survive a restart (the LMS keeps them in flash); the baud rate and the
operating mode do not.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import threading
import time
from collections import deque
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from agent.types import BeamFlag
from agent.wire.sick_lms import (
    BAUD_MODES,
    BAUD_OF_MODE,
    CONFIG_BLOCK_LEN,
    MIRROR_HZ,
    PASSWORD,
    POWER_ON_BAUD,
    RANGE_MODES,
    Command,
    Mode,
    Reply,
    Units,
    Variant,
    wire_time_s,
)
from agent.wire.sick_telegram import ACK, NAK, STATUS_OK, Telegram, TelegramReader
from sim_agent.emulators.robot_port import SimRobotPort
from sim_agent.emulators.sick_lms_lines import HostLine, PtyLine, TcpLine
from sim_agent.emulators.sick_lms_sensor_side import (
    default_config_block,
    encode_measurements,
    encode_power_up,
    encode_ranges,
    encode_reply,
    encode_status_data,
)

log = logging.getLogger(__name__)

LMS_TYPE = b"LMS200;30106"
"""Answer to the type request 0x3A."""
CATCH_UP_S = 0.1
"""Longest stall (wall seconds) of the emulator thread after which the stream catches up."""


def scan_period_s(variant: Variant, baud: int, telegram_bytes: int | None = None) -> float:
    """Seconds between continuous-mode scans: the line or the mirror, whichever is slower.

    ``telegram_bytes`` defaults to a 0xB0 telegram of the variant without scan index.
    """
    size = telegram_bytes if telegram_bytes is not None else 2 * variant.values + 10
    return max(wire_time_s(size, baud), variant.revolutions / MIRROR_HZ)


class SickLmsEmulator:
    """One emulated LMS serving one host at a time over TCP or a pty.

    ``baud`` is the rate at power-up (a real LMS: 9600); ``streaming`` starts it in
    continuous mode, as if a previous host had left it so. ``speedup`` divides all pacing
    (line time, mirror time, boot time) for fast tests. ``boot_s`` is how long a restart
    keeps it deaf before the power-up telegram. ``on_scan_sent(seq, t)`` is called with
    ``time.monotonic()`` after the last byte of each streamed scan was written.
    """

    def __init__(
        self,
        robot: SimRobotPort,
        *,
        baud: int = POWER_ON_BAUD,
        streaming: bool = False,
        speedup: float = 1.0,
        boot_s: float = 0.0,
        lms_address: int = 0,
        variant: Variant | None = None,
        config_block: bytes | None = None,
        on_scan_sent: Callable[[int, float], None] | None = None,
    ) -> None:
        if baud not in BAUD_MODES:
            raise ValueError(f"baud {baud} is not an LMS rate")
        if speedup <= 0:
            raise ValueError("speedup must be positive")
        self._robot = robot
        self._power_on_baud = baud
        self._start_streaming = streaming
        self._speedup = speedup
        self._boot_s = boot_s
        self._address = lms_address
        self._variant = variant if variant is not None else Variant(180, 50)
        block = config_block if config_block is not None else default_config_block()
        if len(block) != CONFIG_BLOCK_LEN:
            raise ValueError(f"configuration block must have {CONFIG_BLOCK_LEN} bytes")
        self._config = bytes(block)
        self._on_scan_sent = on_scan_sent
        self._rx = TelegramReader({lms_address})
        self._baud = baud
        self._mode = Mode.REQUEST
        self._line: HostLine | None = None
        self._line_lock = threading.Lock()
        self._server: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        self._quit = threading.Event()
        self._silent = False
        self._restart_request: tuple[bool, threading.Event] | None = None
        self._boot_until = 0.0
        self._power_up_pending = False
        self._line_free = 0.0
        self._next_scan = 0.0
        self._seq = 0
        self.scans_sent = 0
        self.power_ups = 0
        self.commands: deque[int] = deque(maxlen=1000)
        """Command codes of the telegrams the sensor heard, oldest first."""
        self._url: str | None = None
        self._tcp_address: tuple[str, int] | None = None

    # ---- lifecycle -------------------------------------------------------------------------

    def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Power on and listen on ``host:port`` (0 = ephemeral); return the bound address."""
        self._check_stopped()
        server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        server.bind((host, port))
        server.listen(1)
        server.settimeout(0.05)
        self._server = server
        bound = server.getsockname()
        self._tcp_address = (bound[0], bound[1])
        self._url = f"socket://{bound[0]}:{bound[1]}"
        self._spawn(self._accept_loop, "accept")
        self._spawn(self._serve, "device")
        log.info("LMS emulator listening on %s", self._url)
        return self._tcp_address

    def start_pty(self) -> str:
        """Power on behind a new pseudo-terminal; return the device path for the host."""
        self._check_stopped()
        line = PtyLine()
        self._line = line
        self._url = line.path
        self._spawn(self._serve, "device")
        log.info("LMS emulator on %s", line.path)
        return line.path

    def stop(self) -> None:
        """Power off and unplug: close the server and any host connection; idempotent."""
        self._quit.set()
        if self._server is not None:
            self._server.close()
            self._server = None
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()
        with self._line_lock:
            if self._line is not None:
                self._line.close()
                self._line = None

    def __enter__(self) -> SickLmsEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int] | None:
        """Bound TCP address, None when serving a pty."""
        return self._tcp_address

    @property
    def url(self) -> str:
        """What to give the driver as its port: ``socket://host:port`` or the pty path."""
        if self._url is None:
            raise RuntimeError("emulator not started")
        return self._url

    # ---- fault injection -------------------------------------------------------------------

    def restart(self, *, mid_scan: bool = True, timeout_s: float = 5.0) -> None:
        """Power-cycle; with ``mid_scan``, cut the next streamed telegram in half first.

        Returns once the device has gone down (it then boots for ``boot_s`` and sends its
        power-up telegram at its power-up rate).
        """
        done = threading.Event()
        self._restart_request = (mid_scan, done)
        if not done.wait(timeout_s):
            raise TimeoutError("emulator did not restart (not running?)")

    def set_silent(self, silent: bool) -> None:
        """Stop (or resume) hearing and sending anything, like a hung sensor."""
        self._silent = silent

    def drop_link(self) -> None:
        """Close the current TCP host connection, as a pulled cable or USB adapter would."""
        if self._server is None:
            raise RuntimeError("drop_link needs an emulator started with start_tcp")
        with self._line_lock:
            line, self._line = self._line, None
        if line is not None:
            line.close()

    # ---- introspection ---------------------------------------------------------------------

    @property
    def baud(self) -> int:
        """The rate the sensor currently talks at."""
        return self._baud

    @property
    def streaming(self) -> bool:
        return self._mode == Mode.CONTINUOUS

    @property
    def operating_mode(self) -> int:
        return int(self._mode)

    @property
    def variant(self) -> Variant:
        return self._variant

    @property
    def units(self) -> Units:
        return _units(self._config)

    @property
    def measuring_mode(self) -> int:
        return self._config[5]

    # ---- threads ---------------------------------------------------------------------------

    def _check_stopped(self) -> None:
        if self._threads:
            raise RuntimeError("emulator already running")
        self._quit.clear()

    def _spawn(self, target: Callable[[], None], what: str) -> None:
        t = threading.Thread(target=target, name=f"lms-emulator {what}", daemon=True)
        self._threads.append(t)
        t.start()

    def _accept_loop(self) -> None:
        while not self._quit.is_set():
            server = self._server
            if server is None:
                return
            try:
                sock, peer = server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            log.debug("LMS emulator: host connected from %s", peer)
            with self._line_lock:
                old, self._line = self._line, TcpLine(sock)
            if old is not None:
                old.close()

    def _serve(self) -> None:
        self._power_cycle(initial=True)
        while not self._quit.is_set():
            line = self._line
            now = time.monotonic()
            wait = 0.02
            if self.streaming:
                wait = min(wait, max(0.0, self._next_scan - now))
            if line is None:
                self._quit.wait(wait)
                data: bytes | None = b""
            else:
                data = line.read(wait)
            if data is None and line is not None:
                with self._line_lock:
                    if self._line is line:
                        self._line = None
                line.close()
                continue
            if data and line is not None:
                self._receive(line, data)
            self._service(line)

    def _service(self, line: HostLine | None) -> None:
        """Timed work: boot completion, restart requests and the scan stream."""
        now = time.monotonic()
        if self._power_up_pending and now >= self._boot_until:
            self._power_up_pending = False
            self.power_ups += 1
            self._emit(line, encode_power_up(address=self._address))
        request = self._restart_request
        if request is not None:
            mid_scan, done = request
            if not (mid_scan and self.streaming) or now >= self._next_scan:
                self._restart_request = None
                if mid_scan and self.streaming:
                    telegram = self._scan_telegram()
                    self._emit(line, telegram[: len(telegram) // 2])
                self._power_cycle()
                done.set()
                return
        if self.streaming and now >= self._next_scan and not self._booting(now):
            self._stream_scan(line, now)

    def _booting(self, now: float) -> bool:
        return now < self._boot_until or self._power_up_pending

    def _power_cycle(self, initial: bool = False) -> None:
        self._baud = self._power_on_baud
        self._mode = Mode.CONTINUOUS if initial and self._start_streaming else Mode.REQUEST
        self._rx.reset()
        self._boot_until = time.monotonic() + self._boot_s / self._speedup
        self._power_up_pending = True
        self._next_scan = self._boot_until

    # ---- receiving -------------------------------------------------------------------------

    def _receive(self, line: HostLine, data: bytes) -> None:
        crc_errors = self._rx.crc_errors
        for tel in self._rx.feed(data):
            if tel.address is not None:
                self._handle(line, tel)
        if self._rx.crc_errors > crc_errors and self._can_talk(line):
            self._send(line, bytes((NAK,)))

    def _can_talk(self, line: HostLine | None) -> bool:
        """Whether the host can hear the sensor now."""
        if line is None or self._silent or self._booting(time.monotonic()):
            return False
        host = line.host_baud()
        return host is None or host == self._baud

    def _handle(self, line: HostLine, tel: Telegram) -> None:
        baud_request = None
        if tel.command == Command.MODE and tel.data:
            baud_request = BAUD_OF_MODE.get(tel.data[0])
        host = line.host_baud()
        if baud_request is not None:
            heard = baud_request == self._baud or host == self._baud
        else:
            heard = host is None or host == self._baud
        if heard and not self._silent and not self._booting(time.monotonic()):
            self.commands.append(tel.command)
            self._send(line, bytes((ACK,)))
            self._dispatch(line, tel)
        if baud_request is not None:
            line.note_baud_telegram(baud_request)

    def _dispatch(self, line: HostLine, tel: Telegram) -> None:
        cmd, data = tel.command, tel.data
        if cmd == Command.MODE and data:
            self._mode_change(line, data)
        elif cmd == Command.REQUEST_VALUES:
            self._send(line, self._scan_telegram())
        elif cmd == Command.STATUS:
            status = encode_status_data(
                operating_mode=self._mode,
                variant=self._variant,
                measuring_mode=self._config[5],
                units=_units(self._config),
                address=self._address,
            )
            self._reply(line, Reply.STATUS, status)
        elif cmd == Command.TYPE:
            self._reply(line, Reply.TYPE, LMS_TYPE)
        elif cmd == Command.VARIANT and len(data) == 4:
            self._reply(line, Reply.VARIANT, self._set_variant(data))
        elif cmd == Command.READ_CONFIG:
            self._reply(line, Reply.CONFIG, self._config)
        elif cmd == Command.WRITE_CONFIG:
            ok = self._mode == Mode.INSTALLATION and _valid_config(data)
            if ok:
                self._config = bytes(data)
            self._reply(line, Reply.CONFIG_WRITTEN, (b"\x01" if ok else b"\x00") + self._config)
        elif cmd == Command.ERRORS:
            self._reply(line, Reply.ERRORS)
        elif cmd == Command.RESET:
            self._reply(line, Reply.RESET)
            self._power_cycle()
        else:
            self._reply(line, Reply.NOT_ACKNOWLEDGED)

    def _mode_change(self, line: HostLine, data: bytes) -> None:
        mode = data[0]
        if mode == Mode.INSTALLATION:
            ok = data[1:9] == PASSWORD
            if ok:
                self._mode = Mode.INSTALLATION
            self._reply(line, Reply.MODE, b"\x00" if ok else b"\x01")
        elif mode in (Mode.CONTINUOUS, Mode.REQUEST):
            self._mode = Mode(mode)
            self._reply(line, Reply.MODE, b"\x00")
            self._next_scan = self._line_free
        elif mode in BAUD_OF_MODE:
            self._reply(line, Reply.MODE, b"\x00")
            self._baud = BAUD_OF_MODE[mode]
        else:
            self._reply(line, Reply.MODE, b"\x01")

    def _set_variant(self, data: bytes) -> bytes:
        fov, res = struct.unpack("<HH", data)
        try:
            self._variant = Variant(fov, res)
        except ValueError:
            return b"\x00" + self._variant.encode()
        return b"\x01" + self._variant.encode()

    # ---- sending ---------------------------------------------------------------------------

    def _reply(self, line: HostLine, code: int, data: bytes = b"") -> None:
        self._send(line, encode_reply(code, data, STATUS_OK, self._address))

    def _occupy_line(self, n_bytes: int, start: float | None = None) -> None:
        """Account for ``n_bytes`` of transmit time at the sensor's rate, starting at
        ``start`` (default: now) or when the line is free, whichever is later."""
        busy = wire_time_s(n_bytes, self._baud) / self._speedup
        begin = time.monotonic() if start is None else start
        self._line_free = max(begin, self._line_free) + busy

    def _send(self, line: HostLine, data: bytes, start: float | None = None) -> bool:
        """Write to the host (which heard the request, so listens at our rate)."""
        self._occupy_line(len(data), start)
        if line.write(data):
            return True
        log.debug("LMS emulator: host connection broke while sending")
        return False

    def _emit(self, line: HostLine | None, data: bytes, start: float | None = None) -> bool:
        """Unprompted output: sent only if the host listens at the sensor's rate."""
        if line is not None and self._can_talk(line):
            return self._send(line, data, start)
        self._occupy_line(len(data), start)
        return False

    def _stream_scan(self, line: HostLine | None, now: float) -> None:
        """Send the scan due at ``_next_scan``.

        A real LMS streams on its own clock, so the schedule runs from when the scan was
        due, not from when this thread woke up (that would add the wake-up and encoding
        time to every period and stream slower than the line allows). A late thread catches
        up; after a stall longer than :data:`CATCH_UP_S` and a scan period the schedule
        restarts from now instead of sending a long burst.
        """
        telegram = self._scan_telegram()
        period = scan_period_s(self._variant, self._baud, len(telegram)) / self._speedup
        due = self._next_scan if now - self._next_scan < max(period, CATCH_UP_S) else now
        sent = self._emit(line, telegram, start=due)
        t_sent = time.monotonic()
        mirror = self._variant.revolutions / MIRROR_HZ / self._speedup
        self._next_scan = max(due + mirror, self._line_free)
        if sent:
            self.scans_sent += 1
            if self._on_scan_sent is not None:
                self._on_scan_sent(self._seq, t_sent)

    def _scan_telegram(self) -> bytes:
        self._seq += 1
        units = _units(self._config)
        mode = self._config[5] if self._config[5] in RANGE_MODES else 0x00
        index = self._seq & 0xFF if self._config[4] & 0x02 else None
        values = self._measure(units, mode)
        return encode_measurements(values, units, scan_index=index, address=self._address)

    def _measure(self, units: Units, measuring_mode: int) -> NDArray[np.uint16]:
        """The robot's latest scan resampled (nearest beam) to the variant's bearings."""
        v = self._variant
        bearings = v.angle_min_rad + v.increment_rad * np.arange(v.values)
        scan = self._robot.latest_scan()
        if scan is None or len(scan.ranges_m) == 0 or scan.angle_increment_rad == 0:
            return encode_ranges(np.full(v.values, np.nan), units, measuring_mode)
        n = len(scan.ranges_m)
        offset = bearings - scan.angle_min_rad
        if n * abs(scan.angle_increment_rad) >= 2 * math.pi - 1e-9:
            offset = np.mod(offset, 2 * math.pi)
        k = np.rint(offset / scan.angle_increment_rad).astype(np.int64)
        inside = (k >= 0) & (k < n)
        k = np.clip(k, 0, n - 1)
        ranges = np.asarray(scan.ranges_m, dtype=np.float64)[k]
        flags = np.asarray(scan.flags)[k] if scan.flags is not None else np.zeros(v.values, np.uint8)
        no_return = ~inside | (flags == BeamFlag.NO_RETURN) | ~(ranges < scan.max_range_m)
        dazzle = inside & (flags == BeamFlag.DAZZLE)
        return encode_ranges(ranges, units, measuring_mode, no_return=no_return, dazzle=dazzle)


def _units(block: bytes) -> Units:
    return Units(block[6]) if block[6] in (0, 1, 2) else Units.CM


def _valid_config(block: bytes) -> bool:
    return len(block) == CONFIG_BLOCK_LEN and block[6] in (0, 1, 2) and block[5] in RANGE_MODES
