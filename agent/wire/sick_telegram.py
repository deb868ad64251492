"""SICK LMS 2xx telegram framing: layout, CRC-16, the received unit and the stream reader.

Telegram layout, CRC and addressing follow the SICK LMS 2xx telegram listing as implemented by
sicktoolbox, ARIA and Player (see ``shared/protocols/sick_lms2xx.md``):

    STX(0x02) ADDR LEN(LE16) CMD DATA... [STATUS] CRC(LE16)

LEN counts CMD + DATA (+ STATUS in sensor replies); the CRC covers STX up to the last
data/status byte. Sensor replies carry address ``0x80 + LMS address`` and end in a status
byte. Pure (no I/O); what the telegrams mean is in :mod:`agent.wire.sick_lms`.
"""

from __future__ import annotations

import heapq
import math
import struct
from array import array
from collections.abc import Collection
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

# --------------------------------------------------------------------------------------------
# Protocol constants
# --------------------------------------------------------------------------------------------

STX: Final = 0x02
ACK: Final = 0x06
NAK: Final = 0x15
REPLY_ADDRESS_BIT: Final = 0x80
MAX_LEN: Final = 812
"""Largest LEN field accepted (sicktoolbox's cap; a 401-value scan has LEN 806)."""
STATUS_OK: Final = 0x10
"""Status byte an LMS sends in normal operation."""

# --------------------------------------------------------------------------------------------
# Framing
# --------------------------------------------------------------------------------------------


def crc16(data: bytes) -> int:
    """SICK's CRC-16 (generator 0x8005, previous byte folded in) over ``data``.

    ``data`` is the telegram from STX up to the last data/status byte; the result is sent
    low byte first. Not a standard table-driven CRC: each step XORs the current byte in the
    low half and the previous byte in the high half of the register.
    """
    crc = 0
    prev = 0
    for b in data:
        crc = ((crc & 0x7FFF) << 1) ^ 0x8005 if crc & 0x8000 else crc << 1
        crc ^= b | (prev << 8)
        prev = b
    return crc


# --------------------------------------------------------------------------------------------
# Window CRCs in O(1): the CRC as a polynomial hash
# --------------------------------------------------------------------------------------------
# Each step of :func:`crc16` is ``crc = x*crc + (b + x^8 prev)`` in GF(2)[x] modulo
# P = x^16 + x^15 + x^2 + 1 (0x8005 with the x^16 bit), so the CRC of bytes m_s..m_{e-1} is
# sum x^(e-1-j) (1 + x^7) m_j + x^7 m_{e-1}: a polynomial rolling hash of u_j = m_j ^ (m_j << 7).
# With the prefix R[k+1] = x R[k] + u_k kept for the reader's buffer, the hash of any window
# is R[e] + x^(e-s) R[s], so a candidate telegram's CRC costs a few table look-ups instead of
# a Python loop over its (up to 818) bytes; line noise full of STX bytes stays linear and cheap.

_POLY: Final = 0x18005
_PERIOD: Final = 32767
"""Multiplicative order of x modulo P = (x + 1)(x^15 + x + 1), whose second factor is primitive."""


def _powers(n: int) -> list[int]:
    """x^k mod P for k = 0..n-1."""
    out, r = [], 1
    for _ in range(n):
        out.append(r)
        r <<= 1
        if r & 0x10000:
            r ^= _POLY
    return out


_X: Final = np.array(_powers(_PERIOD + 16), dtype=np.uint32)
"""x^k mod P for k = 0 .. period + 15 (x^period = 1)."""


def _mul_xk(a: NDArray[np.uint32], k: NDArray[np.int64]) -> NDArray[np.uint32]:
    """a * x^k mod P elementwise (a < 2^16, k >= 0, both arrays or broadcastable)."""
    k = k % _PERIOD
    out = np.zeros(np.broadcast(a, k).shape, dtype=np.uint32)
    for bit in range(16):
        out ^= ((a >> np.uint32(bit)) & np.uint32(1)) * _X[k + bit]
    return out


_SHIFT_ROWS: Final = MAX_LEN + 4 + 1 + 8
_SHIFT: Final[list[int]] = (
    np.bitwise_xor.reduce(
        ((np.arange(256, dtype=np.uint32)[None, :, None] >> np.arange(8, dtype=np.uint32)) & 1)
        * _X[np.arange(_SHIFT_ROWS)[:, None, None] + np.arange(8)[None, None, :]],
        axis=2,
    )
    .ravel()
    .tolist()
)
"""_SHIFT[k * 256 + b] = x^k * b mod P, for windows up to a MAX_LEN telegram (k <= MAX_LEN + 12)."""

_U: Final = [b ^ (b << 7) for b in range(256)]
"""(1 + x^7) * b for a byte b (degree <= 14: no reduction needed)."""

_VECTOR_MIN: Final = 256
"""Chunks at least this long extend the prefix with numpy; shorter ones with a Python loop."""


