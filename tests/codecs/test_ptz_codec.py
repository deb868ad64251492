"""PTZ camera: VISCA and VC-C4 byte vectors, conversions, reply parsing, units, controller, driver."""

from __future__ import annotations

import itertools
import json
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.drivers import frames
from agent.drivers import ptz_camera as ptz
from agent.drivers import ptz_lines as lines
from agent.drivers import ptz_units as units
from agent.ports import CameraDriver, DeviceNotFound
from agent.types import CameraFrame, Pose2
from agent.wire import vcc4, visca

# --- the public vectors ------------------------------------------------------------------------

# Each builder returns the camera bytes of one vector (TTY2 vectors: the wrapped payload).
BUILDERS: dict[str, Callable[[], bytes]] = {
    "address_set_broadcast": visca.visca_address_set,
    "power_on": lambda: visca.visca_power(True),
    "power_off": lambda: visca.visca_power(False),
    "zoom_direct_0x200": lambda: visca.zoom_direct(0x200),
    "zoom_0": lambda: visca.zoom_direct(0),
    "pantilt_abs_pan30_tilt_minus5_D30": lambda: visca.pan_tilt_absolute(
        visca.visca_pan_deg_to_units(30.0), visca.visca_tilt_deg_to_units(-5.0), 0x18, 0x14
    ),
    "pantilt_position_inquiry": visca.pan_tilt_inquiry,
    "TTY2_wrapped_power_on": lambda: visca.visca_power(True),
    "TTY2_wrapped_pantilt_abs_pan30_tilt_minus5": lambda: visca.pan_tilt_absolute(264, -60, 0x18, 0x14),
    "pt_abs_0_0": lambda: visca.pan_tilt_absolute(0, 0, 0x18, 0x14),
    "pt_rel_p88_0": lambda: visca.pan_tilt_relative(
        visca.visca_pan_deg_to_units(10.0), 0, 0x18, 0x14
    ),
    "pt_stop": visca.pan_tilt_stop,
    "zoom_inq": visca.zoom_inquiry,
    "power_on_via_tty2": lambda: vcc4.vcc4_power(True),
    "power_off_via_tty2": lambda: vcc4.vcc4_power(False),
    "control_mode_via_tty2": vcc4.vcc4_host_control,
    "pantilt_0_0_via_tty2": lambda: vcc4.vcc4_pan_tilt(0.0, 0.0),
    "pantilt_minus30_minus10_via_tty2": lambda: vcc4.vcc4_pan_tilt(-30.0, -10.0),
    "zoom_1000_via_tty2": lambda: vcc4.vcc4_zoom(1000),
    "set_tilt_range_via_tty2": lambda: vcc4.vcc4_set_tilt_range(-30.0, 88.0),
    "stop_aria": vcc4.vcc4_stop,
}


def _vectors(shared_dir: Path) -> dict[str, dict]:
    data = json.loads((shared_dir / "protocols" / "vectors_public.json").read_text())
    return {v["name"]: v for v in data["vectors"] if v["protocol"] in ("visca", "vcc4")}


def _p2os_tty2(payload: bytes) -> bytes:
    """Reference P2OS framing of a TTY2 string command (test oracle, independent of p2os.py)."""
    body = bytes((42, 0x2B, len(payload))) + payload
    ck = 0
    for i in range(0, len(body) - 1, 2):
        ck = (ck + ((body[i] << 8) | body[i + 1])) & 0xFFFF
    if len(body) % 2:
        ck ^= body[-1]
    return bytes((0xFA, 0xFB, len(body) + 2)) + body + bytes((ck >> 8, ck & 0xFF))


def test_every_public_vector_has_a_builder(shared_dir: Path) -> None:
    assert set(_vectors(shared_dir)) == set(BUILDERS)


@pytest.mark.parametrize("name", sorted(BUILDERS))
def test_public_vector(shared_dir: Path, name: str) -> None:
    vec = _vectors(shared_dir)[name]
    expected = bytes.fromhex(vec["hex"])
    sent: list[bytes] = []
    line = lines.AuxControlLine(sent.append)
    line.write(BUILDERS[name]())
    camera_bytes = sent[0]
    if expected[:2] == b"\xfa\xfb":
        assert _p2os_tty2(camera_bytes) == expected
    else:
        assert camera_bytes == expected


