"""The P2OS standard SIP (Server Information Packet): its layout, decoding and odometry.

A SIP arrives every firmware cycle (100 ms) with position counters, wheel speeds, battery,
bumpers and flags, sonar readings and, on newer firmware and MobileSim, a tail of extra
fields. :func:`decode_sip` keeps the raw integers; :class:`Sip` converts them to SI units
with the robot's :class:`~agent.wire.p2os.RobotParams`, and :class:`SipOdometry` unwraps the
15-bit X/Y counters (ARIA's delta rule) into a continuous pose across reconnects.
Heading is the firmware's absolute THPOS; the compass is ``raw * 2`` degrees.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from agent.types import Pose2, wrap_angle
from agent.wire.p2os import (
    P2DX,
    FieldCursor,
    P2osDecodeError,
    PacketType,
    RobotParams,
    field_size,
    is_sip_type,
)

log = logging.getLogger(__name__)

SIP_TAIL_FIELDS: tuple[tuple[str, str], ...] = (
    ("grip_state", "u8"),
    ("anport", "u8"),
    ("analog_raw", "u8"),
    ("digin", "u8"),
    ("digout", "u8"),
    ("battery_x10", "u16"),
    ("charge_state", "u8"),
    ("rot_vel_x10", "s16"),
    ("fault_flags", "u16"),
    ("lat_vel_raw", "s16"),
    ("temperature_c", "s8"),
    ("state_of_charge", "u8"),
    ("uc_time_ms", "u32"),
    ("flags3", "u32"),
)
"""The optional SIP fields after the sonar readings, in wire order (name, field kind)."""


@dataclass(frozen=True, slots=True)
class Sip:
    """A standard Server Information Packet, raw fields plus SI views.

    Raw fields keep the firmware's integers so encoding is exact; the properties convert with
    ``params``. Tail fields after the sonar readings are None when the robot did not send them
    (a stock 2DX ends after ``digout``, MobileSim sends up to ``state_of_charge``); when encoding,
    the tail stops at the first None.
    """

    packet_type: int = PacketType.SIP_STOPPED
    x_raw: int = 0
    """X position, 15 valid bits of DistConv units (wraps at 32768)."""
    y_raw: int = 0
    theta_raw: int = 0
    """Heading in AngleConv units (4096 per turn), signed."""
    left_raw: int = 0
    """Left wheel speed in VelConv units (mm/s on a 2DX)."""
    right_raw: int = 0
    battery_dv: int = 0
    """Battery voltage in decivolts."""
    stall_bumpers: int = 0
    """Bit 0 left stall, bits 1-7 rear bumpers, bit 8 right stall, bits 9-15 front bumpers."""
    control_raw: int = 0
    flags: int = 0
    """Bit 0 motors enabled, bits 1-4 sonar arrays on, bit 5 e-stop pressed."""
    compass_raw: int = 0
    sonars: tuple[tuple[int, int], ...] = ()
    """New sonar readings as (sonar number, range in RangeConv units)."""
    grip_state: int | None = None
    anport: int | None = None
    analog_raw: int | None = None
    digin: int | None = None
    digout: int | None = None
    battery_x10: int | None = None
    """Battery voltage in decivolts, 16-bit (newer firmware and MobileSim)."""
    charge_state: int | None = None
    rot_vel_x10: int | None = None
    """Rotational velocity in 0.1 deg/s (newer firmware and MobileSim)."""
    fault_flags: int | None = None
    lat_vel_raw: int | None = None
    temperature_c: int | None = None
    state_of_charge: int | None = None
    uc_time_ms: int | None = None
    flags3: int | None = None
    params: RobotParams = field(default=P2DX, compare=False, repr=False)

    @property
    def moving(self) -> bool:
        return self.packet_type == PacketType.SIP_MOVING

    @property
    def theta_rad(self) -> float:
        """Heading in rad, wrapped to [-pi, pi)."""
        return wrap_angle(self.theta_raw * self.params.angle_conv_rad)

    @property
    def left_mps(self) -> float:
        return self.left_raw * self.params.vel_conv_mmps / 1000.0

    @property
    def right_mps(self) -> float:
        return self.right_raw * self.params.vel_conv_mmps / 1000.0

    @property
    def v_mps(self) -> float:
        """Forward speed: the mean of the wheel speeds."""
        return 0.5 * (self.left_mps + self.right_mps)

    @property
    def w_radps(self) -> float:
        """Turn rate, CCW positive: the firmware's ROTVEL if sent, else from the wheel speeds."""
        if self.rot_vel_x10 is not None:
            return math.radians(self.rot_vel_x10 / 10.0)
        half_diff_mmps = 0.5 * (self.right_raw - self.left_raw) * self.params.vel_conv_mmps
        return half_diff_mmps * self.params.diff_conv_rad_per_mm

    @property
    def battery_v(self) -> float:
        """Battery voltage in V (the 16-bit field when present)."""
        dv = self.battery_x10 if self.battery_x10 is not None else self.battery_dv
        return dv / 10.0

    @property
    def stall_left(self) -> bool:
        return bool(self.stall_bumpers & 0x0001)

    @property
    def stall_right(self) -> bool:
        return bool(self.stall_bumpers & 0x0100)

    @property
    def rear_bumpers(self) -> int:
        return (self.stall_bumpers >> 1) & 0x7F

    @property
    def front_bumpers(self) -> int:
        return (self.stall_bumpers >> 9) & 0x7F

    @property
    def motors_enabled(self) -> bool:
        return bool(self.flags & 0x01)

    @property
    def sonar_arrays(self) -> int:
        return (self.flags >> 1) & 0x0F

    @property
    def estop_pressed(self) -> bool:
        return bool(self.flags & 0x20)

    @property
    def compass_deg(self) -> int:
        """Compass heading in degrees (ARIA's rule: raw * 2)."""
        return self.compass_raw * 2

    @property
    def control_minus_heading_rad(self) -> float:
        """Heading servo set-point relative to the current heading (ARIA's reading of CONTROL)."""
        return wrap_angle((self.control_raw - self.theta_raw) * self.params.angle_conv_rad)

    @property
    def sonar_m(self) -> dict[int, float]:
        """Sonar number -> range in m for the readings in this SIP."""
        conv = self.params.range_conv_mm / 1000.0
        return {index: raw * conv for index, raw in self.sonars}

    @property
    def analog_v(self) -> float | None:
        """The selected analog port in V (0-255 maps to 0-5 V)."""
        return None if self.analog_raw is None else self.analog_raw * 5.0 / 255.0


