"""SICK LMS 2xx telegram codec: public vectors, framing properties and round trips."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from agent.wire.sick_lms import (
    RANGE_MODES,
    Mode,
    Reply,
    SickDecodeError,
    Units,
    Variant,
    decode_measurements,
    decode_status,
    patch_config_block,
)
from agent.wire.sick_telegram import ACK, MAX_LEN, NAK, Telegram, TelegramReader, build_telegram, crc16
from sim_agent.emulators.sick_lms_sensor_side import (
    default_config_block,
    encode_measurements,
    encode_power_up,
    encode_ranges,
    encode_reply,
    encode_status_data,
)


def sick_vectors(shared_dir: Path) -> list[dict[str, Any]]:
    doc = json.loads((shared_dir / "protocols" / "vectors_public.json").read_text())
    vectors = [v for v in doc["vectors"] if v["protocol"] == "sick_lms2xx"]
    assert vectors, "no sick_lms2xx vectors in vectors_public.json"
    return vectors


def only(units: list[Telegram]) -> Telegram:
    framed = [u for u in units if u.address is not None]
    assert len(framed) == 1, units
    return framed[0]


# ---- public vectors ------------------------------------------------------------------------


def test_every_public_vector_frames_and_rebuilds(shared_dir: Path) -> None:
    for v in sick_vectors(shared_dir):
        raw = bytes.fromhex(v["hex"])
        d = v["decoded"]
        address = int(d.get("address", "0x80"), 16)
        crc = int(d["crc16_le_hex"][2:4] + d["crc16_le_hex"][0:2], 16)
        assert crc16(raw[:-2]) == crc, v["name"]
        assert raw[-2:] == bytes.fromhex(d["crc16_le_hex"]), v["name"]
        if "crc16_value" in d:
            assert crc == int(d["crc16_value"], 16), v["name"]
        assert int.from_bytes(raw[2:4], "little") == d["length"], v["name"]
        reader = TelegramReader()
        tel = only(reader.feed(raw))
        assert tel.address == address, v["name"]
        assert tel.command == int(d["command"][:4], 16), v["name"]
        assert tel.encode() == raw, v["name"]
        assert reader.crc_errors == reader.framing_errors == 0
        if "data_hex" in d:
            assert build_telegram(tel.command, bytes.fromhex(d["data_hex"]), address) == raw


def test_public_measurement_vectors_decode(shared_dir: Path) -> None:
    seen = 0
    for v in sick_vectors(shared_dir):
        d = v["decoded"]
        if not d["command"].startswith("0xB0"):
            continue
        seen += 1
        raw = bytes.fromhex(v["hex"])
        tel = only(TelegramReader().feed(raw))
        scan = decode_measurements(tel)
        assert scan.values.tolist() == [x["range"] for x in d["values"]], v["name"]
        assert scan.flag_bits.tolist() == [x["flag_bits"] for x in d["values"]], v["name"]
        assert scan.units.name.lower() == d["units_bits14_15"], v["name"]
        assert scan.status == int(d["status_byte"], 16)
        assert not scan.partial and scan.partial_offset_cdeg == 0
        assert len(scan.values) == d["num_values_bits0_9"]
        if "ranges_m" in d:
            np.testing.assert_allclose(scan.ranges_m, d["ranges_m"])
        # readings at the top of the 13-bit range are error codes, not ranges
        assert scan.no_return.tolist() == [x["range"] >= 0x1FF7 for x in d["values"]]
        words = [int(x["raw_hex"], 16) for x in d["values"]]
        assert encode_measurements(words, scan.units, status=scan.status or 0) == raw
    assert seen >= 2


def test_crc_worked_trace() -> None:
    telegram = bytes.fromhex("0200020020243408")
    trace = [crc16(telegram[:k]) for k in range(1, 7)]
    assert trace == [0x0002, 0x0204, 0x040A, 0x0A14, 0x1408, 0x0834]
    assert build_telegram(0x20, bytes((Mode.CONTINUOUS,))) == telegram


# ---- framing -------------------------------------------------------------------------------


def test_ack_nak_between_telegrams_and_address_filter() -> None:
    reply = encode_reply(Reply.MODE, b"\x00")
    request = build_telegram(0x31)
    reader = TelegramReader({0x80})
    units = reader.feed(bytes((ACK,)) + request + reply + bytes((NAK,)))
    assert units[0].is_ack and units[-1].is_nak
    assert [u.command for u in units if u.address is not None] == [Reply.MODE]
    assert units[1] == Telegram(0x80, Reply.MODE, b"\x00", 0x10)
    assert reader.foreign_telegrams == 1 and reader.discarded_bytes == 0


def test_implausible_length_and_split_feed() -> None:
    reply = encode_reply(Reply.STATUS, bytes(range(40)))
    junk = bytes((0x02, 0x80, 0xFF, 0xFF))  # LEN 65535 > MAX_LEN
    reader = TelegramReader()
    got = []
    for i in range(0, len(junk + reply), 3):
        got += reader.feed((junk + reply)[i : i + 3])
    assert only(got).data == bytes(range(40))
    assert reader.framing_errors >= 1


def test_build_telegram_rejects_oversize() -> None:
    build_telegram(0xB0, bytes(MAX_LEN - 1))
    with pytest.raises(ValueError):
        build_telegram(0xB0, bytes(MAX_LEN))


telegrams = st.builds(
    lambda command, data, reply: build_telegram(
        command, data + b"\x10" if reply else data, 0x80 if reply else 0x00
    ),
    st.integers(0, 255),
    st.binary(max_size=40),
    st.booleans(),
)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    bounds = [0, *points, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(bounds)]


@given(st.binary(max_size=2000), st.lists(st.integers(0, 2000), max_size=20))
def test_reader_never_raises_and_only_emits_what_was_sent(data: bytes, cuts: list[int]) -> None:
    reader = TelegramReader()
    units = [u for chunk in chunked(data, cuts) for u in reader.feed(chunk)]
    for u in units:
        assert u.encode() in data


scans = st.builds(
    lambda n, seed: encode_measurements(
        np.random.default_rng(seed).integers(0, 1 << 16, n, dtype=np.uint16), Units.MM
    ),
    st.sampled_from([5, 181, 361]),
    st.integers(0, 2**32 - 1),
)
"""0xB0 telegrams with random words: long, and full of false STX bytes like real scans."""

any_telegram = st.one_of(telegrams, scans)


def feed_all(reader: TelegramReader, data: bytes, cuts: list[int], bytewise: bool) -> list[Telegram]:
    """Feed ``data`` one byte per read (a serial port at 38400 baud) or in random pieces."""
    pieces = [data[i : i + 1] for i in range(len(data))] if bytewise else chunked(data, cuts)
    return [u for piece in pieces for u in reader.feed(piece)]


def spans_boundary(stream: bytes, boundary: int) -> bool:
    """Whether a CRC-valid candidate starts before ``boundary`` and ends after it.

    Line noise that happens to frame a valid telegram over the start of the next real one
    (odds about 2^-16 per false STX) hides it; no parser can tell, so properties exclude it.
    """
    for k in range(boundary):
        if stream[k] != 0x02 or k + 4 > len(stream):
            continue
        end = k + (stream[k + 2] | stream[k + 3] << 8) + 6
        if boundary < end <= len(stream) and crc16(stream[k : end - 2]) == int.from_bytes(
            stream[end - 2 : end], "little"
        ):
            return True
    return False


@given(
    st.binary(max_size=300),
    any_telegram,
    st.binary(max_size=30),
    st.lists(st.integers()),
    st.booleans(),
)
def test_reader_recovers_the_next_telegram_after_garbage(
    garbage: bytes, telegram: bytes, tail: bytes, cuts: list[int], bytewise: bool
) -> None:
    stream = garbage + telegram + tail
    assume(not spans_boundary(stream, len(garbage)))
    reader = TelegramReader()
    framed = [u.encode() for u in feed_all(reader, stream, cuts, bytewise) if u.address is not None]
    assert telegram in framed
    assert reader.buffered <= MAX_LEN + 6


@given(
    st.binary(max_size=20).map(lambda b: b.replace(b"\x02", b"")),
    st.sampled_from([b"\x02\x80\x2c\x03", b"\x02\x80\x05", b"\x02", b"\x02\x00\x01\x00\x31"]),
    any_telegram,
    st.lists(st.integers()),
    st.booleans(),
)
def test_reader_recovers_after_a_false_header(
    noise: bytes, header: bytes, telegram: bytes, cuts: list[int], bytewise: bool
) -> None:
    """A false STX whose LEN (up to 812) runs past the real telegram does not hide it."""
    stream = noise + header + telegram
    assume(not spans_boundary(stream, len(noise + header)))
    reader = TelegramReader()
    framed = [u.encode() for u in feed_all(reader, stream, cuts, bytewise) if u.address is not None]
    assert framed == [telegram]
    assert reader.framing_errors + reader.crc_errors >= 1


@given(any_telegram, st.data(), any_telegram, st.lists(st.integers()), st.booleans())
def test_reader_recovers_after_a_cut_telegram(
    cut: bytes, data: st.DataObject, good: bytes, cuts: list[int], bytewise: bool
) -> None:
    """A telegram cut short (the sensor power-cycled mid-scan) is dropped, the next one kept."""
    keep = data.draw(st.integers(1, len(cut) - 1))
    stream = cut[:keep] + good
    assume(not spans_boundary(stream, keep))
    reader = TelegramReader()
    framed = [u.encode() for u in feed_all(reader, stream, cuts, bytewise) if u.address is not None]
    assert framed == [good]
    assert reader.framing_errors + reader.crc_errors >= 1


@given(any_telegram, any_telegram, st.integers(1, 255), st.lists(st.integers()), st.booleans())
def test_reader_recovers_after_bad_crc(
    bad: bytes, good: bytes, flip: int, cuts: list[int], bytewise: bool
) -> None:
    corrupted = bad[:-1] + bytes((bad[-1] ^ flip,))
    reader = TelegramReader()
    units = feed_all(reader, corrupted + good, cuts, bytewise)
    assert reader.crc_errors >= 1
    assert good in [u.encode() for u in units if u.address is not None]
    assert corrupted not in [u.encode() for u in units]


@given(
    st.lists(
        st.tuples(st.binary(max_size=12).map(lambda b: b.replace(b"\x02", b"")), any_telegram),
        max_size=6,
    ),
    st.lists(st.integers()),
    st.booleans(),
)
def test_reader_recovers_every_telegram_between_noise_bursts(
    parts: list[tuple[bytes, bytes]], cuts: list[int], bytewise: bool
) -> None:
    """Noise without STX between telegrams costs none of them, whatever the read sizes."""
    stream = b"".join(noise + telegram for noise, telegram in parts)
    reader = TelegramReader()
    units = feed_all(reader, stream, cuts, bytewise)
    assert [u.encode() for u in units if u.address is not None] == [t for _, t in parts]
    assert reader.buffered == 0


@given(
    st.lists(
        st.one_of(
            st.binary(max_size=40),
            any_telegram,
            any_telegram.flatmap(lambda t: st.integers(1, len(t)).map(lambda k: t[:k])),
            st.sampled_from([b"\x02\x80\xff\xff", b"\x02\x80\x2c\x03", b"\x06", b"\x15"]),
        ),
        max_size=12,
    ),
    st.sampled_from([None, {0x80}, {0x00}]),
    st.lists(st.integers()),
    st.booleans(),
)
def test_reader_never_raises_on_mixed_noise(
    parts: list[bytes], addresses: set[int] | None, cuts: list[int], bytewise: bool
) -> None:
    """Fragments, cut and foreign telegrams and false headers: no exception, only bytes
    that were sent, and the buffer stays within one telegram."""
    data = b"".join(parts)
    reader = TelegramReader(addresses)
    units = feed_all(reader, data, cuts, bytewise)
    for u in units:
        assert u.encode() in data
        assert addresses is None or u.address is None or u.address in addresses
    assert reader.buffered <= MAX_LEN + 6


@given(st.lists(telegrams, max_size=8), st.lists(st.integers()))
def test_reader_stream_of_telegrams_round_trips(stream: list[bytes], cuts: list[int]) -> None:
    reader = TelegramReader()
    data = b"".join(stream)
    units = [u for chunk in chunked(data, cuts) for u in reader.feed(chunk)]
    assert [u.encode() for u in units] == stream
    assert reader.crc_errors == reader.framing_errors == 0


@given(st.integers(0, 255), st.binary(max_size=60), st.integers(0, 255), st.integers(0, 0x7F))
def test_reply_fields_round_trip(code: int, data: bytes, status: int, address: int) -> None:
    tel = only(TelegramReader().feed(encode_reply(code, data, status, address)))
    assert tel == Telegram(0x80 | address, code, data, status)


# ---- measured values -----------------------------------------------------------------------


@given(
    st.sampled_from([101, 181, 201, 361, 401, 5, 1]),
    st.sampled_from(list(Units)),
    st.sampled_from(sorted(RANGE_MODES)),
    st.one_of(st.none(), st.integers(0, 255)),
    st.data(),
)
def test_measurements_round_trip(
    n: int, units: Units, mode: int, scan_index: int | None, data: st.DataObject
) -> None:
    words = np.frombuffer(data.draw(st.binary(min_size=2 * n, max_size=2 * n)), "<u2")
    tel = only(TelegramReader().feed(encode_measurements(words, units, scan_index=scan_index)))
    scan = decode_measurements(tel, mode)
    rm = RANGE_MODES[mode]
    assert scan.values.tolist() == (words & rm.mask).tolist()
    assert scan.flag_bits.tolist() == (words >> rm.value_bits).tolist()
    assert scan.units is units and scan.scan_index == scan_index
    np.testing.assert_allclose(scan.ranges_m, scan.values * units.metres)
    assert scan.dazzle.tolist() == ((words & 0x8000 != 0) & (mode == 0)).tolist()
    assert len(scan.bearings_rad) == n
    # LMS fields are symmetric about the forward axis
    assert scan.bearings_rad[0] == pytest.approx(-scan.bearings_rad[-1])


@given(st.binary(min_size=362, max_size=362), st.sampled_from([Units.MM, Units.CM]))
def test_ranges_round_trip_within_half_a_unit(seed: bytes, units: Units) -> None:
    w = np.frombuffer(seed, "<u2").astype(np.float64)
    r = w / 65535.0 * 7.9
    r[w % 97 == 0] = math.inf
    r[w % 101 == 0] = math.nan
    scan = decode_measurements(
        only(TelegramReader().feed(encode_measurements(encode_ranges(r, units), units)))
    )
    finite = np.isfinite(r)
    assert scan.no_return.tolist() == (~finite).tolist()
    np.testing.assert_allclose(scan.ranges_m[finite], r[finite], atol=units.metres / 2 + 1e-12)


def test_variant_geometry() -> None:
    cases = {(180, 100): 181, (180, 50): 361, (100, 100): 101, (100, 50): 201, (100, 25): 401}
    for (fov, res), n in cases.items():
        v = Variant(fov, res)
        assert v.values == n and Variant.from_count(n) == v
        assert v.angle_min_rad == pytest.approx(-math.radians(fov) / 2)
        last = v.angle_min_rad + (n - 1) * v.increment_rad
        assert last == pytest.approx(math.radians(fov) / 2)
    with pytest.raises(ValueError, match=r"0\.25"):
        Variant(180, 25)
    assert Variant(180, 50).encode() == bytes.fromhex("b4003200")


def test_scan_bearings_follow_the_variant() -> None:
    words = encode_ranges(np.full(361, 2.0), Units.MM)
    scan = decode_measurements(only(TelegramReader().feed(encode_measurements(words, Units.MM))))
    assert scan.angle_min_rad == pytest.approx(-math.pi / 2)
    assert scan.angle_increment_rad == pytest.approx(math.radians(0.5))
    assert scan.bearings_rad[180] == pytest.approx(0.0)
    assert scan.max_range_m == pytest.approx(8.183)


def test_partial_scan_fields() -> None:
    words = encode_ranges(np.full(181, 1.0), Units.MM)
    raw = encode_measurements(words, Units.MM, partial_offset_cdeg=50)
    scan = decode_measurements(only(TelegramReader().feed(raw)), variant=Variant(180, 50))
    assert scan.partial and scan.partial_offset_cdeg == 50
    assert scan.angle_min_rad == pytest.approx(math.radians(-89.5))
    assert scan.angle_increment_rad == pytest.approx(math.radians(1.0))


def test_dazzle_and_no_return_flags() -> None:
    words = encode_ranges(
        [1.0, 2.0, 3.0, 9.0],
        Units.MM,
        no_return=[False, True, False, False],
        dazzle=[False, False, True, False],
    )
    assert words.tolist() == [1000, 0x1FFF, 3000 | 0x8000, 0x1FFF]
    scan = decode_measurements(only(TelegramReader().feed(encode_measurements(words, Units.MM))))
    assert scan.no_return.tolist() == [False, True, False, True]
    assert scan.dazzle.tolist() == [False, False, True, False]
    assert scan.ranges_m[2] == pytest.approx(3.0)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"\x05", "count word"),
        (b"\x05\x40\x00\x00", "announces 5 values"),
        (b"\x01\xc0\x00\x00", "undefined units"),
    ],
)
def test_malformed_measurements_raise_protocol_error(data: bytes, match: str) -> None:
    with pytest.raises(SickDecodeError, match=match):
        decode_measurements(Telegram(0x80, Reply.VALUES, data, 0x10))


def test_decode_rejects_other_telegrams_and_wrong_variant() -> None:
    with pytest.raises(SickDecodeError):
        decode_measurements(Telegram(0x80, Reply.MODE, b"\x00", 0x10))
    words = encode_ranges(np.ones(181), Units.MM)
    tel = only(TelegramReader().feed(encode_measurements(words, Units.MM)))
    with pytest.raises(SickDecodeError, match="181 values"):
        decode_measurements(tel, variant=Variant(180, 50))
    with pytest.raises(SickDecodeError, match="0x3F"):
        decode_measurements(tel, measuring_mode=0x3F)


# ---- status, configuration, power-up -------------------------------------------------------


def test_status_round_trip() -> None:
    data = encode_status_data(
        operating_mode=Mode.CONTINUOUS,
        variant=Variant(100, 25),
        measuring_mode=0,
        units=Units.MM,
        address=3,
    )
    tel = only(TelegramReader().feed(encode_reply(Reply.STATUS, data)))
    status = decode_status(tel)
    assert (status.operating_mode, status.fov_deg, status.resolution_cdeg) == (0x24, 100, 25)
    assert (status.units, status.address, status.software_version) == (1, 3, "V02.10")
    with pytest.raises(SickDecodeError):
        decode_status(Telegram(0x80, Reply.STATUS, b"\x00" * 10, 0x10))


def test_patch_config_block() -> None:
    block = default_config_block()
    patched = patch_config_block(block, 0x00, Units.MM)
    assert len(patched) == 34 and patched[6] == 1 and patched[5] == 0
    assert patched[:5] == block[:5] and patched[7:] == block[7:]
    with pytest.raises(SickDecodeError):
        patch_config_block(b"\x00" * 3, 0, Units.MM)


def test_power_up_telegram() -> None:
    tel = only(TelegramReader({0x80}).feed(b"\x00\xff" + encode_power_up()))
    assert tel.command == Reply.POWER_UP and tel.data.startswith(b"LMS")