def test_tty2_vectors_match_the_p2os_codec_when_present(shared_dir: Path) -> None:
    p2os = pytest.importorskip("agent.wire.p2os")
    for name, vec in _vectors(shared_dir).items():
        if bytes.fromhex(vec["hex"])[:2] == b"\xfa\xfb":
            assert p2os.command(42, BUILDERS[name]()) == bytes.fromhex(vec["hex"]), name


def test_visca_reply_examples(shared_dir: Path) -> None:
    vecs = _vectors(shared_dir)
    pt = vecs["pantilt_position_inquiry"]["decoded"]
    reply = visca.parse_visca_reply(bytes.fromhex(pt["example_reply_hex"]))
    assert reply is not None and reply.kind is visca.ViscaReplyKind.COMPLETION
    pan, tilt = visca.decode_pan_tilt_position(reply) or (None, None)
    ex = pt["example_reply_decoded"]
    assert (pan, tilt) == (ex["pan_units"], ex["tilt_units"])
    assert visca.visca_pan_units_to_deg(pan) == pytest.approx(ex["pan_deg_D30"], abs=1e-3)
    assert visca.visca_tilt_units_to_deg(tilt) == pytest.approx(ex["tilt_deg_D30"], abs=1e-3)
    z = vecs["zoom_inq"]["decoded"]
    zr = visca.parse_visca_reply(bytes.fromhex(z["example_reply_hex"]))
    assert zr is not None and visca.decode_zoom_position(zr) == z["decoded_zoom"]
    addr = visca.parse_visca_reply(bytes.fromhex("883002ff"))
    assert addr is not None and addr.kind is visca.ViscaReplyKind.ADDRESS and addr.payload == b"\x02"


def test_visca_reply_kinds() -> None:
    ack = visca.parse_visca_reply(bytes.fromhex("9041ff"))
    done = visca.parse_visca_reply(bytes.fromhex("9052ff"))
    err = visca.parse_visca_reply(bytes.fromhex("906141ff"))
    clear = visca.parse_visca_reply(bytes.fromhex("88010001ff"))
    assert ack == visca.ViscaReply(visca.ViscaReplyKind.ACK, 1, 1)
    assert done == visca.ViscaReply(visca.ViscaReplyKind.COMPLETION, 1, 2)
    assert err is not None and err.kind is visca.ViscaReplyKind.ERROR
    assert err.error_name == "NOT_EXECUTABLE" and err.socket == 1
    assert clear is not None and clear.kind is visca.ViscaReplyKind.IF_CLEAR
    on = visca.parse_visca_reply(bytes.fromhex("905002ff"))
    assert on is not None and visca.decode_power(on) is True
    version = visca.parse_visca_reply(bytes.fromhex("905000010402010002ff"))
    assert version is not None
    assert visca.decode_version(version) == visca.ViscaVersion(0x0001, 0x0402, 0x0100, 2)
    for bad in ("", "ff", "9041", "9141ff", "90ff", "907fff"):
        assert visca.parse_visca_reply(bytes.fromhex(bad)) is None


def test_visca_conversions_and_rulings() -> None:
    assert visca.visca_pan_deg_to_units(45.0) == 396  # Sony/Player scale, not ARIA's 440
    assert visca.visca_nibbles(396) == bytes.fromhex("0001080c")
    assert visca.visca_pan_deg_to_units(150.0) == 880  # clamped at +100 deg
    assert visca.visca_tilt_deg_to_units(-40.0) == -300
    assert visca.zoom_direct(2000)[4:8] == visca.visca_nibbles(1023)
    assert visca.visca_pan_deg_to_units(170.0, visca.EVI_D70) == 0x08DB
    assert visca.visca_tilt_deg_to_units(90.0, visca.EVI_D70) == 0x04B0
    assert visca.visca_tilt_deg_to_units(-30.0, visca.EVI_D70) == -400
    assert visca.visca_nibbles(-1) == b"\x0f\x0f\x0f\x0f"
    assert visca.visca_cancel(1) == bytes.fromhex("8121ff")
    assert visca.pan_tilt_home() == bytes.fromhex("81010604ff")
    assert visca.visca_if_clear() == bytes.fromhex("88010001ff")
    with pytest.raises(ValueError):
        visca.pan_tilt_absolute(0, 0, 0x19, 0x14)
    with pytest.raises(ValueError):
        visca.visca_power(True, address=8)


