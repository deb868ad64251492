"""Host connections of the emulated SICK LMS: a TCP socket or a pseudo-terminal.

A :class:`HostLine` is a byte pipe to one host plus what the emulator can know of the rate
the host talks at: a pty's termios speed is exact (pyserial's ``baudrate`` assignment really
changes it); over TCP the host cannot change a wire speed, so :class:`TcpLine` takes the rate
the host last named in a baud telegram. See :mod:`sim_agent.emulators.sick_lms` for how the
emulator uses it to stay deaf to a host at the wrong rate.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import termios
import tty
from collections.abc import Mapping
from types import MappingProxyType
from typing import ClassVar

from agent.wire.sick_lms import BAUD_MODES

log = logging.getLogger(__name__)


class HostLine:
    """One host connection: a byte pipe plus what the emulator knows of the host's rate."""

    def read(self, wait_s: float) -> bytes | None:
        """Bytes from the host within ``wait_s`` (b"" if none); None once the host is gone."""
        raise NotImplementedError

    def write(self, data: bytes) -> bool:
        """Send to the host; False if the connection broke."""
        raise NotImplementedError

    def host_baud(self) -> int | None:
        """The rate the host talks at, None when unknown."""
        raise NotImplementedError

    def note_baud_telegram(self, baud: int) -> None:
        """The host sent a baud telegram naming ``baud``."""

    def close(self) -> None:
        raise NotImplementedError


class TcpLine(HostLine):
    """A host on a TCP socket: its rate is the one it last named in a baud telegram."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(1.0)  # bounds sendall() when the host stops reading
        self._sock = sock
        self._declared: int | None = None

    def read(self, wait_s: float) -> bytes | None:
        try:
            ready, _, _ = select.select([self._sock], [], [], wait_s)
            if not ready:
                return b""
            data = self._sock.recv(4096)
        except (OSError, ValueError):
            return None
        return data or None

    def write(self, data: bytes) -> bool:
        try:
            self._sock.sendall(data)
        except OSError:
            return False
        return True

    def host_baud(self) -> int | None:
        return self._declared

    def note_baud_telegram(self, baud: int) -> None:
        self._declared = baud

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()


class PtyLine(HostLine):
    """A host on a pseudo-terminal: its rate is the slave's termios speed."""

    _SPEEDS: ClassVar[Mapping[int, int]] = MappingProxyType(
        {getattr(termios, f"B{b}"): b for b in BAUD_MODES if hasattr(termios, f"B{b}")}
    )  # termios speed code -> baud (some platforms lack B500000)

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or line editing before the host opens the port
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)

    def read(self, wait_s: float) -> bytes | None:
        try:
            ready, _, _ = select.select([self.master], [], [], wait_s)
            return os.read(self.master, 4096) if ready else b""
        except BlockingIOError:
            return b""
        except OSError:
            return None

    def write(self, data: bytes) -> bool:
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self.master, view) :]
        except BlockingIOError:
            log.debug("pty full: %d bytes lost (nobody reading)", len(view))
        except OSError:
            return False
        return True

    def host_baud(self) -> int | None:
        try:
            return self._SPEEDS.get(termios.tcgetattr(self.master)[5], -1)
        except termios.error:
            return -1

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
