"""SICK LMS 200/291 laser scanner: the serial driver (RS-232 / RS-422).

:class:`SickLmsDriver` owns the port in a reader thread: it finds the sensor's baud rate,
configures variant and units, raises the baud rate, streams 0xB0 telegrams into a bounded
queue of :class:`~agent.types.LaserScan` and recovers by itself from a lost link, a power
cycle or a sensor that stops talking. The telegrams come from :mod:`agent.wire.sick_telegram`
and :mod:`agent.wire.sick_lms`; a reply the codec rejects becomes a
:class:`~agent.ports.ProtocolError` here. The port may be any pyserial URL (a serial device,
``socket://`` to ``sim_agent.emulators.sick_lms``, ``loop://``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import serial

from agent.drivers.link import SerialLink, open_serial_url
from agent.ports import DriverError, ProtocolError
from agent.types import BeamFlag, LaserScan, Pose2
from agent.wire.sick_lms import (
    BAUD_MODES,
    MIRROR_HZ,
    PASSWORD,
    POWER_ON_BAUD,
    RANGE_MODES,
    Command,
    Mode,
    Reply,
    Scan,
    SickDecodeError,
    Units,
    Variant,
    decode_measurements,
    decode_status,
    patch_config_block,
    wire_time_s,
)
from agent.wire.sick_telegram import REPLY_ADDRESS_BIT, Telegram, TelegramReader, build_telegram

log = logging.getLogger(__name__)

LMS_EMULATOR_HINT = "start the LMS emulator (sim_agent.emulators.sick_lms) or check the host and port"
"""What to do when nothing listens at a ``socket://`` URL."""


@dataclass(frozen=True, slots=True)
class SickLmsConfig:
    """How to reach and set up one LMS.

    ``port`` is a pyserial URL (``/dev/ttyUSB0``, ``socket://host:port``, ``loop://``).
    ``baud`` is the operating rate: 38400 on RS-232, 500000 on RS-422. ``mount`` is the
    sensor pose on the robot. Timeouts are seconds: ``reply_timeout_s`` for ordinary replies
    and each baud probe, ``mode_timeout_s`` for mode changes, ``config_timeout_s`` for
    configuration writes, ``scan_timeout_s`` the longest gap between scans before the sensor
    counts as silent and is re-initialised, ``stale_after_s`` the gap after which the last scan
    is too old to drive on (:attr:`SickLmsDriver.fault` says so at once, so the safety gate
    stops the robot; stretched to ``stale_periods`` scan periods on a line too slow for it),
    ``settle_s`` the pause after a baud change, ``retry_delay_s`` the pause
    between recovery attempts.
    """

    port: str
    baud: int = 38400
    fov_deg: int = 180
    resolution_deg: float = 0.5
    units: Units = Units.MM
    measuring_mode: int = 0x00
    mount: Pose2 = field(default_factory=lambda: Pose2(0.0, 0.0, 0.0))
    address: int = 0
    password: bytes = PASSWORD
    reply_timeout_s: float = 1.0
    mode_timeout_s: float = 3.0
    config_timeout_s: float = 15.0
    scan_timeout_s: float = 2.0
    stale_after_s: float = 0.3  # 0.3 s blind at 0.75 m/s is 0.23 m, inside the stop clearance
    stale_periods: float = 1.5  # a slow line (9600 baud: 0.77 s a scan) must not fault every scan
    settle_s: float = 0.25
    retry_delay_s: float = 1.0
    tries: int = 3
    probe_tries: int = 2
    queue_size: int = 32

    def __post_init__(self) -> None:
        if self.baud not in BAUD_MODES:
            raise ValueError(f"baud {self.baud} is not one of {sorted(BAUD_MODES)}")
        Variant(self.fov_deg, round(self.resolution_deg * 100))  # raises if unsupported
        if self.measuring_mode not in RANGE_MODES:
            raise ValueError(f"measuring mode 0x{self.measuring_mode:02X} has no range values")
        if not 0 <= self.address < REPLY_ADDRESS_BIT:
            raise ValueError(f"LMS address {self.address} must be 0..127")
        if len(self.password) != 8:
            raise ValueError("the installation-mode password has 8 characters")
        if min(self.tries, self.probe_tries, self.queue_size) < 1:
            raise ValueError("tries, probe_tries and queue_size must be at least 1")

    @property
    def variant(self) -> Variant:
        return Variant(self.fov_deg, round(self.resolution_deg * 100))

    @property
    def scan_period_s(self) -> float:
        """Seconds between complete scans in continuous output: the mirror's revolutions or the
        telegram's time on the line at ``baud``, whichever is longer."""
        variant = self.variant
        telegram_bytes = 2 * variant.values + 10  # header, reply code, count word, status, CRC
        return max(variant.revolutions / MIRROR_HZ, wire_time_s(telegram_bytes, self.baud))

    @property
    def stale_s(self) -> float:
        """Age (s) of the newest scan beyond which the driver reports a stale laser."""
        return max(self.stale_after_s, self.stale_periods * self.scan_period_s)