def decode_sip(payload: bytes, params: RobotParams = P2DX) -> Sip:
    """Decode a standard SIP payload (type 0x30-0x3F); trailing unknown bytes are ignored.

    Raises:
        P2osDecodeError: wrong type byte or a payload cut inside the fixed part or the sonars.
    """
    if not payload or not is_sip_type(payload[0]):
        raise P2osDecodeError("not a standard SIP")
    c = FieldCursor(payload, 1)
    x = c.int_("u16") & 0x7FFF
    y = c.int_("u16") & 0x7FFF
    theta = c.int_("s16")
    left = c.int_("s16")
    right = c.int_("s16")
    battery = c.int_("u8")
    stall = c.int_("u16")
    control = c.int_("s16")
    flags = c.int_("u16")
    compass = c.int_("u8")
    count = c.int_("u8")
    sonars = tuple((c.int_("u8"), c.int_("u16")) for _ in range(count))
    tail: dict[str, int] = {}
    for name, kind in SIP_TAIL_FIELDS:
        if c.remaining < field_size(kind):
            break
        tail[name] = c.int_(kind)
    return Sip(
        payload[0],
        x,
        y,
        theta,
        left,
        right,
        battery,
        stall,
        control,
        flags,
        compass,
        sonars,
        params=params,
        **tail,
    )