def test_vcc4_conversions_and_rulings() -> None:
    assert vcc4.vcc4_deg_to_units(30.0) == 0x810B  # ARIA rounding (floor would give 810A)
    assert vcc4.vcc4_deg_to_units(90.0) == 0x8320
    assert vcc4.vcc4_deg_to_units(-30.0) == 0x7EF5
    assert vcc4.vcc4_pan_tilt(120.0, 0.0) == vcc4.vcc4_pan_tilt(98.0, 0.0)  # clamped
    assert vcc4.vcc4_zoom_request() == bytes.fromhex("ff303000b430ef")  # with the EF footer
    assert vcc4.vcc4_pan_slew(90.0)[5:-1] == b"320"  # 90 / 0.1125 = 800 = 0x320
    assert vcc4.vcc4_units_to_deg(0x810A) == pytest.approx(29.925)
    pt = vcc4.parse_vcc4_reply(b"\xfe\x30\x30\x30\x30" + b"810B7FA7" + b"\xef")
    assert pt is not None and pt.ok
    pan, tilt = vcc4.decode_vcc4_pan_tilt(pt) or (0.0, 0.0)
    assert pan == pytest.approx(30.0375) and tilt == pytest.approx(-10.0125)
    zoom = vcc4.parse_vcc4_reply(b"\xfe\x30\x30\x30\x30" + b"03E8" + b"\xef")
    assert zoom is not None and vcc4.decode_vcc4_zoom(zoom) == 1000
    busy = vcc4.parse_vcc4_reply(bytes.fromhex("fe30303130ef"))
    assert busy is not None and busy.busy and vcc4.decode_vcc4_pan_tilt(busy) is None
    assert vcc4.parse_vcc4_reply(bytes.fromhex("fe303030ef")) is None


# --- properties ------------------------------------------------------------------------------


@given(st.floats(-100.0, 100.0))
def test_d30_pan_round_trip(deg: float) -> None:
    back = visca.visca_pan_units_to_deg(visca.visca_pan_deg_to_units(deg))
    assert abs(back - deg) <= 0.5 / 8.8 + 1e-9


@given(st.floats(-30.0, 90.0))
def test_d70_tilt_round_trip(deg: float) -> None:
    back = visca.visca_tilt_units_to_deg(visca.visca_tilt_deg_to_units(deg, visca.EVI_D70), visca.EVI_D70)
    assert abs(back - deg) <= 0.5 * 0.075 + 1e-9


@given(st.floats(-98.0, 98.0))
def test_vcc4_round_trip(deg: float) -> None:
    back = vcc4.vcc4_units_to_deg(vcc4.vcc4_deg_to_units(deg))
    assert -0.51 * 0.1125 <= back - deg <= 0.5 * 0.1125 + 1e-9


@given(st.integers(-0x8000, 0x7FFF))
def test_nibbles_round_trip(value: int) -> None:
    assert visca.visca_from_nibbles(visca.visca_nibbles(value)) == value


@given(st.floats(-math.pi, math.pi), st.booleans())
def test_pan_sign_round_trip(pan: float, inverted: bool) -> None:
    deg = units.robot_pan_to_camera_deg(pan, inverted)
    assert units.camera_pan_deg_to_robot(deg, inverted) == pytest.approx(pan, abs=1e-12)


@given(st.binary(max_size=64))
def test_reply_parsing_never_raises(data: bytes) -> None:
    visca.parse_visca_reply(data)
    vcc4.parse_vcc4_reply(data)
    packets, rest = visca.split_visca_stream(data)
    assert len(rest) <= 16
    for p in packets:
        reply = visca.parse_visca_reply(p)
        if reply is not None:
            visca.decode_pan_tilt_position(reply)
            visca.decode_zoom_position(reply)
            visca.decode_power(reply)
            visca.decode_version(reply)
    answers, _ = vcc4.split_vcc4_stream(data)
    for a in answers:
        r = vcc4.parse_vcc4_reply(a)
        if r is not None:
            vcc4.decode_vcc4_pan_tilt(r)
            vcc4.decode_vcc4_zoom(r)
    units.ViscaPtz().feed(data)
    units.Vcc4Ptz().feed(data)