def _extend_prefix(prefix: array[int], data: bytes | bytearray) -> None:
    """Append R[k+1] = x R[k] + u(data[k]) to ``prefix`` (which holds at least one value)."""
    n = len(data)
    if n < _VECTOR_MIN:
        r = prefix[-1]
        u = _U
        for b in data:
            r <<= 1
            if r & 0x10000:
                r ^= _POLY
            r ^= u[b]
            prefix.append(r)
        return
    m = np.frombuffer(bytes(data), dtype=np.uint8).astype(np.uint32)
    j = np.arange(n, dtype=np.int64)
    terms = _mul_xk(m ^ (m << np.uint32(7)), -j)  # x^-j u_j
    sums = np.bitwise_xor.accumulate(terms)  # sum_{i<=j} x^-i u_i
    start = np.full(n, prefix[-1], dtype=np.uint32)
    values = _mul_xk(start, j + 1) ^ _mul_xk(sums, j)  # x^(j+1) R[0] + x^j sums[j]
    prefix.frombytes(values.astype(np.uint16).tobytes())


def _window_crc(prefix: array[int], buf: bytearray, start: int, stop: int) -> int:
    """crc16(buf[start:stop]) from the prefix hash (stop - start <= MAX_LEN + 4)."""
    rs = prefix[start]
    k = (stop - start) << 8
    h = prefix[stop] ^ _SHIFT[k | (rs & 0xFF)] ^ _SHIFT[k + 2048 | (rs >> 8)]
    return h ^ (buf[stop - 1] << 7)


def build_telegram(command: int, data: bytes = b"", address: int = 0) -> bytes:
    """A complete telegram: header, ``command``, ``data`` (with any status byte) and CRC.

    ``address`` is the LMS address for host → LMS telegrams and ``0x80 + address`` for
    replies. Raises ValueError when the telegram would exceed :data:`MAX_LEN`.
    """
    length = 1 + len(data)
    if length > MAX_LEN:
        raise ValueError(f"telegram of LEN {length} exceeds the LMS limit of {MAX_LEN}")
    body = bytes((STX, address & 0xFF, length & 0xFF, length >> 8, command & 0xFF)) + data
    return body + struct.pack("<H", crc16(body))


@dataclass(frozen=True, slots=True)
class Telegram:
    """One received unit: a framed telegram or a single ACK/NAK byte.

    For ACK/NAK, ``address`` is None and ``command`` is 0x06/0x15. In sensor replies
    (address bit 0x80 set) ``status`` is the trailing status byte and ``data`` excludes it;
    host telegrams have ``status`` None.
    """

    address: int | None
    command: int
    data: bytes = b""
    status: int | None = None

    @property
    def is_ack(self) -> bool:
        return self.address is None and self.command == ACK

    @property
    def is_nak(self) -> bool:
        return self.address is None and self.command == NAK

    def encode(self) -> bytes:
        """The bytes of this unit on the wire."""
        if self.address is None:
            return bytes((self.command,))
        tail = b"" if self.status is None else bytes((self.status,))
        return build_telegram(self.command, self.data + tail, self.address)


