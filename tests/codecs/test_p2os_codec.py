"""P2OS codec: the reference vectors in both directions, worked examples, and properties."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.wire.mobilesim import SimStat, decode_sim_laser, decode_simstat
from agent.wire.p2os import (
    ARG_INT,
    MAX_PAYLOAD,
    P2DX,
    Cmd,
    P2osDecodeError,
    PacketReader,
    build_packet,
    checksum,
    command,
    decode_config,
    decode_seraux,
    decode_sync2,
    vel2,
    wheel_units,
)
from agent.wire.p2os_sip import Sip, SipOdometry, decode_sip
from sim_agent.emulators.p2os_robot_side import (
    decode_command,
    encode_config,
    encode_seraux,
    encode_sim_laser,
    encode_simstat,
    encode_sip,
    encode_sync2,
    vel2_units,
)

# --------------------------------------------------------------------------------------------
# Reference vectors
# --------------------------------------------------------------------------------------------


def _p2os_vectors(shared_dir: Path) -> list[dict[str, Any]]:
    data = json.loads((shared_dir / "protocols" / "vectors_public.json").read_text())
    vectors = [v for v in data["vectors"] if v.get("protocol") == "p2os"]
    assert vectors, "no p2os vectors in vectors_public.json"
    return vectors


def _packet_type(decoded: dict[str, Any]) -> int:
    t = decoded["packet_type"]
    return t if isinstance(t, int) else int(str(t).split()[0], 0)


def _kind(vec: dict[str, Any]) -> str:
    d = vec["decoded"]
    if "command_number" in d:
        return "vel2" if d["command_number"] == Cmd.VEL2 else "command"
    t = _packet_type(d)
    if t == 0x02:
        return "sync2"
    if t in (0xB0, 0xB8):
        return "seraux"
    if 0x30 <= t <= 0x3F:
        return "sip"
    if t == 0x20:
        return "config"
    raise AssertionError(f"vector {vec['name']}: no test handles packet type 0x{t:02x}")


def _string_arg(d: dict[str, Any]) -> bytes:
    if "aux_payload_hex" in d:
        return bytes.fromhex(d["aux_payload_hex"])
    if "pairs" in d:
        return bytes(b for p in d["pairs"] for b in (p["duration_20ms_units"], p["tone"]))
    raise AssertionError(f"string vector without its bytes: {d}")


def _sip_from_vector(d: dict[str, Any]) -> Sip:
    stall = (
        d["left_stall"]
        | (d["rear_bumper_bits"] << 1)
        | (d["right_stall"] << 8)
        | (d["front_bumper_bits"] << 9)
    )
    return Sip(
        packet_type=_packet_type(d),
        x_raw=d["xpos_raw_15bit"],
        y_raw=d["ypos_raw_15bit"],
        theta_raw=d["thpos_raw"],
        left_raw=d["left_vel_mm_s"],
        right_raw=d["right_vel_mm_s"],
        battery_dv=round(d["battery_volts"] * 10),
        stall_bumpers=stall,
        control_raw=d["control_raw"],
        flags=int(d["flags_hex"], 16),
        compass_raw=d["compass_raw"],
        sonars=tuple((s["index"], s["raw"]) for s in d["sonars"]),
        grip_state=d["grip_state"],
        anport=d["anport"],
        analog_raw=d["analog_raw"],
        digin=int(d["digin_hex"], 16),
        digout=int(d["digout_hex"], 16),
    )


def _encode(vec: dict[str, Any]) -> bytes:
    d = vec["decoded"]
    kind = _kind(vec)
    if kind == "command":
        arg = d["arg_type"]
        if arg == "none":
            return command(d["command_number"])
        if arg.startswith(("0x3B", "0x1B")):
            return command(d["command_number"], d["value"])
        if arg.startswith("0x2B"):
            return command(d["command_number"], _string_arg(d))
        raise AssertionError(f"{vec['name']}: unknown argument type {arg}")
    if kind == "vel2":
        return vel2(d["left_units"], d["right_units"])
    if kind == "sync2":
        return build_packet(encode_sync2(d["robot_name"], d["robot_class"], d["robot_subclass"]))
    if kind == "seraux":
        aux = 1 if _packet_type(d) == 0xB0 else 2
        return build_packet(encode_seraux(bytes.fromhex(d["aux_bytes_hex"]), aux))
    if kind == "sip":
        return build_packet(encode_sip(_sip_from_vector(d)))
    raise AssertionError(f"{vec['name']}: no encoder for {kind}")


def test_every_p2os_vector_encodes_to_its_bytes(shared_dir: Path) -> None:
    for vec in _p2os_vectors(shared_dir):
        d = vec["decoded"]
        expected = bytes.fromhex(vec["hex"])
        if _kind(vec) == "vel2" and d["arg_type_byte"] == "0x1B":
            # ARIA's sign-and-magnitude VEL2; we send the same 16-bit word in Player's form.
            word = int(d["resulting_16bit_word_hex"], 16)
            expected = build_packet(bytes((Cmd.VEL2, ARG_INT, word & 0xFF, word >> 8)))
        assert _encode(vec) == expected, vec["name"]


def test_every_p2os_vector_decodes_to_its_fields(shared_dir: Path) -> None:
    for vec in _p2os_vectors(shared_dir):
        name, d = vec["name"], vec["decoded"]
        raw = bytes.fromhex(vec["hex"])
        reader = PacketReader()
        payloads = reader.feed(raw)
        assert payloads == [raw[3:-2]], name  # accepted whole: framing and checksum valid
        payload = payloads[0]
        assert raw[2] == d["byte_count"], name
        if "payload_hex" in d:
            assert payload == bytes.fromhex(d["payload_hex"]), name
        if "checksum_hex" in d:
            assert checksum(payload) == int(d["checksum_hex"], 16), name
        kind = _kind(vec)
        if kind in ("command", "vel2"):
            cmd = decode_command(payload)
            assert cmd.number == d["command_number"], name
            if kind == "vel2":
                assert vel2_units(cmd) == (d["left_units"], d["right_units"]), name
                div = P2DX.vel2_div_mmps
                assert (d["left_units"] * div, d["right_units"] * div) == (
                    d["left_mm_s"],
                    d["right_mm_s"],
                ), name
            elif d["arg_type"] == "none":
                assert cmd.arg_type is None, name
            elif d["arg_type"].startswith("0x2B"):
                assert cmd.data == _string_arg(d), name
            else:
                assert cmd.value == d["value"], name
        elif kind == "sync2":
            ident = decode_sync2(payload)
            assert (ident.name, ident.robot_class, ident.subclass) == (
                d["robot_name"],
                d["robot_class"],
                d["robot_subclass"],
            ), name
        elif kind == "seraux":
            assert decode_seraux(payload).data == bytes.fromhex(d["aux_bytes_hex"]), name
        elif kind == "sip":
            _check_sip_vector(decode_sip(payload), d)
            assert decode_sip(payload) == _sip_from_vector(d), name
        else:
            raise AssertionError(f"{name}: no decoder check for {kind}")


def _check_sip_vector(sip: Sip, d: dict[str, Any]) -> None:
    assert sip.packet_type == _packet_type(d)
    assert (sip.x_raw, sip.y_raw) == (d["xpos_raw_15bit"], d["ypos_raw_15bit"])
    assert math.degrees(sip.theta_rad) == pytest.approx(d["theta_deg"])
    assert sip.left_mps == pytest.approx(d["left_vel_mm_s"] / 1000.0)
    assert sip.right_mps == pytest.approx(d["right_vel_mm_s"] / 1000.0)
    assert sip.battery_v == pytest.approx(d["battery_volts"])
    assert sip.stall_left == bool(d["left_stall"])
    assert sip.stall_right == bool(d["right_stall"])
    assert sip.rear_bumpers == d["rear_bumper_bits"]
    assert sip.front_bumpers == d["front_bumper_bits"]
    assert sip.control_raw == d["control_raw"]
    assert math.degrees(sip.control_minus_heading_rad) == pytest.approx(
        d["control_minus_heading_deg"], abs=1e-9
    )
    assert sip.flags == int(d["flags_hex"], 16)
    assert sip.motors_enabled == bool(d["motors_enabled"])
    assert sip.sonar_arrays == d["sonar_enabled_bits_1_4"]
    assert sip.estop_pressed == bool(d["estop_bit5"])
    assert sip.compass_raw == d["compass_raw"]
    assert sip.compass_deg == d["compass_deg_aria"]
    assert len(sip.sonars) == d["sonar_count"]
    expected_sonar = {s["index"]: s["mm"] / 1000.0 for s in d["sonars"]}
    assert sip.sonar_m == pytest.approx(expected_sonar)
    assert (sip.grip_state, sip.anport, sip.analog_raw) == (
        d["grip_state"],
        d["anport"],
        d["analog_raw"],
    )
    assert sip.analog_v == pytest.approx(d["analog_volts"], abs=0.005)
    assert sip.digin == int(d["digin_hex"], 16)
    assert sip.digout == int(d["digout_hex"], 16)
    assert sip.battery_x10 is None  # a stock 2DX SIP ends after DIGOUT
    x, y, theta = SipOdometry().update(sip)
    assert (x, y) == pytest.approx((d["xpos_mm_absolute"] / 1000.0, d["ypos_mm_absolute"] / 1000.0))
    assert theta == pytest.approx(math.radians(d["theta_deg"]))


# --------------------------------------------------------------------------------------------
# Worked examples from the protocol notes (p2os.md, mobilesim.md)
# --------------------------------------------------------------------------------------------


def test_checksum_worked_examples() -> None:
    assert checksum(bytes.fromhex("0b3b2c01")) == 0x373C
    assert checksum(bytes.fromhex("2a2b04883001ff")) == 0x5E4B
    assert checksum(bytes.fromhex("ffff0002")) == 0x0001  # carry dropped, not folded back
    assert build_packet(b"\x1d") == bytes.fromhex("fafb031d001d")


def test_mobilesim_observed_bytes() -> None:
    hexes = {
        "fafb06043b0100053b": command(Cmd.ENABLE, 1),
        "fafb06053b88138d4e": command(Cmd.SETA, 5000),
        "fafb06051b88138d2e": command(Cmd.SETA, -5000),
        "fafb06153b1e00333b": command(Cmd.RVEL, 30),
    }
    for h, packet in hexes.items():
        assert packet.hex() == h
    # SIM_SET_POSE carries three int32s after the type byte: framing and checksum must match.
    pose = bytes.fromhex("e03be803000048f4ffff2d000000")
    assert build_packet(pose).hex() == "fafb10e03be803000048f4ffff2d0000003e31"
    # ARIA's VEL2 for left -5, right +5 (sign and magnitude of the word 0xFB05).
    assert vel2_units(decode_command(bytes.fromhex("201bfb04"))) == (-5, 5)
    amrisim = bytes.fromhex("fafb1802414d524953696d0050696f6e6565720070326478 00eabd")
    assert build_packet(encode_sync2("AMRISim", "Pioneer", "p2dx")) == amrisim
    assert decode_sync2(PacketReader().feed(amrisim)[0]).name == "AMRISim"


def test_packet_size_limit_is_enforced() -> None:
    assert len(build_packet(bytes(MAX_PAYLOAD))) == MAX_PAYLOAD + 5
    with pytest.raises(ValueError, match="limit"):
        build_packet(bytes(MAX_PAYLOAD + 1))
    with pytest.raises(ValueError):
        build_packet(b"")
    assert len(command(Cmd.TTY2, bytes(195))) == 203  # the largest legal TTY2
    with pytest.raises(ValueError, match="limit"):
        command(Cmd.TTY2, bytes(196))


def test_command_arguments() -> None:
    assert command(Cmd.VEL, 40000) == command(Cmd.VEL, 32767)
    assert command(Cmd.VEL, -40000) == command(Cmd.VEL, -32768)  # the wire carries magnitude 32768
    assert command(Cmd.SAY, "ab") == command(Cmd.SAY, b"ab")
    with pytest.raises(ValueError):
        command(256)
    with pytest.raises(TypeError):
        command(Cmd.VEL, 1.5)  # type: ignore[arg-type]
    assert vel2(500, -500) == vel2(127, -127)
    assert decode_command(bytes((Cmd.ENABLE, ARG_INT, 1))).value is None  # short: no crash
    with pytest.raises(P2osDecodeError):
        decode_command(b"")


def test_wheel_units_match_mobilesim() -> None:
    assert wheel_units(0.2, 0.0) == (10, 10)
    left, right = -5, 5  # MobileSim: +-100 mm/s wheels, 32 deg/s
    w = 0.5 * (right - left) * P2DX.vel2_div_mmps * P2DX.diff_conv_rad_per_mm
    assert math.degrees(w) == pytest.approx(32.09, abs=0.01)
    assert wheel_units(0.0, w) == (left, right)


def test_sip_tail_is_optional_and_trailing_bytes_ignored() -> None:
    stock = Sip(x_raw=5, grip_state=0, anport=1, analog_raw=2, digin=3, digout=0)
    payload = encode_sip(Sip(x_raw=5))
    assert decode_sip(payload).grip_state is None
    full = Sip(
        x_raw=1, grip_state=0, anport=1, analog_raw=2, digin=0xFF, digout=0xFF, battery_x10=131,
        charge_state=0, rot_vel_x10=-300, fault_flags=2, lat_vel_raw=0, temperature_c=-127,
        state_of_charge=0,
    )  # fmt: skip
    decoded = decode_sip(encode_sip(full) + b"\x01\x02\x03")
    assert decoded == full
    assert decoded.battery_v == pytest.approx(13.1)
    assert decoded.w_radps == pytest.approx(math.radians(-30.0))
    assert decode_sip(encode_sip(stock)) == stock
    with pytest.raises(P2osDecodeError):
        decode_sip(encode_sip(Sip(sonars=((1, 2),)))[:-5])  # cut inside the sonar block


def test_rot_vel_falls_back_to_wheel_speeds() -> None:
    sip = Sip(left_raw=-93, right_raw=93)  # MobileSim at RVEL 30
    assert math.degrees(sip.w_radps) == pytest.approx(29.8, abs=0.1)
    assert sip.v_mps == 0.0


def test_mobilesim_sip_size() -> None:
    sip = Sip(
        sonars=tuple((i, 18657) for i in range(16)), grip_state=0, anport=0, analog_raw=0,
        digin=0xFF, digout=0xFF, battery_x10=130, charge_state=0, rot_vel_x10=0, fault_flags=0,
        lat_vel_raw=0, temperature_c=-127, state_of_charge=0,
    )  # fmt: skip
    packet = build_packet(encode_sip(sip))
    assert len(packet) == 89 and packet[2] == 0x56


# --------------------------------------------------------------------------------------------
# Odometry integration and wrap-around
# --------------------------------------------------------------------------------------------


def _sips_along(raw_xs: list[int], raw_ys: list[int], thetas: list[int]) -> list[Sip]:
    return [
        Sip(x_raw=x & 0x7FFF, y_raw=y & 0x7FFF, theta_raw=t)
        for x, y, t in zip(raw_xs, raw_ys, thetas, strict=True)
    ]


@pytest.mark.parametrize("direction", [1, -1])
def test_odometry_wraps_on_x_and_y(direction: int) -> None:
    start = 32700 if direction > 0 else 60
    steps = [start + direction * 20 * k for k in range(8)]  # crosses 32767 <-> 0
    odo = SipOdometry()
    poses = [odo.update(s) for s in _sips_along(steps, steps, [0] * len(steps))]
    x0, y0, _ = poses[0]
    x1, y1, _ = poses[-1]
    expected = direction * 7 * 20 * P2DX.dist_conv_mm / 1000.0
    assert x1 - x0 == pytest.approx(expected)
    assert y1 - y0 == pytest.approx(expected)


def test_odometry_heading_wraps_and_glitches_are_dropped() -> None:
    odo = SipOdometry()
    odo.update(Sip(theta_raw=2040))
    _, _, theta = odo.update(Sip(theta_raw=-2040))  # +179.3 deg -> -179.3 deg
    assert theta == pytest.approx(-2040 * P2DX.angle_conv_rad)
    x, _, _ = odo.update(Sip(x_raw=3000))  # 2.5 m in one cycle: impossible, ignored
    assert x == 0.0 and odo.rejected_steps == 1


def test_odometry_rebase_keeps_the_frame_continuous() -> None:
    odo = SipOdometry()
    odo.update(Sip())
    odo.update(Sip(x_raw=1000, theta_raw=1024))  # 0.84 m ahead, facing +y
    odo.rebase()  # new session: firmware counters restart at 0
    assert odo.update(Sip()) == pytest.approx((0.84, 0.0, math.pi / 2))
    x, y, theta = odo.update(Sip(x_raw=100))  # forward in the new session's frame
    assert (x, y, theta) == pytest.approx((0.84, 0.084, math.pi / 2))


# --------------------------------------------------------------------------------------------
# Robot-side packets
# --------------------------------------------------------------------------------------------


def test_config_packet_matches_mobilesim_and_old_firmware_ends_early() -> None:
    payload = encode_config(name="AMRISim")
    assert len(build_packet(payload)) == 124 and build_packet(payload)[2] == 0x79
    cfg = decode_config(payload)
    assert (cfg.name, cfg.subtype, cfg.watchdog_s, cfg.sip_cycle_s) == ("AMRISim", "p2dx", 2.0, 0.1)
    assert cfg.get("firmware_version") == "S.0"
    short = decode_config(payload[:40])
    assert short.get("name") == "AMRISim" and short.get("watchdog_ms") is None
    with pytest.raises(ValueError):
        encode_config(no_such_field=1)


def test_sim_laser_packets_are_split_like_mobilesim() -> None:
    ranges = list(range(1000, 1181))
    plain = encode_sim_laser(ranges, pose_mm_deg=(100, -200, 45))
    assert [len(p) for p in plain] == [76] * 5 + [54]
    chunks = [decode_sim_laser(p) for p in plain]
    assert [c.first for c in chunks] == [0, 32, 64, 96, 128, 160]
    assert sum((c.ranges_mm for c in chunks), ()) == tuple(ranges)
    assert chunks[0].pose_mm_deg == (100, -200, 45) and chunks[0].total == 181
    ext = encode_sim_laser(ranges, extended=True, laser_index=1, flags=1)
    ext_chunks = [decode_sim_laser(p) for p in ext]
    assert sum((c.ranges_mm for c in ext_chunks), ()) == tuple(ranges)
    assert (ext_chunks[-1].laser_index, ext_chunks[-1].flags) == (1, 1)
    assert all(len(p) <= MAX_PAYLOAD for p in ext)


def test_simstat_round_trip_and_truth_normalisation() -> None:
    stat = SimStat(true_x_mm=1500, true_y_mm=-250, true_th_deg=-5265, dop_x100=-1)
    back = decode_simstat(encode_simstat(stat))
    assert back == stat
    assert back.truth.x_m == 1.5 and back.truth.y_m == -0.25
    assert math.degrees(back.truth.theta_rad) == pytest.approx(-5265 + 15 * 360)


# --------------------------------------------------------------------------------------------
# Properties
# --------------------------------------------------------------------------------------------

payloads = st.binary(min_size=1, max_size=MAX_PAYLOAD)


@given(payloads)
def test_build_then_read_round_trips(payload: bytes) -> None:
    reader = PacketReader()
    assert reader.feed(build_packet(payload)) == [payload]
    assert reader.buffered == (build_packet(payload)[-1] == 0xFA)  # a last FA may start a header


@given(st.integers(0, 255), st.integers(-32768, 32767))
def test_int_commands_round_trip(number: int, value: int) -> None:
    (payload,) = PacketReader().feed(command(number, value))
    cmd = decode_command(payload)
    assert (cmd.number, cmd.value) == (number, value)


@given(st.integers(0, 255), st.binary(max_size=195))
def test_block_commands_round_trip(number: int, data: bytes) -> None:
    (payload,) = PacketReader().feed(command(number, data))
    assert decode_command(payload).data == data


@given(st.integers(-300, 300), st.integers(-300, 300))
def test_vel2_round_trips_with_clamp(left: int, right: int) -> None:
    (payload,) = PacketReader().feed(vel2(left, right))
    assert vel2_units(decode_command(payload)) == (
        max(-127, min(127, left)),
        max(-127, min(127, right)),
    )


@given(st.integers(-127, 127), st.integers(-127, 127))
def test_aria_vel2_form_decodes_the_same(left: int, right: int) -> None:
    word = ((left & 0xFF) << 8) | (right & 0xFF)
    signed = word - 0x10000 if word & 0x8000 else word
    (payload,) = PacketReader().feed(command(Cmd.VEL2, signed))
    assert vel2_units(decode_command(payload)) == (left, right)


_u8, _u16 = st.integers(0, 0xFF), st.integers(0, 0xFFFF)
_s16 = st.integers(-32768, 32767)
_TAIL = ("u8", "u8", "u8", "u8", "u8", "u16", "u8", "s16", "u16", "s16", "s8", "u8", "u32", "u32")
_TAIL_STRATEGY = {
    "u8": _u8,
    "s8": st.integers(-128, 127),
    "u16": _u16,
    "s16": _s16,
    "u32": st.integers(0, 0xFFFFFFFF),
}
_TAIL_NAMES = (
    "grip_state", "anport", "analog_raw", "digin", "digout", "battery_x10", "charge_state",
    "rot_vel_x10", "fault_flags", "lat_vel_raw", "temperature_c", "state_of_charge",
    "uc_time_ms", "flags3",
)  # fmt: skip


@st.composite
def sips(draw: st.DrawFn) -> Sip:
    n_tail = draw(st.integers(0, len(_TAIL)))
    tail = {name: draw(_TAIL_STRATEGY[kind]) for name, kind in zip(_TAIL_NAMES, _TAIL, strict=True)}
    return Sip(
        packet_type=draw(st.integers(0x30, 0x3F)),
        x_raw=draw(st.integers(0, 0x7FFF)),
        y_raw=draw(st.integers(0, 0x7FFF)),
        theta_raw=draw(_s16),
        left_raw=draw(_s16),
        right_raw=draw(_s16),
        battery_dv=draw(_u8),
        stall_bumpers=draw(_u16),
        control_raw=draw(_s16),
        flags=draw(_u16),
        compass_raw=draw(_u8),
        sonars=tuple(draw(st.lists(st.tuples(_u8, _u16), max_size=32))),
        **{name: tail[name] for name in _TAIL_NAMES[:n_tail]},  # type: ignore[arg-type]
    )


@given(sips())
def test_sip_round_trips(sip: Sip) -> None:
    payload = encode_sip(sip)
    assert len(payload) <= MAX_PAYLOAD
    assert decode_sip(payload) == sip
    assert PacketReader().feed(build_packet(payload)) == [payload]


@given(st.integers(0, 0xFFFF), st.integers(0, 0xFF), st.text("abcdefgh", max_size=10))
def test_config_round_trips(watchdog_ms: int, cycle_ms: int, name: str) -> None:
    payload = encode_config(watchdog_ms=watchdog_ms, sip_cycle_ms=cycle_ms, name=name)
    cfg = decode_config(payload)
    assert (cfg.get("watchdog_ms"), cfg.get("sip_cycle_ms"), cfg.name) == (
        watchdog_ms,
        cycle_ms,
        name,
    )
    assert cfg.get("charge_threshold") == 0


@given(st.lists(st.binary(max_size=64), max_size=20))
def test_reader_never_raises_and_stays_bounded(chunks: list[bytes]) -> None:
    reader = PacketReader()
    for chunk in chunks:
        for payload in reader.feed(chunk):
            assert 1 <= len(payload) <= MAX_PAYLOAD
        assert reader.buffered <= MAX_PAYLOAD + 5


@given(
    garbage=st.binary(max_size=300),
    cut=st.integers(1, 40),
    flip=st.integers(0, 255),
    payload=st.binary(min_size=1, max_size=60),
    sizes=st.lists(st.integers(1, 50), min_size=1, max_size=8),
)
def test_reader_recovers_after_garbage_truncation_and_bad_checksum(
    garbage: bytes, cut: int, flip: int, payload: bytes, sizes: list[int]
) -> None:
    good = build_packet(payload)
    truncated = build_packet(bytes(range(40)))[: min(cut, 42)]
    corrupt = bytearray(build_packet(b"\x0b\x3b\x2c\x01"))
    corrupt[-1] ^= 1 + flip % 255  # any change of the checksum byte
    # Enough copies that the last one lies beyond any frame started inside the junk.
    copies = 2 + (2 * (MAX_PAYLOAD + 5)) // len(good)
    stream = garbage + truncated + bytes(corrupt) + good * copies
    reader = PacketReader()
    out: list[bytes] = []
    i = 0
    for size in sizes * (len(stream) // sum(sizes) + 1):  # arbitrary chunking
        out += reader.feed(stream[i : i + size])
        i += size
        if i >= len(stream):
            break
    assert out[-1] == payload
    assert out.count(payload) >= copies - 1  # a rejected frame consumes nothing
    assert reader.bad_checksum + reader.bad_length >= 1  # at least the corrupt packet


_junk_parts = st.one_of(
    st.binary(max_size=16),
    st.just(b"\xfa\xfb"),
    st.integers(0, 255).map(lambda n: b"\xfa\xfb" + bytes((n,))),  # any byte count, in or out of range
    payloads.map(build_packet),
    st.tuples(payloads, st.integers(0, MAX_PAYLOAD + 4)).map(lambda t: build_packet(t[0])[: t[1]]),
)


def _frames_by_the_rules(stream: bytes) -> list[bytes]:
    """The receiver rules of p2os.md, byte by byte: hunt FA FB, reject a byte count outside
    3..200 or a bad checksum and resume one byte further; an accepted packet is skipped whole,
    but for a last byte FA, where the hunt resumes (a frame a lost byte ran into the next packet
    must not swallow it)."""
    out: list[bytes] = []
    i = 0
    while i + 3 <= len(stream):
        count, end = stream[i + 2], i + 3 + stream[i + 2]
        if stream[i : i + 2] == b"\xfa\xfb" and 3 <= count <= 200 and end <= len(stream):
            payload = stream[i + 3 : end - 2]
            if checksum(payload) == int.from_bytes(stream[end - 2 : end], "big"):
                out.append(payload)
                i = end - 1 if stream[end - 1] == 0xFA else end
                continue
        i += 1
    return out


@given(st.lists(_junk_parts, max_size=30), st.integers(1, 64), payloads)
def test_reader_survives_header_dense_junk(parts: list[bytes], chunk: int, last: bytes) -> None:
    """Random bytes rarely contain FA FB; this stream is made of headers, byte counts, whole and
    truncated packets, read in arbitrary chunks. The reader must emit exactly what the receiver
    rules give, keep at most one packet buffered, and find the packet after the junk (the zero
    padding is longer than any frame started inside the junk)."""
    stream = b"".join(parts) + bytes(MAX_PAYLOAD + 5) + build_packet(last)
    reader = PacketReader()
    out: list[bytes] = []
    for i in range(0, len(stream), chunk):
        out += reader.feed(stream[i : i + chunk])
        assert reader.buffered <= MAX_PAYLOAD + 5
    assert out == _frames_by_the_rules(stream)
    assert out[-1] == last and reader.buffered == (build_packet(last)[-1] == 0xFA)