class SipOdometry:
    """Integrates successive SIP positions into a continuous odometric pose (SI units).

    X/Y are 15-bit counters: each SIP's delta is unwrapped modulo 32768 (ARIA's rule; real
    motion is < 262 units per 100 ms cycle), converted with DistConvFactor and accumulated;
    deltas longer than ``max_step_m`` are discarded as glitches. Heading is the firmware's
    absolute THPOS. The first SIP sets the absolute firmware pose (ARIA semantics); after
    :meth:`rebase` (a new session whose counters restarted) the next SIP is mapped onto the pose
    reached so far, so the odometric frame stays continuous across reconnects.
    """

    def __init__(self, params: RobotParams = P2DX, max_step_m: float = 1.0) -> None:
        self._params = params
        self._max_step_mm = max_step_m * 1000.0
        self._last_raw: tuple[int, int] | None = None
        self._fw_x_mm = 0.0
        self._fw_y_mm = 0.0
        self._offset = Pose2(0.0, 0.0, 0.0)
        self._pose: Pose2 | None = None
        self.rejected_steps = 0

    @property
    def pose(self) -> Pose2 | None:
        """The latest integrated pose, None before the first SIP."""
        return self._pose

    def rebase(self) -> None:
        """Make the next SIP continue from the current pose (the firmware counters restarted)."""
        self._last_raw = None

    def update(self, sip: Sip) -> tuple[float, float, float]:
        """Fold one SIP in; return (x_m, y_m, theta_rad) in the odometric frame."""
        dist = self._params.dist_conv_mm
        theta_fw = sip.theta_raw * self._params.angle_conv_rad
        if self._last_raw is None:
            self._fw_x_mm = sip.x_raw * dist
            self._fw_y_mm = sip.y_raw * dist
            if self._pose is not None:
                firmware = Pose2(self._fw_x_mm / 1000.0, self._fw_y_mm / 1000.0, theta_fw)
                self._offset = self._pose.compose(firmware.inverse())
        else:
            dx = _wrap15(sip.x_raw - self._last_raw[0]) * dist
            dy = _wrap15(sip.y_raw - self._last_raw[1]) * dist
            if math.hypot(dx, dy) <= self._max_step_mm:
                self._fw_x_mm += dx
                self._fw_y_mm += dy
            else:
                self.rejected_steps += 1
                log.warning("discarding an odometry step of %.0f mm", math.hypot(dx, dy))
        self._last_raw = (sip.x_raw, sip.y_raw)
        pose = self._offset.compose(Pose2(self._fw_x_mm / 1000.0, self._fw_y_mm / 1000.0, theta_fw))
        self._pose = pose
        return pose.x_m, pose.y_m, pose.theta_rad


def _wrap15(d: int) -> int:
    """A 15-bit counter difference mapped to [-16384, 16384)."""
    return ((d + 16384) % 32768) - 16384


SIP_FIXED_BYTES = 20
"""Payload bytes of a SIP up to and including its sonar count (type byte first)."""
SIP_TAIL_SIZES: frozenset[int] = frozenset(
    sum(field_size(kind) for _, kind in SIP_TAIL_FIELDS[:k]) for k in range(len(SIP_TAIL_FIELDS) + 1)
)
"""Lengths a SIP's tail can have: every firmware sends a prefix of :data:`SIP_TAIL_FIELDS`."""


def robot_packet_fits(payload: bytes) -> bool:
    """Whether a robot-to-host payload has a length its type allows (types of variable or
    unknown layout always fit).

    A SIP is its fixed part, 3 bytes per sonar reading it announces and a prefix of the known
    tail (a longer tail, from firmware newer than the table, fits too); sync echoes 0 and 1 are
    the type byte alone; a MobileSim laser chunk is its header and the readings it announces
    (extended: 5 bytes each, then up to two trailing bytes). The reader uses this to refuse a
    frame that a dropped byte ran into the next packet (see :class:`PacketReader`).
    """
    n = len(payload)
    if n == 0:
        return False
    kind = payload[0]
    if is_sip_type(kind):
        if n < SIP_FIXED_BYTES:
            return False
        tail = n - SIP_FIXED_BYTES - 3 * payload[SIP_FIXED_BYTES - 1]
        return tail in SIP_TAIL_SIZES or tail > max(SIP_TAIL_SIZES)
    if kind in (PacketType.SYNC0, PacketType.SYNC1):
        return n == 1
    if kind == PacketType.SIM_LASER:
        return n >= 12 and n == 12 + 2 * payload[11]
    if kind == PacketType.SIM_LASER_EXT:
        return n >= 6 and 0 <= n - 6 - 5 * payload[5] <= 2
    return True
