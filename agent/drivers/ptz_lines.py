"""The PTZ camera's control line: a host serial port, or the robot's P2OS AUX port.

A :class:`ControlLine` moves camera bytes and never blocks. :class:`SerialControlLine` opens a
host port or pyserial URL through :func:`agent.drivers.link.open_serial_url` (so a missing port
or a missing ``dialout`` group is a clear error); :class:`AuxControlLine` sends through P2OS
``TTY2`` packets and receives the ``SERAUX`` bytes the base driver hands it, which is how a
camera wired to the robot's AUX port is reached.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Protocol

from agent.drivers.link import close_quietly, open_serial_url


class ControlLine(Protocol):
    """The camera's serial line: bytes out, bytes in (never blocking)."""

    def write(self, data: bytes) -> None:
        """Send camera bytes."""

    def read(self) -> bytes:
        """Camera bytes received since the last read (possibly none); never blocks."""
        ...

    def request(self, count: int) -> None:
        """Tell the line that ``count`` reply bytes are expected (P2OS must ask for them)."""

    def close(self) -> None:
        """Release the line."""


TTY2_MAX_BYTES = 195
GETAUX_MAX_BYTES = 200


class AuxControlLine:
    """A camera on the robot's AUX port: writes go through P2OS, replies are fed back.

    ``send(data)`` must send the bytes as one P2OS ``TTY2`` (42) string packet and
    ``request(count)`` must send ``GETAUX count`` (43) so that P2OS returns buffered camera
    bytes in a ``SERAUX`` packet (with the P2OS driver: ``conn.send_aux``, ``conn.request_aux``).
    The base driver calls :meth:`feed` with the camera bytes of every SERAUX packet (from its
    reader thread); :meth:`read` drains what was fed. Without ``request`` the line is
    unidirectional (a common wiring: the AUX receive line is often not connected).
    """

    def __init__(
        self,
        send: Callable[[bytes], object],
        request: Callable[[int], object] | None = None,
    ) -> None:
        self._send = send
        self._request = request
        self._lock = threading.Lock()
        self._rx = bytearray()

    def write(self, data: bytes) -> None:
        """Send camera bytes; split only if they exceed one TTY2 packet (never for a camera)."""
        for i in range(0, len(data), TTY2_MAX_BYTES):
            self._send(bytes(data[i : i + TTY2_MAX_BYTES]))

    def feed(self, data: bytes) -> None:
        """Camera bytes that arrived in a SERAUX packet (called from the base driver)."""
        with self._lock:
            self._rx += data
            del self._rx[:-1024]  # bounded: a camera never has more than a few replies queued

    def read(self) -> bytes:
        with self._lock:
            out = bytes(self._rx)
            self._rx.clear()
        return out

    def request(self, count: int) -> None:
        if count > 0 and self._request is not None:
            self._request(min(count, GETAUX_MAX_BYTES))

    def close(self) -> None:
        """Nothing to release: the base driver owns the robot link."""


class SerialControlLine:
    """A camera on a host serial port or pyserial URL (9600 8N1, no flow control)."""

    def __init__(self, url: str, baudrate: int = 9600) -> None:
        self._port = open_serial_url(
            url, baudrate, timeout_s=0.0, write_timeout_s=1.0, device="camera port"
        )

    def write(self, data: bytes) -> None:
        self._port.write(data)

    def read(self) -> bytes:
        n = self._port.in_waiting
        return bytes(self._port.read(n)) if n else b""

    def request(self, count: int) -> None:
        """Replies arrive by themselves on a host port."""

    def close(self) -> None:
        close_quietly(self._port)