class TelegramReader:
    """Incremental telegram parser that resynchronises after garbage and never raises.

    Bytes are searched for STX; a candidate is accepted when its address is acceptable,
    its LEN is plausible and its CRC matches, otherwise the parser moves one byte on. A
    candidate that cannot complete yet is abandoned early when a complete valid telegram
    starts inside it, so a false STX in line noise never hides the next real telegram.
    Single ACK/NAK bytes between telegrams are reported as :class:`Telegram` markers (line
    noise can fake one; callers treat them as hints).

    ``addresses`` restricts accepted address bytes (the driver accepts only replies from its
    LMS, the emulator only telegrams to it); None accepts any. Valid telegrams to other
    addresses are skipped whole and counted in ``foreign_telegrams``.

    Bytes can arrive one at a time (a serial port at 38400 baud): each STX inside a pending
    candidate is classified once, and an incomplete one is looked at again only when enough
    bytes for it have arrived, so a telegram fed byte by byte costs no more than linear work.
    """

    def __init__(self, addresses: Collection[int] | None = None) -> None:
        self._addresses = None if addresses is None else frozenset(addresses)
        self._buf = bytearray()
        self._prefix = array("H", (0,))  # rolling CRC hash: _prefix[k] covers _buf[:k] (see _window_crc)
        self._base = 0  # stream offset of _buf[0]
        self._seen = 0  # stream offset up to which STX bytes inside candidates were classified
        # incomplete inner candidates as (stream length it needs, stream offset), a min-heap
        self._waiting: list[tuple[int, int]] = []
        self._wake: float = 0  # while a candidate is pending: stream length worth looking at
        self.telegrams = 0
        self.foreign_telegrams = 0
        self.crc_errors = 0
        self.framing_errors = 0
        self.discarded_bytes = 0

    def reset(self) -> None:
        """Drop buffered bytes (after a baud change or reconnect); counters are kept."""
        self._base += len(self._buf)
        self._seen = self._base
        self._buf.clear()
        self._prefix = array("H", (0,))
        self._waiting.clear()
        self._wake = 0

    @property
    def buffered(self) -> int:
        """Bytes held back after the last :meth:`feed`: the start of an incomplete telegram.

        They all arrived after the last unit that feed returned ended.
        """
        return len(self._buf)

    def feed(self, data: bytes) -> list[Telegram]:
        """Add received bytes; return the units completed by them, oldest first."""
        buf = self._buf
        buf += data
        _extend_prefix(self._prefix, data)
        if self._wake > self._base + len(buf) and STX not in data:
            # a candidate is pending and these bytes neither complete it, nor any candidate
            # inside it, nor start a new one: nothing can change
            self._seen = self._base + len(buf)
            return []
        self._wake = 0
        out: list[Telegram] = []
        pos = 0
        while pos < len(buf):
            start = buf.find(STX, pos)
            if start < 0:
                start = len(buf)
            if start > pos:
                self._skip(buf, pos, start, out)
                pos = start
                continue
            status, end = self._check(buf, start)
            if status == "ok":
                out.append(self._unit(buf, start, end))
                self.telegrams += 1
                pos = end
            elif status == "foreign":
                self.foreign_telegrams += 1
                pos = end
            elif status == "short" and not self._valid_inside(buf, start):
                # wait for more bytes: nothing changes before this many have arrived
                self._wake = min(self._needs(buf, start), self._waiting[0][0] if self._waiting else math.inf)
                break
            else:
                if status == "crc":
                    self.crc_errors += 1
                else:
                    self.framing_errors += 1
                self.discarded_bytes += 1
                pos = start + 1
        del buf[:pos]
        del self._prefix[:pos]
        self._base += pos
        self._seen = max(self._seen, self._base)
        return out

    def _skip(self, buf: bytearray, pos: int, stop: int, out: list[Telegram]) -> None:
        for b in buf[pos:stop]:
            if b in (ACK, NAK):
                out.append(Telegram(None, b))
            else:
                self.discarded_bytes += 1

    def _check(self, buf: bytearray, start: int) -> tuple[str, int]:
        """Classify the candidate at ``start``: ok, foreign, short, crc or framing.

        A complete, CRC-valid telegram to another address (e.g. the host's own echo on a
        shared line) is "foreign" and skipped whole; an incomplete one is not waited for.
        """
        have = len(buf) - start
        foreign = have >= 2 and self._addresses is not None and buf[start + 1] not in self._addresses
        if have < 4:
            return ("framing" if foreign else "short"), 0
        length = buf[start + 2] | (buf[start + 3] << 8)
        minimum = 2 if buf[start + 1] & REPLY_ADDRESS_BIT else 1
        if not minimum <= length <= MAX_LEN:
            return "framing", 0
        end = start + length + 6
        if len(buf) < end:
            return ("framing" if foreign else "short"), 0
        crc = buf[end - 2] | (buf[end - 1] << 8)
        if _window_crc(self._prefix, buf, start, end - 2) != crc:
            return ("framing" if foreign else "crc"), 0
        return ("foreign" if foreign else "ok"), end

    def _valid_inside(self, buf: bytearray, start: int) -> bool:
        """Whether a complete valid telegram starts after ``start`` (the candidate is false).

        Bytes never change once received, so a verdict on an inner candidate is final
        except "short", which is kept in ``_waiting`` with the stream length it needs.
        """
        base, have = self._base, self._base + len(buf)
        waiting = self._waiting
        while waiting and waiting[0][0] <= have:  # only these can have changed
            _, key = heapq.heappop(waiting)
            k = key - base
            if k <= start:
                continue  # at or before the candidate in hand: never looked at again
            status = self._check(buf, k)[0]
            if status in ("ok", "short"):
                heapq.heappush(waiting, (self._needs(buf, k), key))
                if status == "ok":
                    return True
        k = buf.find(STX, max(start + 1, self._seen - base))
        while k >= 0:
            status = self._check(buf, k)[0]
            if status in ("ok", "short"):
                heapq.heappush(waiting, (self._needs(buf, k), base + k))
                if status == "ok":
                    self._seen = base + k + 1
                    return True
            k = buf.find(STX, k + 1)
        self._seen = have
        return False

    def _needs(self, buf: bytearray, k: int) -> int:
        """Stream length at which the candidate at ``k`` can be complete (the header first)."""
        if len(buf) - k < 4:
            return self._base + k + 4
        return self._base + k + (buf[k + 2] | (buf[k + 3] << 8)) + 6

    @staticmethod
    def _unit(buf: bytearray, start: int, end: int) -> Telegram:
        address = buf[start + 1]
        payload = bytes(buf[start + 4 : end - 2])
        if address & REPLY_ADDRESS_BIT:
            return Telegram(address, payload[0], payload[1:-1], payload[-1])
        return Telegram(address, payload[0], payload[1:])
