"""The sensor side of the SICK LMS wire: the telegrams an LMS 200 sends, for the emulator.

The driver only decodes sensor replies (``agent.wire.sick_lms``); the emulator
(:mod:`sim_agent.emulators.sick_lms`) needs the other direction: reply and power-up
telegrams, ranges in metres turned into 16-bit measured values, 0xB0 telegrams, status data
and a factory configuration block. Offsets and bit layouts are the decoders' own, so a round
trip through both is exact.
"""

from __future__ import annotations

import struct

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agent.wire.sick_lms import CONFIG_BLOCK_LEN, RANGE_MODES, STATUS_DATA_LEN, Reply, Units, Variant
from agent.wire.sick_telegram import REPLY_ADDRESS_BIT, STATUS_OK, build_telegram


def encode_reply(code: int, data: bytes = b"", status: int = STATUS_OK, address: int = 0) -> bytes:
    """A sensor reply telegram: reply ``code``, ``data``, the status byte and CRC."""
    return build_telegram(code, data + bytes((status,)), REPLY_ADDRESS_BIT | address)


def encode_power_up(
    ident: bytes = b"LMS200;30106;V02.10 ", status: int = STATUS_OK, address: int = 0
) -> bytes:
    """The 0x90 telegram an LMS sends unprompted when it has booted (ASCII identification)."""
    return encode_reply(Reply.POWER_UP, ident, status, address)


def encode_ranges(
    ranges_m: ArrayLike,
    units: Units,
    measuring_mode: int = 0x00,
    *,
    no_return: ArrayLike | None = None,
    dazzle: ArrayLike | None = None,
) -> NDArray[np.uint16]:
    """Sensor side: ranges in metres → 16-bit measured values.

    Ranges that are not finite, negative, flagged ``no_return`` or beyond the representable
    range become the all-ones "no echo" code; ``dazzle`` sets the dazzle bit (mode 0x00 only).
    """
    mode = RANGE_MODES[measuring_mode]
    r = np.asarray(ranges_m, dtype=np.float64)
    finite = np.isfinite(r)
    counts = np.rint(np.where(finite, r, 0.0) / units.metres)
    bad = ~finite | (counts < 0) | (counts >= mode.first_error_code)
    if no_return is not None:
        bad |= np.asarray(no_return, dtype=np.bool_)
    values = np.where(bad, mode.mask, counts).astype(np.uint16)
    if dazzle is not None and mode.dazzle_bit is not None:
        values |= np.asarray(dazzle, dtype=np.uint16) << np.uint16(mode.dazzle_bit)
    return values


def encode_measurements(
    values: ArrayLike,
    units: Units,
    *,
    partial_offset_cdeg: int | None = None,
    scan_index: int | None = None,
    status: int = STATUS_OK,
    address: int = 0,
) -> bytes:
    """Sensor side: a 0xB0 telegram carrying raw 16-bit ``values`` (flag bits included).

    ``partial_offset_cdeg`` (0, 25, 50, 75) marks a partial scan; None a complete one.
    ``scan_index`` appends the real-time scan index byte.
    """
    raw = np.asarray(values, dtype="<u2")
    count = len(raw) | (int(units) << 14)
    if partial_offset_cdeg is not None:
        count |= 0x2000 | ((partial_offset_cdeg // 25) & 0x3) << 11
    data = struct.pack("<H", count) + raw.tobytes()
    if scan_index is not None:
        data += bytes((scan_index & 0xFF,))
    return encode_reply(Reply.VALUES, data, status, address)


def encode_status_data(
    *,
    operating_mode: int,
    variant: Variant,
    measuring_mode: int,
    units: Units,
    address: int = 0,
    software_version: bytes = b"V02.10 ",
    motor_revolutions: int = 4500,
) -> bytes:
    """Sensor side: the data of an 0xB1 reply (offsets from sicktoolbox, the rest zero)."""
    d = bytearray(STATUS_DATA_LEN)
    d[0:7] = software_version[:7].ljust(7)
    d[7] = operating_mode
    d[8] = 0  # device status: OK
    d[66:68] = struct.pack("<H", motor_revolutions)
    d[101] = measuring_mode
    d[106:110] = variant.encode()
    d[119] = address
    d[121] = int(units)
    return bytes(d)


def default_config_block() -> bytes:
    """Sensor side: a factory-like configuration block (mode 0x00, cm units)."""
    block = bytearray(CONFIG_BLOCK_LEN)
    block[2] = 0x46  # stop threshold
    return bytes(block)
