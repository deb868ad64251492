"""The robot side of the P2OS wire: what a Pioneer (or MobileSim) sends, and how it reads commands.

The agent only ever decodes robot packets and encodes host commands (``agent.wire.p2os``,
``agent.wire.p2os_sip``, ``agent.wire.mobilesim``); the emulator needs the other direction.
These encoders lay the packets out from the same field tables the decoders read, so a
round trip through both is exact. Payloads come without the frame: wrap them in
:func:`agent.wire.p2os.build_packet`.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from agent.wire.mobilesim import SIM_LASER_PER_PACKET, SIMSTAT_FORMAT, SimStat
from agent.wire.p2os import (
    ARG_INT,
    ARG_NEGINT,
    ARG_STR,
    CONFIG_FIELDS,
    P2osDecodeError,
    PacketType,
    pack_field,
)
from agent.wire.p2os_sip import SIP_TAIL_FIELDS, Sip

# --------------------------------------------------------------------------------------------
# Host commands, as the robot reads them
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Command:
    """A decoded host-to-robot command (what the robot side sees).

    ``value`` is the signed integer argument (sign and magnitude applied) when the type byte is
    0x3B/0x1B; ``data`` the byte block for 0x2B; ``raw`` every byte after the command number,
    for commands with their own layout (SETO with three ints, SIM_SET_POSE).
    """

    number: int
    arg_type: int | None = None
    value: int | None = None
    data: bytes = b""
    raw: bytes = b""


def decode_command(payload: bytes) -> Command:
    """Decode a command payload leniently: short arguments give ``value=None``, never an error.

    Raises:
        P2osDecodeError: the payload is empty.
    """
    if not payload:
        raise P2osDecodeError("empty command payload")
    number, raw = payload[0], bytes(payload[1:])
    if not raw:
        return Command(number)
    arg_type = raw[0]
    if arg_type in (ARG_INT, ARG_NEGINT):
        value = None
        if len(raw) >= 3:
            magnitude = raw[1] | (raw[2] << 8)
            value = -magnitude if arg_type == ARG_NEGINT else magnitude
        return Command(number, arg_type, value, b"", raw)
    if arg_type == ARG_STR:
        length = raw[1] if len(raw) > 1 else 0
        return Command(number, arg_type, None, raw[2 : 2 + length], raw)
    return Command(number, arg_type, None, b"", raw)


def _s8(b: int) -> int:
    return b - 256 if b > 127 else b


def vel2_units(cmd: Command) -> tuple[int, int]:
    """(left, right) wheel speeds in Vel2Divisor units from a VEL2 command, in either encoding.

    Player sends ``3B right left`` with raw signed bytes; ARIA treats ``left << 8 | right`` as a
    signed short and sends a negative word as 0x1B plus its magnitude. Both give the same word.
    """
    if cmd.value is None:
        raise P2osDecodeError("VEL2 needs an integer argument")
    word = cmd.value & 0xFFFF
    return _s8(word >> 8), _s8(word & 0xFF)


# --------------------------------------------------------------------------------------------
# Robot packets
# --------------------------------------------------------------------------------------------


def encode_sync2(name: str, robot_class: str, subclass: str) -> bytes:
    """SYNC2 reply payload: type 2 and three NUL-terminated strings."""
    return bytes((PacketType.SYNC2,)) + b"".join(
        pack_field("str", s) for s in (name, robot_class, subclass)
    )


def encode_sip(sip: Sip) -> bytes:
    """SIP payload for the robot side (positions are sent as 16-bit accumulators)."""
    parts = [
        bytes((sip.packet_type & 0xFF,)),
        struct.pack(
            "<HHhhhBHhHBB",
            sip.x_raw & 0xFFFF,
            sip.y_raw & 0xFFFF,
            sip.theta_raw,
            sip.left_raw,
            sip.right_raw,
            sip.battery_dv,
            sip.stall_bumpers,
            sip.control_raw,
            sip.flags,
            sip.compass_raw,
            len(sip.sonars),
        ),
    ]
    parts.extend(struct.pack("<BH", index, raw) for index, raw in sip.sonars)
    for name, kind in SIP_TAIL_FIELDS:
        value = getattr(sip, name)
        if value is None:
            break
        parts.append(pack_field(kind, value))
    return b"".join(parts)


def encode_config(values: Mapping[str, int | str] | None = None, **overrides: int | str) -> bytes:
    """CONFIG payload: MobileSim's p2dx defaults, updated from ``values`` and ``overrides``."""
    merged: dict[str, int | str] = {name: default for name, _, default in CONFIG_FIELDS}
    for source in (values or {}, overrides):
        for key, value in source.items():
            if key not in merged:
                raise ValueError(f"unknown CONFIG field {key!r}")
            merged[key] = value
    body = b"".join(pack_field(kind, merged[name]) for name, kind, _ in CONFIG_FIELDS)
    return bytes((PacketType.CONFIG,)) + body


def encode_seraux(data: bytes, aux: int = 1) -> bytes:
    """SERAUX payload carrying ``data`` from AUX port ``aux`` (1 or 2)."""
    kind = {1: PacketType.SERAUX, 2: PacketType.SERAUX2}[aux]
    return bytes((kind,)) + bytes(data)


def _int16(v: int) -> int:
    return ((int(v) + 32768) % 65536) - 32768


def encode_sim_laser(
    ranges_mm: Sequence[int],
    *,
    extended: bool = False,
    pose_mm_deg: tuple[int, int, int] = (0, 0, 0),
    reflectance: Sequence[int] | None = None,
    laser_index: int = 0,
    flags: int = 0,
) -> list[bytes]:
    """Payloads of one full scan as MobileSim sends it (32 readings per packet, 0x60 or 0x61)."""
    total = len(ranges_mm)
    clipped = [max(0, min(0xFFFF, int(r))) for r in ranges_mm]
    refl = [0] * total if reflectance is None else [int(v) & 0xFF for v in reflectance]
    out: list[bytes] = []
    first = 0
    while True:
        chunk = clipped[first : first + SIM_LASER_PER_PACKET]
        head = struct.pack("<HHB", total, first, len(chunk))
        if extended:
            body = b"".join(
                struct.pack("<HBBB", r, refl[first + k], 0, 0) for k, r in enumerate(chunk)
            )
            out.append(
                bytes((PacketType.SIM_LASER_EXT,)) + head + body + bytes((laser_index, flags))
            )
        else:
            pose = struct.pack("<hhh", *(_int16(v) for v in pose_mm_deg))
            body = struct.pack(f"<{len(chunk)}H", *chunk)
            out.append(bytes((PacketType.SIM_LASER,)) + pose + head + body)
        first += len(chunk)
        if first >= total:
            return out


def encode_simstat(stat: SimStat) -> bytes:
    """SIMSTAT payload: two strings, flags, three intervals, then eleven int32 fields."""
    return (
        bytes((PacketType.SIM_STAT,))
        + pack_field("str", stat.text1)
        + pack_field("str", stat.text2)
        + struct.pack(
            SIMSTAT_FORMAT,
            stat.flags,
            stat.sim_interval_ms,
            stat.real_interval_ms,
            stat.last_interval_ms,
            stat.true_x_mm,
            stat.true_y_mm,
            stat.true_z_mm,
            stat.true_th_deg,
            stat.lat_e7,
            stat.lon_e7,
            stat.alt_cm,
            stat.dop_x100,
            stat.odom_err_x,
            stat.odom_err_y,
            stat.odom_err_th,
        )
    )