@given(st.lists(st.integers(0, 2), min_size=1, max_size=12))
def test_visca_stream_reassembles_split_replies(cuts: list[int]) -> None:
    stream = bytes.fromhex("9041ff" "90500f0d0f080000030cff" "9051ff")
    unit = units.ViscaPtz()
    events: list[tuple[str, float]] = []
    pos = 0
    for c in cuts:
        events += unit.feed(stream[pos : pos + c])
        pos += c
    events += unit.feed(stream[pos:])
    pan = [v for k, v in events if k == "pan"]
    assert pan == [pytest.approx(math.radians(520 / 8.8))]  # camera left = robot CCW


def test_both_units_feed_the_same_events() -> None:
    """The unit base turns either model's replies into one event vocabulary, in agent units."""
    vis = units.ViscaPtz()
    stream = "9041ff" "906103ff" "906104ff" "906141ff" "90500f0d0f080000030cff" "905000020000ff"
    assert vis.feed(bytes.fromhex(stream)) == [
        ("ack", 0.0),
        ("busy", 0.0),  # buffer full: send again
        # a cancelled command reports nothing
        ("error", 65.0),
        ("pan", pytest.approx(math.radians(520 / 8.8))),
        ("tilt", pytest.approx(math.radians(60 / 12.0))),
        ("zoom", pytest.approx(512 / 1023)),
    ]
    can = units.Vcc4Ptz(inverted=True)
    answers = [b"\xfe\x30\x30\x30\x30\xef", bytes.fromhex("fe30303130ef"), bytes.fromhex("fe30303930ef")]
    answers += [b"\xfe\x30\x30\x30\x30810B7FA7\xef", b"\xfe\x30\x30\x30\x3003E8\xef"]
    assert can.feed(b"".join(answers)) == [
        ("ack", 0.0),
        ("busy", 0.0),
        ("error", float(0x39)),
        ("pan", pytest.approx(math.radians(30.0375))),  # upside down: camera right = robot left
        ("tilt", pytest.approx(math.radians(10.0125))),  # and tilt flips
        ("zoom", pytest.approx(1000 / 1960)),
    ]
    assert can.tilt_limits_rad == pytest.approx((math.radians(-88.0), math.radians(30.0)))
    assert can.startup()[-2:] == [*can.pan_tilt(units.PtzPose()), *can.zoom(0.0)]
    assert [o.data for o in vis.shutdown()][-1] == visca.visca_power(False)


# --- controller --------------------------------------------------------------------------------


class FakeLine:
    """Records writes; replies are queued by the test."""

    def __init__(self) -> None:
        self.written: list[bytes] = []
        self.requested: list[int] = []
        self.rx = b""
        self.closed = False

    def write(self, data: bytes) -> None:
        self.written.append(data)

    def read(self) -> bytes:
        out, self.rx = self.rx, b""
        return out

    def request(self, count: int) -> None:
        self.requested.append(count)

    def close(self) -> None:
        self.closed = True


def test_vcc4_startup_sequence_and_pacing() -> None:
    line = FakeLine()
    ctl = ptz.PtzController(line, units.Vcc4Ptz(), command_interval_s=0.3)
    for i in range(40):
        ctl.service(i * 0.1)
    assert line.written[:4] == [
        vcc4.vcc4_power(True),
        vcc4.vcc4_host_control(),
        vcc4.vcc4_init(),
        vcc4.vcc4_set_tilt_range(-30.0, 88.0),
    ]
    assert line.written[6:8] == [vcc4.vcc4_pan_tilt(0.0, 0.0), vcc4.vcc4_zoom(0)]
    assert len(line.written) == 8  # then quiet: nothing changed, unidirectional line
    assert set(line.requested) == {6}


