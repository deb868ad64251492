"""Sony VISCA codec for the EVI-D30/D31 and EVI-D70 pan-tilt-zoom cameras (pure: bytes only).

Builders turn one command into the exact bytes the camera expects (``8x … FF``, positions as
``0p 0q 0r 0s`` nibbles); :func:`split_visca_stream` cuts the reply stream into packets and
:func:`parse_visca_reply` and the ``decode_*`` functions read them, returning None rather than
raising for anything malformed. :class:`ViscaModel` holds each model's position scales and
limits. Angles here are the camera's own: pan positive to the camera's right, tilt up, in
degrees; the agent's convention is applied by the driver (:mod:`agent.drivers.ptz_units`).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, StrEnum

VISCA_TERMINATOR = 0xFF
VISCA_BROADCAST = 0x88


@dataclass(frozen=True, slots=True)
class ViscaModel:
    """Position scales (units per degree) and limits (degrees, raw units) of one VISCA camera."""

    name: str
    pan_units_per_deg: float
    tilt_units_per_deg: float
    pan_min_units: int
    pan_max_units: int
    tilt_min_units: int
    tilt_max_units: int
    zoom_max: int
    pan_speed_max: int
    tilt_speed_max: int
    hfov_wide_deg: float
    zoom_ratio: float

    @property
    def pan_limits_deg(self) -> tuple[float, float]:
        return (
            self.pan_min_units / self.pan_units_per_deg,
            self.pan_max_units / self.pan_units_per_deg,
        )

    @property
    def tilt_limits_deg(self) -> tuple[float, float]:
        return (
            self.tilt_min_units / self.tilt_units_per_deg,
            self.tilt_max_units / self.tilt_units_per_deg,
        )


#: EVI-D30/D31: ±100° pan at 8.8 units/deg, ±25° tilt at 12 units/deg (Sony manual, Player).
EVI_D30 = ViscaModel(
    name="EVI-D30",
    pan_units_per_deg=8.8,
    tilt_units_per_deg=12.0,
    pan_min_units=-880,
    pan_max_units=880,
    tilt_min_units=-300,
    tilt_max_units=300,
    zoom_max=0x03FF,
    pan_speed_max=0x18,
    tilt_speed_max=0x14,
    hfov_wide_deg=48.8,
    zoom_ratio=12.0,
)

#: EVI-D70 native mode: ±170° pan, −30…+90° tilt, 40/3 units/deg on both axes (Sony manual).
EVI_D70 = ViscaModel(
    name="EVI-D70",
    pan_units_per_deg=40.0 / 3.0,
    tilt_units_per_deg=40.0 / 3.0,
    pan_min_units=-0x08DB,
    pan_max_units=0x08DB,
    tilt_min_units=-400,
    tilt_max_units=0x04B0,
    zoom_max=0x4000,
    pan_speed_max=0x18,
    tilt_speed_max=0x14,
    hfov_wide_deg=48.0,
    zoom_ratio=18.0,
)


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def visca_pan_deg_to_units(deg: float, model: ViscaModel = EVI_D30) -> int:
    """Camera pan angle (degrees, positive to the camera's right) → clamped position units."""
    u = round(deg * model.pan_units_per_deg)
    return int(_clamp(u, model.pan_min_units, model.pan_max_units))


def visca_tilt_deg_to_units(deg: float, model: ViscaModel = EVI_D30) -> int:
    """Tilt angle (degrees, positive up) → clamped position units."""
    u = round(deg * model.tilt_units_per_deg)
    return int(_clamp(u, model.tilt_min_units, model.tilt_max_units))


def visca_pan_units_to_deg(units: int, model: ViscaModel = EVI_D30) -> float:
    """Pan position units → degrees (positive to the camera's right)."""
    return units / model.pan_units_per_deg


def visca_tilt_units_to_deg(units: int, model: ViscaModel = EVI_D30) -> float:
    """Tilt position units → degrees (positive up)."""
    return units / model.tilt_units_per_deg


def visca_nibbles(value: int) -> bytes:
    """A 16-bit two's complement value as four ``0p 0q 0r 0s`` bytes, most significant first."""
    v = value & 0xFFFF
    return bytes(((v >> 12) & 0xF, (v >> 8) & 0xF, (v >> 4) & 0xF, v & 0xF))


def visca_from_nibbles(data: bytes, signed: bool = True) -> int:
    """Inverse of :func:`visca_nibbles`; keeps only the low nibble of each byte (as libvisca)."""
    v = 0
    for b in data[:4]:
        v = (v << 4) | (b & 0xF)
    if signed and v >= 0x8000:
        v -= 0x10000
    return v


def _visca(address: int, *body: int) -> bytes:
    if not 1 <= address <= 7:
        raise ValueError(f"VISCA camera address must be 1..7, got {address}")
    return bytes((0x80 | address, *body, VISCA_TERMINATOR))


def _check_speed(speed: int, maximum: int, what: str) -> int:
    if not 1 <= speed <= maximum:
        raise ValueError(f"VISCA {what} speed must be 1..{maximum:#04x}, got {speed}")
    return speed


def visca_address_set() -> bytes:
    """Broadcast AddressSet: the first camera takes address 1 (reply ``88 30 0n FF``)."""
    return bytes((VISCA_BROADCAST, 0x30, 0x01, VISCA_TERMINATOR))


def visca_if_clear() -> bytes:
    """Broadcast IF_Clear: empties the cameras' command buffers."""
    return bytes((VISCA_BROADCAST, 0x01, 0x00, 0x01, VISCA_TERMINATOR))


def visca_power(on: bool, address: int = 1) -> bytes:
    """CAM_Power on or off."""
    return _visca(address, 0x01, 0x04, 0x00, 0x02 if on else 0x03)


def visca_power_inquiry(address: int = 1) -> bytes:
    """CAM_PowerInq; answered ``y0 50 02 FF`` (on) or ``y0 50 03 FF`` (standby)."""
    return _visca(address, 0x09, 0x04, 0x00)


def zoom_direct(position: int, address: int = 1, zoom_max: int = EVI_D30.zoom_max) -> bytes:
    """CAM_Zoom Direct to ``position`` (0 wide … ``zoom_max`` tele), clamped."""
    return _visca(address, 0x01, 0x04, 0x47, *visca_nibbles(int(_clamp(position, 0, zoom_max))))


def zoom_inquiry(address: int = 1) -> bytes:
    """CAM_ZoomPosInq; answered ``y0 50 0p 0q 0r 0s FF``."""
    return _visca(address, 0x09, 0x04, 0x47)


class PanDir(int, Enum):
    """Pan-tilt drive pan byte."""

    LEFT = 0x01
    RIGHT = 0x02
    STOP = 0x03


class TiltDir(int, Enum):
    """Pan-tilt drive tilt byte."""

    UP = 0x01
    DOWN = 0x02
    STOP = 0x03


def pan_tilt_drive(
    pan: PanDir,
    tilt: TiltDir,
    pan_speed: int,
    tilt_speed: int,
    address: int = 1,
    model: ViscaModel = EVI_D30,
) -> bytes:
    """Pan-tiltDrive at the given speeds (1…model maximum) in the given directions."""
    return _visca(
        address,
        0x01,
        0x06,
        0x01,
        _check_speed(pan_speed, model.pan_speed_max, "pan"),
        _check_speed(tilt_speed, model.tilt_speed_max, "tilt"),
        int(pan),
        int(tilt),
    )


def pan_tilt_stop(
    pan_speed: int = 0x10, tilt_speed: int = 0x0A, address: int = 1, model: ViscaModel = EVI_D30
) -> bytes:
    """Stop pan and tilt (a drive with both directions ``03``; the speeds must still be valid)."""
    return pan_tilt_drive(PanDir.STOP, TiltDir.STOP, pan_speed, tilt_speed, address, model)


def _pan_tilt_position(
    mode: int,
    pan_units: int,
    tilt_units: int,
    pan_speed: int,
    tilt_speed: int,
    address: int,
    model: ViscaModel,
) -> bytes:
    return _visca(
        address,
        0x01,
        0x06,
        mode,
        _check_speed(pan_speed, model.pan_speed_max, "pan"),
        _check_speed(tilt_speed, model.tilt_speed_max, "tilt"),
        *visca_nibbles(pan_units),
        *visca_nibbles(tilt_units),
    )


def pan_tilt_absolute(
    pan_units: int,
    tilt_units: int,
    pan_speed: int,
    tilt_speed: int,
    address: int = 1,
    model: ViscaModel = EVI_D30,
) -> bytes:
    """Pan-tiltDrive AbsolutePosition; positions in camera units (clamped to the model)."""
    pan = int(_clamp(pan_units, model.pan_min_units, model.pan_max_units))
    tilt = int(_clamp(tilt_units, model.tilt_min_units, model.tilt_max_units))
    return _pan_tilt_position(0x02, pan, tilt, pan_speed, tilt_speed, address, model)


def pan_tilt_relative(
    pan_units: int,
    tilt_units: int,
    pan_speed: int,
    tilt_speed: int,
    address: int = 1,
    model: ViscaModel = EVI_D30,
) -> bytes:
    """Pan-tiltDrive RelativePosition: move by the given units (16-bit two's complement)."""
    if not (-0x8000 <= pan_units <= 0x7FFF and -0x8000 <= tilt_units <= 0x7FFF):
        raise ValueError("VISCA relative move must fit in 16 signed bits")
    return _pan_tilt_position(0x03, pan_units, tilt_units, pan_speed, tilt_speed, address, model)


def pan_tilt_home(address: int = 1) -> bytes:
    """Pan-tiltDrive Home (centre)."""
    return _visca(address, 0x01, 0x06, 0x04)


def pan_tilt_reset(address: int = 1) -> bytes:
    """Pan-tiltDrive Reset (re-initialise the pedestal)."""
    return _visca(address, 0x01, 0x06, 0x05)


def pan_tilt_inquiry(address: int = 1) -> bytes:
    """Pan-tiltPosInq; answered ``y0 50 0w 0w 0w 0w 0z 0z 0z 0z FF``."""
    return _visca(address, 0x09, 0x06, 0x12)


def visca_version_inquiry(address: int = 1) -> bytes:
    """CAM_VersionInq; answered with vendor, model, ROM version and socket count."""
    return _visca(address, 0x09, 0x00, 0x02)


def visca_cancel(socket: int, address: int = 1) -> bytes:
    """Cancel the command in socket 1 or 2 (answered with error ``6y 04``)."""
    if socket not in (1, 2):
        raise ValueError(f"VISCA socket must be 1 or 2, got {socket}")
    return bytes((0x80 | address, 0x20 | socket, VISCA_TERMINATOR))


class ViscaReplyKind(StrEnum):
    """What a camera → host VISCA packet says."""

    ACK = "ack"
    COMPLETION = "completion"
    ERROR = "error"
    ADDRESS = "address"
    IF_CLEAR = "if_clear"


class ViscaError(int, Enum):
    """Error codes in ``6y ee`` replies."""

    MESSAGE_LENGTH = 0x01
    SYNTAX = 0x02
    BUFFER_FULL = 0x03
    CANCELLED = 0x04
    NO_SOCKET = 0x05
    NOT_EXECUTABLE = 0x41


@dataclass(frozen=True, slots=True)
class ViscaReply:
    """One decoded VISCA reply; ``payload`` is the bytes between the type byte and ``FF``."""

    kind: ViscaReplyKind
    sender: int
    socket: int
    payload: bytes = b""
    error: int | None = None

    @property
    def error_name(self) -> str | None:
        """Readable error name, or the hex code for codes outside the table."""
        if self.error is None:
            return None
        try:
            return ViscaError(self.error).name
        except ValueError:
            return f"0x{self.error:02x}"


def parse_visca_reply(packet: bytes) -> ViscaReply | None:
    """Decode one packet ending in ``FF``; None for anything that is not a valid reply."""
    if len(packet) < 3 or packet[-1] != VISCA_TERMINATOR or not packet[0] & 0x80:
        return None
    head, kind_byte, body = packet[0], packet[1], bytes(packet[2:-1])
    if head == VISCA_BROADCAST:
        if kind_byte == 0x30 and len(body) == 1:
            return ViscaReply(ViscaReplyKind.ADDRESS, 0, 0, body)
        if kind_byte == 0x01 and body == b"\x00\x01":
            return ViscaReply(ViscaReplyKind.IF_CLEAR, 0, 0)
        return None
    if head & 0x0F:
        return None
    sender = (head >> 4) & 0x07
    nib, socket = kind_byte >> 4, kind_byte & 0x0F
    if nib == 0x4 and not body:
        return ViscaReply(ViscaReplyKind.ACK, sender, socket)
    if nib == 0x5:
        return ViscaReply(ViscaReplyKind.COMPLETION, sender, socket, body)
    if nib == 0x6 and len(body) == 1:
        return ViscaReply(ViscaReplyKind.ERROR, sender, socket, body, error=body[0])
    return None


def split_visca_stream(buffer: bytes) -> tuple[list[bytes], bytes]:
    """Cut a byte stream into ``FF``-terminated packets; returns (packets, unfinished rest)."""
    packets: list[bytes] = []
    start = 0
    for i, b in enumerate(buffer):
        if b == VISCA_TERMINATOR:
            packets.append(bytes(buffer[start : i + 1]))
            start = i + 1
    rest = bytes(buffer[start:])
    if len(rest) > 16:  # longer than any VISCA packet: line noise, resynchronise
        rest = b""
    return packets, rest


def decode_pan_tilt_position(reply: ViscaReply) -> tuple[int, int] | None:
    """(pan_units, tilt_units) from a Pan-tiltPosInq answer, None if it is not one."""
    if reply.kind is not ViscaReplyKind.COMPLETION or reply.socket != 0 or len(reply.payload) != 8:
        return None
    return visca_from_nibbles(reply.payload[:4]), visca_from_nibbles(reply.payload[4:])


def decode_zoom_position(reply: ViscaReply) -> int | None:
    """Zoom position from a CAM_ZoomPosInq answer, None if it is not one."""
    if reply.kind is not ViscaReplyKind.COMPLETION or reply.socket != 0 or len(reply.payload) != 4:
        return None
    return visca_from_nibbles(reply.payload, signed=False)


def decode_power(reply: ViscaReply) -> bool | None:
    """True (on) / False (standby) from a CAM_PowerInq answer, None if it is not one."""
    if reply.kind is not ViscaReplyKind.COMPLETION or reply.socket != 0 or len(reply.payload) != 1:
        return None
    return {0x02: True, 0x03: False}.get(reply.payload[0])


@dataclass(frozen=True, slots=True)
class ViscaVersion:
    """CAM_VersionInq answer: vendor id, model id (D30 ``0x0402``, D70 ``0x040E``), ROM, sockets."""

    vendor: int
    model: int
    rom: int
    sockets: int


def decode_version(reply: ViscaReply) -> ViscaVersion | None:
    """Version fields from a CAM_VersionInq answer, None if it is not one."""
    p = reply.payload
    if reply.kind is not ViscaReplyKind.COMPLETION or reply.socket != 0 or len(p) != 7:
        return None
    return ViscaVersion((p[0] << 8) | p[1], (p[2] << 8) | p[3], (p[4] << 8) | p[5], p[6])

