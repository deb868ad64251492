"""PTZ control: VISCA and VC-C4 byte vectors, conversions, reply parsing, controller, driver."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.drivers import ptz_camera as ptz
from agent.ports import CameraDriver, DeviceNotFound
from agent.types import Detection, DetectionSet, Pose2

# --- the public vectors ------------------------------------------------------------------------

# Each builder returns the camera bytes of one vector (TTY2 vectors: the wrapped payload).
BUILDERS: dict[str, Callable[[], bytes]] = {
    "address_set_broadcast": ptz.visca_address_set,
    "power_on": lambda: ptz.visca_power(True),
    "power_off": lambda: ptz.visca_power(False),
    "zoom_direct_0x200": lambda: ptz.zoom_direct(0x200),
    "zoom_0": lambda: ptz.zoom_direct(0),
    "pantilt_abs_pan30_tilt_minus5_D30": lambda: ptz.pan_tilt_absolute(
        ptz.visca_pan_deg_to_units(30.0), ptz.visca_tilt_deg_to_units(-5.0), 0x18, 0x14
    ),
    "pantilt_position_inquiry": ptz.pan_tilt_inquiry,
    "TTY2_wrapped_power_on": lambda: ptz.visca_power(True),
    "TTY2_wrapped_pantilt_abs_pan30_tilt_minus5": lambda: ptz.pan_tilt_absolute(264, -60, 0x18, 0x14),
    "pt_abs_0_0": lambda: ptz.pan_tilt_absolute(0, 0, 0x18, 0x14),
    "pt_rel_p88_0": lambda: ptz.pan_tilt_relative(
        ptz.visca_pan_deg_to_units(10.0), 0, 0x18, 0x14
    ),
    "pt_stop": ptz.pan_tilt_stop,
    "zoom_inq": ptz.zoom_inquiry,
    "power_on_via_tty2": lambda: ptz.vcc4_power(True),
    "power_off_via_tty2": lambda: ptz.vcc4_power(False),
    "control_mode_via_tty2": ptz.vcc4_host_control,
    "pantilt_0_0_via_tty2": lambda: ptz.vcc4_pan_tilt(0.0, 0.0),
    "pantilt_minus30_minus10_via_tty2": lambda: ptz.vcc4_pan_tilt(-30.0, -10.0),
    "zoom_1000_via_tty2": lambda: ptz.vcc4_zoom(1000),
    "set_tilt_range_via_tty2": lambda: ptz.vcc4_set_tilt_range(-30.0, 88.0),
    "stop_aria": ptz.vcc4_stop,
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
    line = ptz.AuxControlLine(sent.append)
    line.write(BUILDERS[name]())
    camera_bytes = sent[0]
    if expected[:2] == b"\xfa\xfb":
        assert _p2os_tty2(camera_bytes) == expected
    else:
        assert camera_bytes == expected


def test_tty2_vectors_match_the_p2os_codec_when_present(shared_dir: Path) -> None:
    p2os = pytest.importorskip("agent.drivers.p2os")
    for name, vec in _vectors(shared_dir).items():
        if bytes.fromhex(vec["hex"])[:2] == b"\xfa\xfb":
            assert p2os.command(42, BUILDERS[name]()) == bytes.fromhex(vec["hex"]), name


def test_visca_reply_examples(shared_dir: Path) -> None:
    vecs = _vectors(shared_dir)
    pt = vecs["pantilt_position_inquiry"]["decoded"]
    reply = ptz.parse_visca_reply(bytes.fromhex(pt["example_reply_hex"]))
    assert reply is not None and reply.kind is ptz.ViscaReplyKind.COMPLETION
    pan, tilt = ptz.decode_pan_tilt_position(reply) or (None, None)
    ex = pt["example_reply_decoded"]
    assert (pan, tilt) == (ex["pan_units"], ex["tilt_units"])
    assert ptz.visca_pan_units_to_deg(pan) == pytest.approx(ex["pan_deg_D30"], abs=1e-3)
    assert ptz.visca_tilt_units_to_deg(tilt) == pytest.approx(ex["tilt_deg_D30"], abs=1e-3)
    z = vecs["zoom_inq"]["decoded"]
    zr = ptz.parse_visca_reply(bytes.fromhex(z["example_reply_hex"]))
    assert zr is not None and ptz.decode_zoom_position(zr) == z["decoded_zoom"]
    addr = ptz.parse_visca_reply(bytes.fromhex("883002ff"))
    assert addr is not None and addr.kind is ptz.ViscaReplyKind.ADDRESS and addr.payload == b"\x02"


def test_visca_reply_kinds() -> None:
    ack = ptz.parse_visca_reply(bytes.fromhex("9041ff"))
    done = ptz.parse_visca_reply(bytes.fromhex("9052ff"))
    err = ptz.parse_visca_reply(bytes.fromhex("906141ff"))
    clear = ptz.parse_visca_reply(bytes.fromhex("88010001ff"))
    assert ack == ptz.ViscaReply(ptz.ViscaReplyKind.ACK, 1, 1)
    assert done == ptz.ViscaReply(ptz.ViscaReplyKind.COMPLETION, 1, 2)
    assert err is not None and err.kind is ptz.ViscaReplyKind.ERROR
    assert err.error_name == "NOT_EXECUTABLE" and err.socket == 1
    assert clear is not None and clear.kind is ptz.ViscaReplyKind.IF_CLEAR
    on = ptz.parse_visca_reply(bytes.fromhex("905002ff"))
    assert on is not None and ptz.decode_power(on) is True
    version = ptz.parse_visca_reply(bytes.fromhex("905000010402010002ff"))
    assert version is not None
    assert ptz.decode_version(version) == ptz.ViscaVersion(0x0001, 0x0402, 0x0100, 2)
    for bad in ("", "ff", "9041", "9141ff", "90ff", "907fff"):
        assert ptz.parse_visca_reply(bytes.fromhex(bad)) is None


def test_visca_conversions_and_rulings() -> None:
    assert ptz.visca_pan_deg_to_units(45.0) == 396  # Sony/Player scale, not ARIA's 440
    assert ptz.visca_nibbles(396) == bytes.fromhex("0001080c")
    assert ptz.visca_pan_deg_to_units(150.0) == 880  # clamped at +100 deg
    assert ptz.visca_tilt_deg_to_units(-40.0) == -300
    assert ptz.zoom_direct(2000)[4:8] == ptz.visca_nibbles(1023)
    assert ptz.visca_pan_deg_to_units(170.0, ptz.EVI_D70) == 0x08DB
    assert ptz.visca_tilt_deg_to_units(90.0, ptz.EVI_D70) == 0x04B0
    assert ptz.visca_tilt_deg_to_units(-30.0, ptz.EVI_D70) == -400
    assert ptz.visca_nibbles(-1) == b"\x0f\x0f\x0f\x0f"
    assert ptz.visca_cancel(1) == bytes.fromhex("8121ff")
    assert ptz.pan_tilt_home() == bytes.fromhex("81010604ff")
    assert ptz.visca_if_clear() == bytes.fromhex("88010001ff")
    with pytest.raises(ValueError):
        ptz.pan_tilt_absolute(0, 0, 0x19, 0x14)
    with pytest.raises(ValueError):
        ptz.visca_power(True, address=8)


def test_vcc4_conversions_and_rulings() -> None:
    assert ptz.vcc4_deg_to_units(30.0) == 0x810B  # ARIA rounding (floor would give 810A)
    assert ptz.vcc4_deg_to_units(90.0) == 0x8320
    assert ptz.vcc4_deg_to_units(-30.0) == 0x7EF5
    assert ptz.vcc4_pan_tilt(120.0, 0.0) == ptz.vcc4_pan_tilt(98.0, 0.0)  # clamped
    assert ptz.vcc4_zoom_request() == bytes.fromhex("ff303000b430ef")  # with the EF footer
    assert ptz.vcc4_pan_slew(90.0)[5:-1] == b"320"  # 90 / 0.1125 = 800 = 0x320
    assert ptz.vcc4_units_to_deg(0x810A) == pytest.approx(29.925)
    pt = ptz.parse_vcc4_reply(b"\xfe\x30\x30\x30\x30" + b"810B7FA7" + b"\xef")
    assert pt is not None and pt.ok
    pan, tilt = ptz.decode_vcc4_pan_tilt(pt) or (0.0, 0.0)
    assert pan == pytest.approx(30.0375) and tilt == pytest.approx(-10.0125)
    zoom = ptz.parse_vcc4_reply(b"\xfe\x30\x30\x30\x30" + b"03E8" + b"\xef")
    assert zoom is not None and ptz.decode_vcc4_zoom(zoom) == 1000
    busy = ptz.parse_vcc4_reply(bytes.fromhex("fe30303130ef"))
    assert busy is not None and busy.busy and ptz.decode_vcc4_pan_tilt(busy) is None
    assert ptz.parse_vcc4_reply(bytes.fromhex("fe303030ef")) is None


# --- properties ------------------------------------------------------------------------------


@given(st.floats(-100.0, 100.0))
def test_d30_pan_round_trip(deg: float) -> None:
    back = ptz.visca_pan_units_to_deg(ptz.visca_pan_deg_to_units(deg))
    assert abs(back - deg) <= 0.5 / 8.8 + 1e-9


@given(st.floats(-30.0, 90.0))
def test_d70_tilt_round_trip(deg: float) -> None:
    back = ptz.visca_tilt_units_to_deg(ptz.visca_tilt_deg_to_units(deg, ptz.EVI_D70), ptz.EVI_D70)
    assert abs(back - deg) <= 0.5 * 0.075 + 1e-9


@given(st.floats(-98.0, 98.0))
def test_vcc4_round_trip(deg: float) -> None:
    back = ptz.vcc4_units_to_deg(ptz.vcc4_deg_to_units(deg))
    assert -0.51 * 0.1125 <= back - deg <= 0.5 * 0.1125 + 1e-9


@given(st.integers(-0x8000, 0x7FFF))
def test_nibbles_round_trip(value: int) -> None:
    assert ptz.visca_from_nibbles(ptz.visca_nibbles(value)) == value


@given(st.floats(-math.pi, math.pi), st.booleans())
def test_pan_sign_round_trip(pan: float, inverted: bool) -> None:
    deg = ptz.robot_pan_to_camera_deg(pan, inverted)
    assert ptz.camera_pan_deg_to_robot(deg, inverted) == pytest.approx(pan, abs=1e-12)


@given(st.binary(max_size=64))
def test_reply_parsing_never_raises(data: bytes) -> None:
    ptz.parse_visca_reply(data)
    ptz.parse_vcc4_reply(data)
    packets, rest = ptz.split_visca_stream(data)
    assert len(rest) <= 16
    for p in packets:
        reply = ptz.parse_visca_reply(p)
        if reply is not None:
            ptz.decode_pan_tilt_position(reply)
            ptz.decode_zoom_position(reply)
            ptz.decode_power(reply)
            ptz.decode_version(reply)
    answers, _ = ptz.split_vcc4_stream(data)
    for a in answers:
        r = ptz.parse_vcc4_reply(a)
        if r is not None:
            ptz.decode_vcc4_pan_tilt(r)
            ptz.decode_vcc4_zoom(r)
    ptz.ViscaPtz().feed(data)
    ptz.Vcc4Ptz().feed(data)


@given(st.lists(st.integers(0, 2), min_size=1, max_size=12))
def test_visca_stream_reassembles_split_replies(cuts: list[int]) -> None:
    stream = bytes.fromhex("9041ff" "90500f0d0f080000030cff" "9051ff")
    unit = ptz.ViscaPtz()
    events: list[tuple[str, float]] = []
    pos = 0
    for c in cuts:
        events += unit.feed(stream[pos : pos + c])
        pos += c
    events += unit.feed(stream[pos:])
    pan = [v for k, v in events if k == "pan"]
    assert pan == [pytest.approx(math.radians(520 / 8.8))]  # camera left = robot CCW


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
    ctl = ptz.PtzController(line, ptz.Vcc4Ptz(), command_interval_s=0.3)
    for i in range(40):
        ctl.service(i * 0.1)
    assert line.written[:4] == [
        ptz.vcc4_power(True),
        ptz.vcc4_host_control(),
        ptz.vcc4_init(),
        ptz.vcc4_set_tilt_range(-30.0, 88.0),
    ]
    assert line.written[6:8] == [ptz.vcc4_pan_tilt(0.0, 0.0), ptz.vcc4_zoom(0)]
    assert len(line.written) == 8  # then quiet: nothing changed, unidirectional line
    assert set(line.requested) == {6}


def test_pan_is_ccw_positive_and_converted_once() -> None:
    line = FakeLine()
    ctl = ptz.PtzController(line, ptz.ViscaPtz(), command_interval_s=0.0)
    for i in range(5):
        ctl.service(i * 0.1)
    line.written.clear()
    ctl.set_target(ptz.PtzPose(math.radians(30.0), math.radians(-5.0), 0.0))
    ctl.service(1.0)
    # 30 deg to the robot's left is 30 deg to the camera's left: pan units -264.
    assert line.written == [ptz.pan_tilt_absolute(-264, -60, 0x18, 0x14)]
    for i in range(1, 30):
        ctl.service(1.0 + 0.1 * i)
    assert ctl.pose.pan_rad == pytest.approx(math.radians(30.0))  # predicted by slew rate


def test_reported_pose_enables_inquiries() -> None:
    line = FakeLine()
    ctl = ptz.PtzController(line, ptz.ViscaPtz(), command_interval_s=0.0, inquiry_interval_s=0.5)
    for i in range(6):
        ctl.service(i * 0.1)
    assert not ctl.bidirectional
    line.rx = bytes.fromhex("9041ff9051ff")
    line.written.clear()
    ctl.service(1.0)
    assert ctl.bidirectional
    ctl.service(1.1)
    ctl.service(1.2)  # the next inquiry is not due before 1.5
    assert line.written == [ptz.pan_tilt_inquiry(), ptz.zoom_inquiry()]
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
    ctl = ptz.PtzController(line, ptz.Vcc4Ptz(), command_interval_s=0.3)
    ctl.service(0.0)
    line.rx = bytes.fromhex("fe30303130ef")  # busy
    ctl.service(0.3)
    line.rx = bytes.fromhex("fe30303030ef")  # ok
    ctl.service(0.6)
    assert line.written == [ptz.vcc4_power(True), ptz.vcc4_power(True), ptz.vcc4_host_control()]
    assert ctl.last_error is None


def test_targets_are_clamped_to_the_unit() -> None:
    ctl = ptz.PtzController(FakeLine(), ptz.ViscaPtz())
    ctl.set_target(ptz.PtzPose(math.radians(170.0), math.radians(40.0), 3.0))
    t = ctl.target
    assert (t.pan_rad, t.tilt_rad, t.zoom) == pytest.approx(
        (math.radians(100.0), math.radians(25.0), 1.0)
    )


def test_aux_line_requests_and_feeds() -> None:
    sent: list[bytes] = []
    asked: list[int] = []
    line = ptz.AuxControlLine(sent.append, asked.append)
    line.write(ptz.visca_power(True))
    line.request(500)
    line.feed(b"\x90\x41")
    line.feed(b"\xff")
    assert sent == [ptz.visca_power(True)] and asked == [200]
    assert line.read() == b"\x90\x41\xff" and line.read() == b""


def test_serial_line_loopback_and_missing_port() -> None:
    line = ptz.SerialControlLine("loop://")
    line.write(ptz.visca_power(True))
    deadline = time.monotonic() + 1.0
    got = b""
    while len(got) < 6 and time.monotonic() < deadline:
        got += line.read()
    line.close()
    assert got == ptz.visca_power(True)
    with pytest.raises(DeviceNotFound):
        ptz.SerialControlLine("/dev/does-not-exist-ptz")


def test_missing_video_device_is_a_clear_error() -> None:
    with pytest.raises(DeviceNotFound, match="does not exist"):
        ptz.FrameSource("/dev/video-none-here")
    assert ptz.parse_video_source("2") == 2
    assert ptz.parse_video_source("rtsp://cam/stream") == "rtsp://cam/stream"


# --- aiming ----------------------------------------------------------------------------------


def test_tracking_converges_and_sweep_is_bounded() -> None:
    cfg = ptz.AimConfig()
    pan = 0.0
    for _ in range(20):
        pan = ptz.tracking_pan(pan, 1.0, cfg)
    assert abs(pan - 1.0) <= cfg.deadband_rad
    sweep = [ptz.sweep_pan(t, cfg) for t in np.linspace(0.0, 16.0, 401)]
    assert max(sweep) == pytest.approx(cfg.sweep_amplitude_rad)
    assert min(sweep) == pytest.approx(-cfg.sweep_amplitude_rad)
    assert ptz.sweep_pan(2.0, cfg) == pytest.approx(cfg.sweep_amplitude_rad)
    assert ptz.aim_pan(10.0, 0.0, (9.5, 0.5), cfg) == pytest.approx(0.35)
    assert ptz.aim_pan(20.0, 0.0, (9.5, 0.5), cfg) == ptz.sweep_pan(20.0, cfg)
    dset = DetectionSet(0.0, (Detection(0.2, None, 0.3), Detection(-0.4, 2.0, 0.9)))
    assert ptz.best_detection_bearing(dset, 0.5) == -0.4
    assert ptz.best_detection_bearing(dset, 0.95) is None


# --- the driver end to end ------------------------------------------------------------------


class RenderedFrames:
    """Frames of a fixed rendered scene at ~50 Hz."""

    def __init__(self, image: np.ndarray) -> None:
        self.image = image
        self.closed = False

    def read(self) -> np.ndarray | None:
        time.sleep(0.02)
        return self.image

    def close(self) -> None:
        self.closed = True


def test_driver_detects_in_rendered_frames_and_tracks() -> None:
    from agent.maps.loader import load_map
    from sim_agent.world.camera_render import MarkerPanel, RenderedRobot, render_view

    grid = load_map("corridor")
    cam = Pose2(1.5, 7.0, 0.0)
    evader = RenderedRobot(Pose2(5.0, 7.3, 0.0), marker=MarkerPanel())
    image = render_view(grid, cam, math.radians(48.8), 320, 240, [evader])
    line, frames = FakeLine(), RenderedFrames(image)
    cfg = ptz.PtzCameraConfig(command_interval_s=0.05)
    driver = ptz.PtzCameraDriver(cfg, line, frames)
    try:
        assert isinstance(driver, CameraDriver)
        driver.track()
        deadline = time.monotonic() + 3.0
        sets: list[DetectionSet] = []
        while time.monotonic() < deadline and len(sets) < 5:
            sets += driver.poll()
            time.sleep(0.05)
        assert sets and driver.fault is None
        best = sets[0].detections[0]
        assert best.bearing_rad == pytest.approx(math.atan2(0.3, 3.5), abs=math.radians(1.0))
        assert best.range_m is None  # no laser given
        assert driver.controller.target.pan_rad > 0.0  # turning toward the evader (left)
    finally:
        driver.close()
        driver.close()
    assert frames.closed and line.closed
    assert line.written[-1] == ptz.visca_power(False)


def test_open_needs_a_control_line_and_a_camera() -> None:
    from agent.ports import DriverError

    with pytest.raises(DriverError, match="serial_url"):
        ptz.PtzCameraDriver.open(ptz.PtzCameraConfig(video="/dev/video-none-here"))
    sent: list[bytes] = []
    with pytest.raises(DeviceNotFound):
        ptz.PtzCameraDriver.open(
            ptz.PtzCameraConfig(model=ptz.PtzModelName.VCC4, video="/dev/video-none-here"),
            aux=ptz.AuxControlLine(sent.append),
        )
    assert sent == []  # nothing was sent to a camera that could not be opened