def test_pan_is_ccw_positive_and_converted_once() -> None:
    line = FakeLine()
    ctl = ptz.PtzController(line, units.ViscaPtz(), command_interval_s=0.0)
    for i in range(5):
        ctl.service(i * 0.1)
    line.written.clear()
    ctl.set_target(units.PtzPose(math.radians(30.0), math.radians(-5.0), 0.0))
    ctl.service(1.0)
    # 30 deg to the robot's left is 30 deg to the camera's left: pan units -264.
    assert line.written == [visca.pan_tilt_absolute(-264, -60, 0x18, 0x14)]
    for i in range(1, 30):
        ctl.service(1.0 + 0.1 * i)
    assert ctl.pose.pan_rad == pytest.approx(math.radians(30.0))  # predicted by slew rate


def test_reported_pose_enables_inquiries() -> None:
    line = FakeLine()
    ctl = ptz.PtzController(line, units.ViscaPtz(), command_interval_s=0.0, inquiry_interval_s=0.5)
    for i in range(6):
        ctl.service(i * 0.1)
    assert not ctl.bidirectional
    line.rx = bytes.fromhex("9041ff9051ff")
    line.written.clear()
    ctl.service(1.0)
    assert ctl.bidirectional
    ctl.service(1.1)
    ctl.service(1.2)  # the next inquiry is not due before 1.5
    assert line.written == [visca.pan_tilt_inquiry(), visca.zoom_inquiry()]
    line.rx = bytes.fromhex("90500f0d0f080000030cff" "905000020000ff")
    ctl.service(1.8)
    assert ctl.pose.pan_rad == pytest.approx(math.radians(520 / 8.8))
    assert ctl.pose.tilt_rad == pytest.approx(math.radians(5.0))
    assert ctl.pose.zoom == pytest.approx(512 / 1023)
    line.rx = bytes.fromhex("906141ff")
    ctl.service(1.9)
    assert ctl.last_error is not None and "0x41" in ctl.last_error


def test_busy_answer_resends_the_last_command() -> None:
    line = FakeLine()
    ctl = ptz.PtzController(line, units.Vcc4Ptz(), command_interval_s=0.3)
    ctl.service(0.0)
    line.rx = bytes.fromhex("fe30303130ef")  # busy
    ctl.service(0.3)
    line.rx = bytes.fromhex("fe30303030ef")  # ok
    ctl.service(0.6)
    assert line.written == [vcc4.vcc4_power(True), vcc4.vcc4_power(True), vcc4.vcc4_host_control()]
    assert ctl.last_error is None


def test_targets_are_clamped_to_the_unit() -> None:
    ctl = ptz.PtzController(FakeLine(), units.ViscaPtz())
    ctl.set_target(units.PtzPose(math.radians(170.0), math.radians(40.0), 3.0))
    t = ctl.target
    assert (t.pan_rad, t.tilt_rad, t.zoom) == pytest.approx(
        (math.radians(100.0), math.radians(25.0), 1.0)
    )


def test_aux_line_requests_and_feeds() -> None:
    sent: list[bytes] = []
    asked: list[int] = []
    line = lines.AuxControlLine(sent.append, asked.append)
    line.write(visca.visca_power(True))
    line.request(500)
    line.feed(b"\x90\x41")
    line.feed(b"\xff")
    assert sent == [visca.visca_power(True)] and asked == [200]
    assert line.read() == b"\x90\x41\xff" and line.read() == b""


def test_serial_line_loopback_and_missing_port() -> None:
    line = lines.SerialControlLine("loop://")
    line.write(visca.visca_power(True))
    deadline = time.monotonic() + 1.0
    got = b""
    while len(got) < 6 and time.monotonic() < deadline:
        got += line.read()
    line.close()
    assert got == visca.visca_power(True)
    with pytest.raises(DeviceNotFound):
        lines.SerialControlLine("/dev/does-not-exist-ptz")


def test_missing_video_device_is_a_clear_error() -> None:
    with pytest.raises(DeviceNotFound, match="does not exist"):
        frames.FrameSource("/dev/video-none-here")
    assert frames.parse_video_source("2") == 2
    assert frames.parse_video_source("rtsp://cam/stream") == "rtsp://cam/stream"


# --- the driver end to end ------------------------------------------------------------------


