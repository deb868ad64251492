"""Serial and socket link machinery the device drivers share: opening a port, closing it quietly.

Every driver reaches its device through a pyserial URL: a serial device (``/dev/ttyUSB0``),
``socket://host:port`` (a simulator or emulator), ``rfc2217://`` or ``loop://``. Opening one
fails in a handful of ways a user can fix (wrong name, missing ``dialout`` group, nothing
listening, another program holding the port); :func:`open_serial_url` turns each into the
typed errors of :mod:`agent.ports` with a message that says how. The P2OS base and the SICK
LMS open their ports with it, and a PTZ camera's serial control line can (9600 baud,
``timeout_s=0``, ``write_timeout_s=1.0``). :class:`SerialLink` wraps an open port for a reader
thread: reads that wait at most a bounded time, and a host baud rate that can be switched.
"""

from __future__ import annotations

import errno
import logging
import select
import time

import serial

from agent.ports import DeviceNotFound, DriverError, PermissionDeniedOnPort

log = logging.getLogger(__name__)

SIMULATOR_HINT = "start the simulator or emulator, or check the host and port"
"""What to do when nothing listens at a ``socket://`` URL (drivers name their own simulator)."""


def open_serial_url(
    url: str,
    baud: int,
    *,
    timeout_s: float | None = 0.0,
    write_timeout_s: float | None = None,
    exclusive: bool | None = None,
    device: str = "serial port",
    listener_hint: str = SIMULATOR_HINT,
) -> serial.SerialBase:
    """Open a pyserial URL at ``baud`` (8N1, no flow control), raising typed driver errors.

    Args:
        url: a device path or pyserial URL.
        baud: line speed (ignored by ``socket://``).
        timeout_s: read timeout: 0 never blocks, None blocks until data, else at most this long.
        write_timeout_s: longest a write may block; None blocks until written.
        exclusive: lock a device path against other programs (POSIX); None leaves pyserial's
            default. URLs such as ``socket://`` ignore it.
        device: what the port is, for messages (``"serial port"``, ``"LMS port"``, ...).
        listener_hint: what to do when nothing listens at a ``socket://`` URL.

    Raises:
        DeviceNotFound: no such device, or nothing listening at the address.
        PermissionDeniedOnPort: the device exists but this user may not open it.
        DriverError: anything else (port busy, bad URL or setting).
    """
    try:
        return serial.serial_for_url(
            url,
            baudrate=baud,
            timeout=timeout_s,
            write_timeout=write_timeout_s,
            exclusive=exclusive,
        )
    except serial.SerialException as e:
        raise explain_open_error(url, e, device=device, listener_hint=listener_hint) from e
    except ValueError as e:
        raise DriverError(f"bad port URL or setting {url!r}: {e}") from e


def explain_open_error(
    url: str, exc: BaseException, *, device: str = "serial port", listener_hint: str = SIMULATOR_HINT
) -> DriverError:
    """Map an open failure to DeviceNotFound / PermissionDeniedOnPort / DriverError with a hint.

    The errno is looked for along the exception chain (pyserial wraps the OSError).
    """
    codes: set[int] = set()
    e: BaseException | None = exc
    while e is not None:
        if isinstance(e, OSError) and isinstance(e.errno, int):
            codes.add(e.errno)
        e = e.__cause__ or e.__context__
    if codes & {errno.ENOENT, errno.ENODEV, errno.ENXIO}:
        return DeviceNotFound(
            f"{device} {url} not found: check the cable or USB adapter and the device name "
            f"(ls /dev/ttyUSB* /dev/ttyS*); original error: {exc}"
        )
    if codes & {errno.EACCES, errno.EPERM}:
        return PermissionDeniedOnPort(
            f"permission denied opening {url}: add this user to the 'dialout' group "
            f"(sudo usermod -aG dialout $USER, then log in again); original error: {exc}"
        )
    if errno.ECONNREFUSED in codes or "Connection refused" in str(exc):
        return DeviceNotFound(f"no {device} at {url}: nothing is listening there; {listener_hint}")
    if codes & {errno.EHOSTUNREACH, errno.ENETUNREACH}:
        return DeviceNotFound(f"no {device} at {url}: the host cannot be reached ({exc})")
    if codes & {errno.EBUSY, errno.EAGAIN} or "lock" in str(exc).lower():
        return DriverError(f"{url} is in use by another program (one program per port): {exc}")
    return DriverError(f"cannot open {url}: {exc}")


def close_quietly(port: serial.SerialBase) -> None:
    """Close a port that may already be broken; a failure is only logged (debug)."""
    try:
        port.close()
    except (serial.SerialException, OSError) as e:
        log.debug("closing %s failed: %s", getattr(port, "port", port), e)


class SerialLink:
    """An open port read without blocking past a bounded wait, with a switchable host baud rate.

    Waits with ``select`` where the port has a file descriptor (serial devices, pty,
    ``socket://``) and polls otherwise (``loop://``), so a reader thread can check its stop
    flag between reads.
    """

    def __init__(self, port: serial.SerialBase) -> None:
        self.port = port
        try:
            self._fd: int | None = port.fileno()
        except (AttributeError, NotImplementedError, serial.SerialException):
            self._fd = None  # e.g. loop://: poll instead of select

    def read(self, wait_s: float) -> bytes:
        """Bytes available now, waiting up to ``wait_s`` for the first one."""
        if self._fd is not None:
            ready, _, _ = select.select([self._fd], [], [], max(wait_s, 0.0))
            return self.port.read(65536) if ready else b""
        data = self.port.read(65536)
        if not data:
            time.sleep(min(max(wait_s, 0.0), 0.002))
        return data

    def write(self, data: bytes) -> None:
        self.port.write(data)

    def set_baud(self, baud: int) -> bool:
        """Switch the host side; False if this port cannot run at ``baud``."""
        try:
            self.port.baudrate = baud
        except (ValueError, serial.SerialException, OSError) as e:
            log.debug("port cannot run at %d baud: %s", baud, e)
            return False
        return True

    def discard_input(self) -> None:
        self.port.reset_input_buffer()

    def close(self) -> None:
        close_quietly(self.port)
