"""MobileSim's P2OS extensions: the simulated laser (0x60 / 0x61) and SIMSTAT (0x62).

MobileSim (and ``sim_agent.emulators.p2os``) stream a simulated SICK laser as chunks of at most
32 readings after each SIP, and answer SIM_STAT with the simulator's timing and the robot's
true pose. Decoding only; the robot-side encoders live with the emulator
(``sim_agent.emulators.p2os_robot_side``). Layouts follow the project's ``mobilesim.md``.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from agent.types import Pose2, wrap_angle
from agent.wire.p2os import FieldCursor, P2osDecodeError, PacketType

SIM_LASER_PER_PACKET = 32
"""MobileSim sends at most 32 readings per laser packet."""


@dataclass(frozen=True, slots=True)
class SimLaserChunk:
    """One MobileSim laser packet: readings ``first .. first+len-1`` of a ``total``-beam scan.

    ``pose_mm_deg`` (0x60 only) is the robot's odometry pose in plain mm and degrees;
    ``reflectance``, ``laser_index`` and ``flags`` (bit 0: teleported) only come with 0x61.
    """

    extended: bool
    total: int
    first: int
    ranges_mm: tuple[int, ...]
    pose_mm_deg: tuple[int, int, int] | None = None
    reflectance: tuple[int, ...] | None = None
    laser_index: int | None = None
    flags: int | None = None


def decode_sim_laser(payload: bytes) -> SimLaserChunk:
    """Decode a MobileSim laser packet (0x60 plain, 0x61 extended)."""
    if not payload or payload[0] not in (PacketType.SIM_LASER, PacketType.SIM_LASER_EXT):
        raise P2osDecodeError("not a MobileSim laser packet")
    extended = payload[0] == PacketType.SIM_LASER_EXT
    c = FieldCursor(payload, 1)
    pose = None
    if not extended:
        pose = (c.int_("s16"), c.int_("s16"), c.int_("s16"))
    total, first, n = c.int_("u16"), c.int_("u16"), c.int_("u8")
    if not extended:
        ranges = tuple(c.int_("u16") for _ in range(n))
        return SimLaserChunk(False, total, first, ranges, pose_mm_deg=pose)
    ranges_l: list[int] = []
    refl: list[int] = []
    for _ in range(n):
        ranges_l.append(c.int_("u16"))
        refl.append(c.int_("u8"))
        c.int_("u8")
        c.int_("u8")
    index = c.int_("u8") if c.remaining >= 1 else None
    flags = c.int_("u8") if c.remaining >= 1 else None
    return SimLaserChunk(True, total, first, tuple(ranges_l), None, tuple(refl), index, flags)


@dataclass(frozen=True, slots=True)
class SimStat:
    """MobileSim's SIMSTAT packet (0x62): simulator timing and the robot's true pose.

    Positions in mm, heading in whole degrees (not normalised), GPS fields scaled as on the
    wire (lat/lon x 1e7, altitude cm, DOP x 100, -1 = no GPS).
    """

    true_x_mm: int = 0
    true_y_mm: int = 0
    true_th_deg: int = 0
    true_z_mm: int = 0
    flags: int = 0
    sim_interval_ms: int = 100
    real_interval_ms: int = 100
    last_interval_ms: int = 100
    lat_e7: int = 0
    lon_e7: int = 0
    alt_cm: int = 0
    dop_x100: int = -1
    odom_err_x: int = 0
    odom_err_y: int = 0
    odom_err_th: int = 0
    text1: str = ""
    text2: str = ""

    @property
    def truth(self) -> Pose2:
        """The true pose in SI units, heading wrapped to [-pi, pi)."""
        return Pose2(
            self.true_x_mm / 1000.0,
            self.true_y_mm / 1000.0,
            wrap_angle(math.radians(self.true_th_deg)),
        )


SIMSTAT_FORMAT = "<IHHHiiiiiiiiiii"
"""struct layout of the SIMSTAT fields after its two strings: flags, three intervals (ms),
true x, y, z, heading, latitude, longitude, altitude, DOP and the three odometry errors."""


def decode_simstat(payload: bytes) -> SimStat:
    """Decode a SIMSTAT packet (two NUL-terminated strings, then :data:`SIMSTAT_FORMAT`)."""
    if not payload or payload[0] != PacketType.SIM_STAT:
        raise P2osDecodeError("not a SIMSTAT packet")
    c = FieldCursor(payload, 1)
    text1, text2 = c.cstr(), c.cstr()
    if c.remaining < struct.calcsize(SIMSTAT_FORMAT):
        raise P2osDecodeError("SIMSTAT packet too short")
    (flags, sim_i, real_i, last_i, x, y, z, th, lat, lon, alt, dop, ex, ey, eth) = (
        struct.unpack_from(SIMSTAT_FORMAT, payload, c.pos)
    )
    return SimStat(
        x, y, th, z, flags, sim_i, real_i, last_i, lat, lon, alt, dop, ex, ey, eth, text1, text2
    )