class RenderedFrames:
    """Frames of a fixed rendered scene at ~50 Hz."""

    def __init__(self, image: np.ndarray) -> None:
        self.image = image
        self.closed = False

    def read(self) -> np.ndarray | None:
        time.sleep(0.02)
        return self.image.copy()

    def close(self) -> None:
        self.closed = True


def test_driver_yields_frames_for_the_perception_stage() -> None:
    """The driver detects nothing itself: its frames carry the image, the optics and the head
    pose, and the agent's perception stage finds the marker in them."""
    from agent.estimation.perception.detector import MarkerDetector
    from agent.estimation.perception.markers import MarkerConfig
    from agent.maps.loader import load_map
    from sim_agent.world.camera_render import MarkerPanel, RenderedRobot, render_view

    grid = load_map("corridor")
    cam = Pose2(1.5, 7.0, 0.0)
    evader = RenderedRobot(Pose2(5.0, 7.3, 0.0), marker=MarkerPanel())
    image = render_view(grid, cam, math.radians(48.8), 320, 240, [evader])
    line, source = FakeLine(), RenderedFrames(image)
    cfg = ptz.PtzCameraConfig(command_interval_s=0.05)
    driver = ptz.PtzCameraDriver(cfg, line, source)
    try:
        assert isinstance(driver, CameraDriver)
        assert not hasattr(driver, "track")  # the agent core aims; the driver only points
        deadline = time.monotonic() + 3.0
        got: list[CameraFrame] = []
        while time.monotonic() < deadline and len(got) < 5:
            got += driver.poll()
            time.sleep(0.05)
        assert got and driver.fault is None
        assert all(isinstance(f, CameraFrame) for f in got)
        f = got[0]
        assert f.optics is driver.camera and f.optics.hfov_wide_rad == pytest.approx(math.radians(48.8))
        assert (f.pan_rad, f.tilt_rad, f.zoom) == (0.0, 0.0, 0.0)  # centred at start-up
        assert np.array_equal(f.image, image) and not f.image.flags.writeable
        assert [g.stamp_s for g in got] == sorted(g.stamp_s for g in got)
        dset = MarkerDetector(f.optics, MarkerConfig()).detect(
            f.image, f.pan_rad, f.zoom, stamp_s=f.stamp_s, tilt_rad=f.tilt_rad
        )
        best = dset.detections[0]
        assert best.bearing_rad == pytest.approx(math.atan2(0.3, 3.5), abs=math.radians(1.0))
        assert best.range_m is None  # no laser given
    finally:
        driver.close()
        driver.close()
    assert source.closed and line.closed
    assert line.written[-1] == visca.visca_power(False)


def _video_file(path: Path, n: int) -> Path:
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10, (64, 48))
    assert w.isOpened(), "this OpenCV cannot write MJPG"
    for i in range(n):
        w.write(np.full((48, 64, 3), 8 * i, np.uint8))
    w.release()
    return path


class ViscaCameraOnAux:
    """An EVI-D30 behind the robot's AUX port that reaches any position at once.

    It takes the camera bytes of TTY2 packets (:meth:`receive`), answers each command with an
    ACK and a completion and each inquiry with its position, and hands its buffered answers to
    the AUX line when the driver asks P2OS for them (:meth:`request`, as GETAUX does).
    """

    def __init__(self) -> None:
        self.line = lines.AuxControlLine(self.receive, self.request)
        self.pan_units = self.tilt_units = self.zoom_units = 0
        self._out = bytearray()

    def receive(self, data: bytes) -> None:
        for p in visca.split_visca_stream(data)[0]:
            if p[0] == visca.VISCA_BROADCAST:
                self._out += bytes.fromhex("88010001ff" if p[1] == 0x01 else "883002ff")
            elif p == visca.pan_tilt_inquiry():
                pos = visca.visca_nibbles(self.pan_units) + visca.visca_nibbles(self.tilt_units)
                self._out += b"\x90\x50" + pos + b"\xff"
            elif p == visca.zoom_inquiry():
                self._out += b"\x90\x50" + visca.visca_nibbles(self.zoom_units) + b"\xff"
            else:
                if p[1:4] == b"\x01\x06\x02":  # Pan-tiltDrive AbsolutePosition
                    self.pan_units = visca.visca_from_nibbles(p[6:10])
                    self.tilt_units = visca.visca_from_nibbles(p[10:14])
                elif p[1:4] == b"\x01\x04\x47":  # CAM_Zoom Direct
                    self.zoom_units = visca.visca_from_nibbles(p[4:8], signed=False)
                self._out += bytes.fromhex("9041ff9051ff")

    def request(self, count: int) -> None:
        data, self._out = bytes(self._out[:count]), self._out[count:]
        if data:
            self.line.feed(data)