@dataclass(frozen=True, slots=True)
class DriverStats:
    """Counters since the driver started."""

    scans: int
    dropped_scans: int
    decode_errors: int
    crc_errors: int
    framing_errors: int
    initialisations: int


class _NoAnswer(DriverError):
    """The sensor did not answer in time."""


class _SensorRestarted(DriverError):
    """The sensor sent its power-up telegram: it lost its baud rate and mode."""


class _Stopped(Exception):
    """close() was called; unwind the reader thread."""


def open_port(url: str, baud: int = POWER_ON_BAUD) -> serial.SerialBase:
    """Open a pyserial URL non-blocking, turning failures into typed driver errors."""
    return open_serial_url(
        url, baud, timeout_s=0, exclusive=True, device="LMS port", listener_hint=LMS_EMULATOR_HINT
    )


@contextmanager
def _codec_errors_as_protocol_errors() -> Iterator[None]:
    """A reply the codec rejects is the sensor breaking the protocol: same message, driver type."""
    try:
        yield
    except SickDecodeError as e:
        raise ProtocolError(str(e)) from e


class SickLmsDriver:
    """LaserDriver for an LMS 200/291: a reader thread owns the port, :meth:`poll` drains.

    Construction opens the port (raising DeviceNotFound, PermissionDeniedOnPort or
    DriverError at once) and starts the thread, which finds the sensor's baud rate, sets
    variant, units and operating baud rate and starts continuous output. While that runs, or
    while recovering, :attr:`fault` says why there are no scans. Scans are stamped with
    ``clock()`` at the arrival of the telegram's last byte minus the telegram's time on the
    wire (≈ the end of the scan).
    """

    def __init__(self, config: SickLmsConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self._cfg = config
        self._clock = clock
        self._scans: deque[LaserScan] = deque(maxlen=config.queue_size)
        self._reader = TelegramReader({REPLY_ADDRESS_BIT | config.address})
        self._pending: deque[tuple[float, int, Telegram]] = deque()
        self._fault: str | None = "initialising"
        self._fault_type: type[DriverError] = DriverError
        self._streaming = threading.Event()
        self._stop = threading.Event()
        self._closed = False
        self._baud: int | None = None  # rate the sensor was last heard at
        self._link_baud = POWER_ON_BAUD
        self._counts = {"scans": 0, "dropped": 0, "decode": 0, "init": 0}
        self._last_stamp = -math.inf
        self._fresh_until = math.inf  # time.monotonic() after which the newest scan is stale
        self._link: SerialLink | None = SerialLink(open_port(config.port))
        self._thread = threading.Thread(target=self._run, name=f"sick-lms {config.port}", daemon=True)
        self._thread.start()

    # ---- LaserDriver -----------------------------------------------------------------------

    @property
    def fault(self) -> str | None:
        """None while scans stream; otherwise what is wrong and what the driver is doing.

        While streaming, a gap of :attr:`SickLmsConfig.stale_s` since the last scan is a fault
        at once (the reader thread only re-initialises after ``scan_timeout_s``): the robot
        must not drive on an old clearance.
        """
        fault = self._fault
        if fault is None and time.monotonic() > self._fresh_until:
            late = time.monotonic() - self._fresh_until + self._cfg.stale_s
            return f"stale laser: no scan for {late:.2f} s"
        return fault

    def poll(self) -> list[LaserScan]:
        """Scans received since the last poll, oldest first; never blocks."""
        out: list[LaserScan] = []
        while True:
            try:
                out.append(self._scans.popleft())
            except IndexError:
                return out

    def close(self) -> None:
        """Stop continuous output (request mode 0x25), release the port; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        budget = self._cfg.reply_timeout_s * self._cfg.tries + 2.0
        self._thread.join(timeout=budget)
        if self._thread.is_alive():
            log.warning("LMS reader thread on %s did not stop within %.1f s", self._cfg.port, budget)

    def __enter__(self) -> SickLmsDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- extras ----------------------------------------------------------------------------

    @property
    def streaming(self) -> bool:
        """True once continuous output runs (until the next fault)."""
        return self._streaming.is_set()

    @property
    def baud(self) -> int | None:
        """The rate the sensor was last heard at, None before the first answer."""
        return self._baud

    def wait_ready(self, timeout_s: float) -> None:
        """Block until fresh scans stream; after ``timeout_s`` raise the fault as a DriverError.

        A stale stream is not ready: the reader thread is about to find out why it went quiet.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if self._streaming.wait(max(0.0, remaining)) and self.fault is None:
                return
            if remaining <= 0:
                raise self._fault_type(f"LMS on {self._cfg.port} not streaming: {self.fault}")
            time.sleep(min(0.01, max(0.0, remaining)))

    def stats(self) -> DriverStats:
        c = self._counts
        return DriverStats(
            scans=c["scans"],
            dropped_scans=c["dropped"],
            decode_errors=c["decode"],
            crc_errors=self._reader.crc_errors,
            framing_errors=self._reader.framing_errors,
            initialisations=c["init"],
        )

    # ---- reader thread ---------------------------------------------------------------------

    def _run(self) -> None:
        cfg = self._cfg
        try:
            while not self._stop.is_set():
                try:
                    if self._link is None:
                        self._reopen()
                    self._initialise()
                    self._stream()
                except _SensorRestarted as e:
                    self._set_fault(str(e))
                except (serial.SerialException, OSError) as e:
                    self._set_fault(f"link to {cfg.port} lost ({e}); reconnecting")
                    self._drop_link()
                    self._sleep(cfg.retry_delay_s)
                except DriverError as e:
                    kind = DriverError if isinstance(e, _NoAnswer) else type(e)
                    self._set_fault(f"{e}; retrying in {cfg.retry_delay_s:.1f} s", kind)
                    self._sleep(cfg.retry_delay_s)
        except _Stopped:
            pass
        except Exception:
            log.exception("LMS reader thread on %s failed", cfg.port)
            self._set_fault("driver thread crashed (see log)", DriverError)
        finally:
            self._shutdown()

    def _reopen(self) -> None:
        self._link = SerialLink(open_port(self._cfg.port))
        self._link_baud = POWER_ON_BAUD
        log.info("reopened %s", self._cfg.port)

    def _set_fault(self, message: str | None, kind: type[DriverError] = DriverError) -> None:
        if message is not None:
            self._streaming.clear()
            if message != self._fault:
                log.warning("LMS %s: %s", self._cfg.port, message)
        self._fault = message
        self._fault_type = kind

    def _sleep(self, seconds: float) -> None:
        if self._stop.wait(seconds):
            raise _Stopped

    def _drop_link(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
        self._pending.clear()
        self._reader.reset()

    def _shutdown(self) -> None:
        """Best effort on the way out: stop continuous output, then close the port."""
        link = self._link
        self._streaming.clear()
        self._fault = "closed"
        if link is None:
            return
        try:
            if self._baud is not None:
                self._stop_stream(link)
        except (serial.SerialException, OSError) as e:
            log.warning("could not stop LMS output on %s: %s", self._cfg.port, e)
        finally:
            self._drop_link()

    def _stop_stream(self, link: SerialLink) -> None:
        request = build_telegram(Command.MODE, bytes((Mode.REQUEST,)), self._cfg.address)
        for _ in range(self._cfg.tries):
            link.write(request)
            deadline = time.monotonic() + self._cfg.reply_timeout_s
            while time.monotonic() < deadline:
                for tel in self._reader.feed(link.read(0.02)):
                    if tel.command == Reply.MODE and tel.address is not None:
                        log.info("LMS on %s left continuous output", self._cfg.port)
                        return
        log.warning("LMS on %s did not confirm leaving continuous output", self._cfg.port)

    # ---- telegram exchange -----------------------------------------------------------------

    def _next(self, deadline: float) -> tuple[float, int, Telegram] | None:
        """The next received unit with the time its last byte arrived and its size on the
        wire, or None at ``deadline``.

        One read can hold several telegrams (the reader thread was late): the last byte read
        arrived at about the read's time, and each unit ended the line time of the bytes
        after it earlier, so telegrams batched in one read keep distinct, increasing times.
        """
        assert self._link is not None
        while not self._pending:
            if self._stop.is_set():
                raise _Stopped
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            data = self._link.read(min(remaining, 0.05))
            if data:
                t = self._clock()
                units = self._reader.feed(data)
                after = self._reader.buffered
                stamped: list[tuple[float, int, Telegram]] = []
                for tel in reversed(units):
                    size = _wire_size(tel)
                    stamped.append((t - wire_time_s(after, self._link_baud), size, tel))
                    after += size
                self._pending.extend(reversed(stamped))
        return self._pending.popleft()

    def _transact(
        self, command: int, data: bytes, reply: int, timeout_s: float, tries: int | None = None
    ) -> Telegram:
        """Send a telegram and return the reply with code ``reply``; resend on NAK/timeout.

        Raises _NoAnswer when nothing came, ProtocolError when every try was refused,
        _SensorRestarted on a power-up telegram.
        """
        assert self._link is not None
        raw = build_telegram(command, data, self._cfg.address)
        tries = self._cfg.tries if tries is None else tries
        refused = 0
        for _ in range(tries):
            self._link.write(raw)
            deadline = time.monotonic() + timeout_s
            while (item := self._next(deadline)) is not None:
                tel = item[2]
                if tel.command == Reply.POWER_UP and tel.address is not None:
                    self._baud = self._link_baud
                    raise _SensorRestarted("LMS power-cycled (power-up telegram); re-initialising")
                if tel.is_nak or tel.command == Reply.NOT_ACKNOWLEDGED:
                    refused += 1
                    log.debug("LMS refused %s", raw.hex())
                    break
                if tel.command == reply and tel.address is not None:
                    return tel
        what = f"telegram 0x{command:02X} {data.hex()}"
        if refused == tries:
            raise ProtocolError(f"LMS refused {what} {tries} times (NAK / 0x92)")
        raise _NoAnswer(
            f"no 0x{reply:02X} reply to {what} after {tries} tries "
            f"at {self._link_baud} baud on {self._cfg.port}"
        )

    def _mode(self, mode: int, extra: bytes = b"", what: str = "") -> None:
        tel = self._transact(Command.MODE, bytes((mode,)) + extra, Reply.MODE, self._cfg.mode_timeout_s)
        result = tel.data[0] if tel.data else -1
        if result != 0:
            reason = {1: "not possible (wrong password?)", 2: "LMI fault"}.get(result, "unknown")
            raise ProtocolError(f"LMS refused {what or f'mode 0x{mode:02X}'}: {reason}")

    def _settle(self) -> None:
        """Pause after a baud change and forget what arrived during it."""
        assert self._link is not None
        self._sleep(self._cfg.settle_s)
        self._link.discard_input()
        self._reader.reset()
        self._pending.clear()

    # ---- initialisation --------------------------------------------------------------------

    def _initialise(self) -> None:
        self._counts["init"] += 1
        cfg = self._cfg
        self._streaming.clear()  # the last fault (or "initialising") stays until streaming
        found = self._find_baud()
        self._mode(Mode.REQUEST, what="request mode")
        reply = self._transact(Command.STATUS, b"", Reply.STATUS, cfg.reply_timeout_s)
        with _codec_errors_as_protocol_errors():
            status = decode_status(reply)
        log.info("LMS on %s answers at %d baud: %s", cfg.port, found, status)
        if found != cfg.baud:
            self._switch_baud(cfg.baud)
        variant = cfg.variant
        tel = self._transact(Command.VARIANT, variant.encode(), Reply.VARIANT, cfg.mode_timeout_s)
        if tel.data[:1] != b"\x01" or tel.data[1:5] != variant.encode():
            raise ProtocolError(f"LMS rejected variant {variant.fov_deg}°/{variant.resolution_cdeg / 100}°")
        self._mode(Mode.INSTALLATION, cfg.password, "installation mode")
        block = self._transact(Command.READ_CONFIG, b"", Reply.CONFIG, cfg.config_timeout_s).data
        with _codec_errors_as_protocol_errors():
            wanted = patch_config_block(block, cfg.measuring_mode, cfg.units)
        if wanted != block:
            tel = self._transact(Command.WRITE_CONFIG, wanted, Reply.CONFIG_WRITTEN, cfg.config_timeout_s)
            if tel.data[:1] != b"\x01":
                raise ProtocolError("LMS refused the configuration (units / measuring mode)")
        self._mode(Mode.CONTINUOUS, what="continuous output")

    def _find_baud(self) -> int:
        """Probe the candidate rates; return the one the sensor answers at.

        Each probe asks the sensor to switch to the rate being probed: a no-op for a sensor
        already there, line noise at any other rate, and it tells an emulator behind a TCP
        link (where the host cannot change the wire speed) which rate the host is using.
        """
        assert self._link is not None
        order = baud_candidates((self._baud, self._cfg.baud))
        for baud in order:
            if not self._link.set_baud(baud):
                continue
            self._link_baud = baud
            self._link.discard_input()
            self._reader.reset()
            self._pending.clear()
            try:
                self._transact(
                    Command.MODE,
                    bytes((BAUD_MODES[baud],)),
                    Reply.MODE,
                    self._cfg.reply_timeout_s,
                    self._cfg.probe_tries,
                )
            except (_NoAnswer, ProtocolError):
                continue
            self._baud = baud
            self._settle()
            return baud
        rates = ", ".join(str(b) for b in order)
        raise _NoAnswer(
            f"no answer from the LMS on {self._cfg.port} at {rates} baud: "
            "check power, cable (RS-232 or RS-422) and port"
        )

    def _switch_baud(self, baud: int) -> None:
        assert self._link is not None
        current = self._link_baud
        if not self._link.set_baud(baud):
            raise DriverError(f"{self._cfg.port} cannot run at {baud} baud")
        self._link.set_baud(current)
        self._mode(BAUD_MODES[baud], what=f"{baud} baud")
        self._link.set_baud(baud)
        self._link_baud = baud
        self._baud = baud
        self._settle()
        try:
            self._transact(Command.STATUS, b"", Reply.STATUS, self._cfg.reply_timeout_s)
        except _NoAnswer as e:
            raise _NoAnswer(
                f"LMS switched to {baud} baud but does not answer at it "
                "(500 kbaud needs RS-422 and a UART that supports it)"
            ) from e
        log.info("LMS on %s now at %d baud", self._cfg.port, baud)

    # ---- streaming -------------------------------------------------------------------------

    def _stream(self) -> None:
        cfg = self._cfg
        self._fresh_until = time.monotonic() + cfg.stale_s  # the first scan is due
        self._set_fault(None)
        self._streaming.set()
        log.info("LMS on %s streaming at %d baud", cfg.port, self._link_baud)
        deadline = time.monotonic() + cfg.scan_timeout_s
        while True:
            item = self._next(deadline)
            if item is None:
                raise _NoAnswer(f"no scan from the LMS on {cfg.port} for {cfg.scan_timeout_s:.1f} s")
            t_rx, size, tel = item
            if tel.command == Reply.VALUES and tel.address is not None:
                try:
                    scan = decode_measurements(tel, cfg.measuring_mode, cfg.variant)
                except SickDecodeError as e:
                    self._counts["decode"] += 1
                    log.warning("dropping bad scan: %s", e)
                    continue
                # each scan ends after the previous one: keep stamps strictly increasing even
                # when an emulator's burst beats the line-rate estimate of _next
                stamp = max(t_rx - wire_time_s(size, self._link_baud), self._last_stamp + 1e-6)
                self._last_stamp = stamp
                self._push(self._laser_scan(scan, stamp))
                now = time.monotonic()
                self._fresh_until = now + cfg.stale_s
                deadline = now + cfg.scan_timeout_s
            elif tel.command == Reply.POWER_UP and tel.address is not None:
                self._baud = self._link_baud
                raise _SensorRestarted("LMS power-cycled (power-up telegram); re-initialising")

    def _push(self, scan: LaserScan) -> None:
        if len(self._scans) == self._scans.maxlen:
            self._counts["dropped"] += 1
        self._scans.append(scan)
        self._counts["scans"] += 1

    def _laser_scan(self, scan: Scan, stamp_s: float) -> LaserScan:
        """SI scan for the agent: NO_RETURN beams carry max range, flags per beam."""
        max_range = scan.max_range_m
        ranges = np.where(scan.no_return, max_range, scan.ranges_m)
        flags = np.where(scan.no_return, BeamFlag.NO_RETURN.value, BeamFlag.OK.value)
        flags = np.where(scan.dazzle, BeamFlag.DAZZLE.value, flags).astype(np.uint8)
        ranges.flags.writeable = False
        flags.flags.writeable = False
        return LaserScan(
            stamp_s=stamp_s,
            angle_min_rad=scan.angle_min_rad,
            angle_increment_rad=scan.angle_increment_rad,
            ranges_m=ranges,
            max_range_m=max_range,
            flags=flags,
            mount=self._cfg.mount,
        )


def baud_candidates(preferred: Iterable[int | None]) -> list[int]:
    """Probe order: ``preferred`` rates first, then every LMS rate, without repeats."""
    return list(dict.fromkeys(b for b in (*preferred, *BAUD_MODES) if b is not None))


def _wire_size(tel: Telegram) -> int:
    """Bytes ``tel`` occupied on the line."""
    if tel.address is None:
        return 1
    return len(tel.data) + (7 if tel.status is None else 8)