class SteppedClock:
    """100.0 s, 100.1 s, ... one step per call; the first call waits until :meth:`start`."""

    def __init__(self) -> None:
        self.calls = 0
        self._go = threading.Event()

    def start(self) -> None:
        self._go.set()

    def __call__(self) -> float:
        self._go.wait(10.0)
        self.calls += 1
        return 100.0 + (self.calls - 1) / 10.0


@pytest.mark.timeout(30)
def test_driver_on_a_video_file_stamps_frames_with_the_clock_and_the_pointed_pose(
    tmp_path: Path,
) -> None:
    """Frames of a video file through OpenCV, the control line on the (emulated) AUX port: each
    frame is stamped by the injected clock, and its pan/tilt follow point() as the camera
    reports them."""
    n = 30
    video = _video_file(tmp_path / "cam.avi", n)
    camera, clock = ViscaCameraOnAux(), SteppedClock()
    cfg = ptz.PtzCameraConfig(
        video=str(video), width_px=80, height_px=60, command_interval_s=0.0, queue_size=64
    )
    driver = ptz.PtzCameraDriver.open(cfg, aux=camera.line, clock=clock)
    try:
        pan, tilt = math.radians(28.0), math.radians(-6.0)
        driver.point(pan, tilt, 0.0)  # before the first frame is stamped
        clock.start()
        got: list[CameraFrame] = []
        deadline = time.monotonic() + 10.0
        while len(got) < n and time.monotonic() < deadline:
            got += driver.poll()
            time.sleep(0.02)
        where = (camera.pan_units, camera.tilt_units)  # before close() centres it again
    finally:
        driver.close()
    assert len(got) == n
    assert [f.stamp_s for f in got] == [100.0 + k / 10.0 for k in range(n)]
    assert all(f.optics is driver.camera and f.image.shape == (60, 80, 3) for f in got)
    assert (got[0].pan_rad, got[0].tilt_rad) == (0.0, 0.0)  # centred by the start-up sequence
    pans = [f.pan_rad for f in got]
    step = math.radians(0.5 / 8.8)  # half a pan unit: predicted and reported pans may differ by it
    assert all(b >= a - step for a, b in itertools.pairwise(pans))  # slewing toward it
    # the camera now reports the commanded position (quantised to its units)
    assert where == (visca.visca_pan_deg_to_units(-28.0), visca.visca_tilt_deg_to_units(-6.0))
    reported = units.camera_pan_deg_to_robot(visca.visca_pan_units_to_deg(where[0]))
    # frames right after an inquiry carry the reported pan; between them the controller predicts
    assert any(p == pytest.approx(reported, abs=1e-12) for p in pans)
    assert got[-1].pan_rad == pytest.approx(pan, abs=math.radians(0.5 / 8.8))
    assert got[-1].tilt_rad == pytest.approx(tilt, abs=math.radians(0.5 / 12.0))
    assert driver.controller.bidirectional


def test_open_needs_a_control_line_and_a_camera() -> None:
    from agent.ports import DriverError

    with pytest.raises(DriverError, match="serial_url"):
        ptz.PtzCameraDriver.open(ptz.PtzCameraConfig(video="/dev/video-none-here"))
    sent: list[bytes] = []
    with pytest.raises(DeviceNotFound):
        ptz.PtzCameraDriver.open(
            ptz.PtzCameraConfig(model=ptz.PtzModelName.VCC4, video="/dev/video-none-here"),
            aux=lines.AuxControlLine(sent.append),
        )
    assert sent == []  # nothing was sent to a camera that could not be opened
