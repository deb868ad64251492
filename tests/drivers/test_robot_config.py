"""The robot's [laser] and [camera] config tables: parsing into the SICK LMS and PTZ camera
driver configs, command-line overrides, errors that name the key, the shipped robot config, and
drivers opened from a config file (SICK LMS against its emulator, the camera on a video file)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from agent import robot
from agent.cli import main
from agent.config import (
    LMS_BAUDS,
    LMS_UNITS,
    LMS_VARIANTS,
    PTZ_MODELS,
    ConfigError,
    LaserConfig,
    load_config,
)
from agent.drivers.ptz_camera import PtzCameraConfig, PtzModelName
from agent.drivers.ptz_lines import SerialControlLine
from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver
from agent.robot import (
    open_camera,
    open_laser,
    ptz_camera_config,
    sick_lms_config,
    with_driver_flags,
)
from agent.types import CameraFrame, LaserScan, Pose2
from agent.wire import sick_lms
from agent.wire.sick_lms import Units, Variant

REPO = Path(__file__).resolve().parents[2]

LASER = """
[laser]
port = "socket://127.0.0.1:9"
baud = 500000
fov_deg = 100
resolution_deg = 0.25
units = "cm"
mount_x_m = 0.16
mount_y_m = -0.02
mount_theta_deg = 90
"""

CAMERA = """
[camera]
video = "/dev/video7"
model = "vc-c4"
control = "/dev/ttyUSB1"
width_px = 640
height_px = 480
hfov_deg = 50
inverted_mount = true
command_interval_s = 0.5
max_range_m = 6
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


class FakeRobot:
    """What the LMS emulator needs of a robot: a fixed 1° full-circle scan of 2 m."""

    name = "pursuer/1"

    def __init__(self) -> None:
        self._scan = LaserScan(0.0, -math.pi, math.radians(1.0), np.full(360, 2.0), 8.0)

    def latest_scan(self) -> LaserScan | None:
        return self._scan


class FakeConnection:
    """The AUX half of a P2osConnection: records what the camera sends on which port."""

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.requests: list[tuple[int, int]] = []
        self.handlers: dict[int, Callable[[bytes], None]] = {}

    def send_aux(self, data: bytes, aux: int = 1) -> bool:
        self.sent.append((aux, bytes(data)))
        return True

    def request_aux(self, count: int, aux: int = 1) -> bool:
        self.requests.append((aux, count))
        return True

    def on_aux(self, handler: Callable[[bytes], None], aux: int = 1) -> Callable[[], None]:
        self.handlers[aux] = handler
        return lambda: None


def test_laser_table_becomes_the_sick_lms_config_with_its_mount(tmp_path: Path) -> None:
    """Port, baud, variant, units and the mount pose (m, degrees → radians) reach the driver."""
    cfg = load_config(write(tmp_path, LASER))
    assert sick_lms_config(cfg.laser) == SickLmsConfig(
        port="socket://127.0.0.1:9",
        baud=500000,
        fov_deg=100,
        resolution_deg=0.25,
        units=Units.CM,
        mount=Pose2(0.16, -0.02, math.pi / 2),
    )


def test_camera_table_becomes_the_ptz_camera_config(tmp_path: Path) -> None:
    """Model, control line, video source, frame size, field of view and mounting reach the driver."""
    cfg = load_config(write(tmp_path, CAMERA))
    assert ptz_camera_config(cfg.camera) == PtzCameraConfig(
        model=PtzModelName.VCC4,
        video="/dev/video7",
        width_px=640,
        height_px=480,
        hfov_wide_deg=50.0,
        serial_url="/dev/ttyUSB1",
        inverted_mount=True,
        command_interval_s=0.5,
    )
    # a device index may be written as an integer; "aux"/"aux2" mean no host port
    cfg = load_config(write(tmp_path, "[camera]\nvideo = 2\ncontrol = 'aux2'\n"))
    pc = ptz_camera_config(cfg.camera)
    assert (pc.video, pc.serial_url, pc.model, pc.hfov_wide_deg) == (2, None, PtzModelName.EVI_D30, None)
    assert robot.aux_port(cfg.camera) == 2


def test_without_tables_there_is_no_laser_or_camera() -> None:
    """Defaults: the robot has neither until the file or the command line names one."""
    cfg = load_config(None)
    assert cfg.laser.port is None and cfg.camera.video is None
    conn = FakeConnection()
    assert open_laser(cfg, conn) is None  # type: ignore[arg-type]
    assert open_camera(cfg, conn) is None  # type: ignore[arg-type]
    assert not conn.handlers


def test_command_line_overrides_only_the_port_and_the_video(tmp_path: Path) -> None:
    """--laser replaces laser.port and --camera camera.video; every other key stays the file's."""
    cfg = load_config(write(tmp_path, LASER + CAMERA))
    over = with_driver_flags(cfg, laser="/dev/ttyS3", camera="0")
    assert over.laser.port == "/dev/ttyS3" and over.camera.video == 0
    assert sick_lms_config(over.laser).mount == Pose2(0.16, -0.02, math.pi / 2)
    assert sick_lms_config(over.laser).baud == 500000
    assert ptz_camera_config(over.camera).serial_url == "/dev/ttyUSB1"
    assert with_driver_flags(cfg, camera="rtsp://10.0.0.5/cam").camera.video == "rtsp://10.0.0.5/cam"
    assert with_driver_flags(cfg) == cfg  # no flags: the file's devices
    assert with_driver_flags(cfg, laser="", camera="") == cfg
    gone = with_driver_flags(cfg, laser="none", camera="none")  # e.g. this robot's file on MobileSim
    assert gone.laser.port is None and gone.camera.video is None
    assert gone.laser.baud == 500000 and gone.camera.model == "vc-c4"
    conn = FakeConnection()
    assert open_laser(gone, conn) is None and open_camera(gone, conn) is None  # type: ignore[arg-type]
    # without a [laser] table: an LMS200 at 38400 baud, 180°/0.5°, mm, no mount offset
    bare = with_driver_flags(load_config(None), laser="/dev/sicklms0")
    assert bare.laser == LaserConfig(port="/dev/sicklms0")


def test_laser_mobilesim_keeps_its_meaning(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--laser mobilesim (or port = "mobilesim") is MobileSim's laser over the P2OS link, even
    when the file names a SICK port; a SICK driver is never built from it."""
    made: list[object] = []

    def fake_mobilesim_laser(conn: object) -> str:
        made.append(conn)
        return "mobilesim-laser"

    monkeypatch.setattr(robot, "MobileSimLaser", fake_mobilesim_laser)
    conn = FakeConnection()
    cfg = with_driver_flags(load_config(write(tmp_path, LASER)), laser="mobilesim")
    assert open_laser(cfg, conn) == "mobilesim-laser"  # type: ignore[arg-type]
    cfg = load_config(write(tmp_path, "[laser]\nport = 'mobilesim'\n"))
    assert open_laser(cfg, conn) == "mobilesim-laser"  # type: ignore[arg-type]
    assert made == [conn, conn]
    with pytest.raises(ConfigError, match=r"laser\.port"):
        sick_lms_config(cfg.laser)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[laser]\nbaud = 115200\n", r"laser\.baud = 115200 .*38400.*500000"),
        ("[laser]\nbaud = '38400'\n", r"laser\.baud: expected int"),
        ("[laser]\nfov_deg = 90\n", r"laser\.fov_deg"),
        ("[laser]\nfov_deg = 180.0\n", r"laser\.fov_deg: expected int"),
        ("[laser]\nresolution_deg = 0.25\n", r"laser\.resolution_deg = 0\.25 .* 180 degrees"),
        ("[laser]\nfov_deg = 100\nresolution_deg = 0.3\n", r"laser\.resolution_deg"),
        ("[laser]\nunits = 'm'\n", r"laser\.units"),
        ("[laser]\nmount_x_m = 160\n", r"laser\.mount_x_m"),  # millimetres by mistake
        ("[laser]\nmount_theta_deg = 270\n", r"laser\.mount_theta_deg"),
        ("[laser]\nport = ''\n", r"laser\.port"),
        ("[laser]\nmount_x = 0.1\n", r"laser: unknown key 'mount_x'"),
        ("[camera]\nvideo = -1\n", r"camera\.video"),
        ("[camera]\nvideo = 1.5\n", r"camera\.video: expected str or int"),
        ("[camera]\nmodel = 'evi-d100'\n", r"camera\.model = 'evi-d100': one of evi-d30"),
        ("[camera]\ncontrol = 'aux3'\n", r"camera\.control"),
        ("[camera]\ncontrol = ''\n", r"camera\.control"),
        ("[camera]\nwidth_px = 0\n", r"camera\.width_px"),
        ("[camera]\nhfov_deg = 180\n", r"camera\.hfov_deg"),
        ("[camera]\ninverted_mount = 'yes'\n", r"camera\.inverted_mount: expected bool"),
        ("[camera]\ncommand_interval_s = 0\n", r"camera\.command_interval_s"),
        ("[lidar]\nport = '/dev/ttyS0'\n", r"unknown config section.*lidar"),
    ],
)
def test_bad_values_are_config_errors_naming_the_key(tmp_path: Path, text: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        load_config(write(tmp_path, text))


def test_bad_command_line_device_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match=r"laser\.port"):
        with_driver_flags(load_config(None), laser="   ")


def test_robot_mode_refuses_a_bad_laser_table_before_touching_hardware(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """pe-agent exits 2 and names the key; the base port (missing here) is never opened."""
    p = write(tmp_path, "[laser]\nport = '/dev/sicklms0'\nbaud = 57600\n")
    argv = [
        "--config",
        str(p),
        "--role",
        "pursuer",
        "--id",
        "1",
        "--base",
        str(tmp_path / "ttyNONE"),
        "--laser",
        "mobilesim",
        "--no-multicast-scouting",
    ]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "laser.baud" in err and "ttyNONE" not in err


def test_shipped_robot_config_loads_and_builds_the_drivers() -> None:
    """deploy/pursuer1.toml: an LMS200 on RS-232 at 38400 baud, 180°/0.5°, mounted forward of
    the centre; a PTZ camera; both driver configs build from it."""
    cfg = load_config(REPO / "deploy" / "pursuer1.toml")
    lms = sick_lms_config(cfg.laser)
    assert (lms.baud, lms.variant, lms.units) == (38400, Variant(180, 50), Units.MM)
    assert 0.0 < lms.mount.x_m < 0.3 and abs(lms.mount.y_m) < 0.1
    cam = ptz_camera_config(cfg.camera)
    assert cam.model in tuple(PtzModelName) and cam.video is not None
    assert robot.aux_port(cfg.camera) == 1 and cam.serial_url is None


def test_config_choices_match_what_the_drivers_accept() -> None:
    """The config's lists of bauds, variants, units and models are the drivers' own."""
    assert sorted(LMS_BAUDS) == sorted(sick_lms.BAUD_MODES)
    assert {(f, round(r * 100)) for f, r in LMS_VARIANTS} == set(sick_lms._VARIANTS)
    assert set(LMS_UNITS) == {u.name.lower() for u in Units}
    assert set(PTZ_MODELS) == {m.value for m in PtzModelName}
    for f, r in LMS_VARIANTS:
        SickLmsConfig(port="loop://", fov_deg=f, resolution_deg=r)
    for baud in LMS_BAUDS:
        SickLmsConfig(port="loop://", baud=baud)


@pytest.mark.timeout(60)
def test_sick_lms_opened_from_the_config_streams_scans_with_the_configured_mount(tmp_path: Path) -> None:
    """[laser] from a file, port from the command line: the driver sets the variant and units
    on the (emulated) LMS and its scans carry the mount pose of the file."""
    from sim_agent.emulators.sick_lms import SickLmsEmulator

    text = LASER.replace("baud = 500000", "baud = 38400").replace("fov_deg = 100", "fov_deg = 180")
    text = text.replace("resolution_deg = 0.25", "resolution_deg = 1.0")
    emu = SickLmsEmulator(FakeRobot(), baud=9600, speedup=20.0)  # type: ignore[arg-type]
    emu.start_tcp()
    laser = None
    try:
        cfg = with_driver_flags(load_config(write(tmp_path, text)), laser=emu.url)
        laser = open_laser(cfg, FakeConnection())  # type: ignore[arg-type]
        assert isinstance(laser, SickLmsDriver)
        laser.wait_ready(30.0)
        assert (emu.baud, emu.variant, emu.units) == (38400, Variant(180, 100), Units.CM)
        deadline = time.monotonic() + 10.0
        scans: list[LaserScan] = []
        while not scans and time.monotonic() < deadline:
            scans = laser.poll()
            time.sleep(0.02)
        assert scans, "no scan from the emulated LMS"
        assert scans[-1].mount == Pose2(0.16, -0.02, math.pi / 2)
        assert len(scans[-1].ranges_m) == 181
    finally:
        if laser is not None:
            laser.close()
        emu.stop()


def _video_file(path: Path, n: int = 4) -> Path:
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 10, (64, 48))
    assert w.isOpened(), "this OpenCV cannot write MJPG"
    for i in range(n):
        w.write(np.full((48, 64, 3), 40 * i, np.uint8))
    w.release()
    return path


@pytest.mark.timeout(30)
def test_ptz_camera_opened_from_the_config_on_an_aux_port(tmp_path: Path) -> None:
    """[camera] from a file: frames from the video source at the configured size, with the
    field of view of the file, and the model's control bytes on the AUX port the file names."""
    video = _video_file(tmp_path / "cam.avi")
    text = (
        f"[camera]\nvideo = '{video}'\nmodel = 'vc-c4'\ncontrol = 'aux2'\n"
        "width_px = 160\nheight_px = 120\nhfov_deg = 50.0\ncommand_interval_s = 0.05\n"
    )
    conn = FakeConnection()
    cam = open_camera(load_config(write(tmp_path, text)), conn)  # type: ignore[arg-type]
    try:
        assert cam is not None
        assert list(conn.handlers) == [2]
        assert (cam.camera.width_px, cam.camera.height_px) == (160, 120)  # type: ignore[attr-defined]
        assert cam.camera.hfov_wide_rad == pytest.approx(math.radians(50.0))  # type: ignore[attr-defined]
        deadline = time.monotonic() + 10.0
        while not conn.sent and time.monotonic() < deadline:
            time.sleep(0.02)
        assert conn.sent, "no control bytes sent"
        assert {aux for aux, _ in conn.sent} == {2}
        assert conn.sent[0][1][:3] == b"\xff\x30\x30"  # a VC-C4 frame, not VISCA
        frames: list[CameraFrame] = []
        while not frames and time.monotonic() < deadline:
            frames = cam.poll()  # type: ignore[assignment]
            time.sleep(0.02)
        assert frames, "no frame from the video file"
        f = frames[0]
        assert isinstance(f, CameraFrame) and f.image.shape == (120, 160, 3)
        assert f.optics == cam.camera  # type: ignore[attr-defined]
        assert (f.pan_rad, f.tilt_rad, f.zoom) == (0.0, 0.0, 0.0)  # centred at start-up
    finally:
        if cam is not None:
            cam.close()


@pytest.mark.timeout(30)
def test_ptz_camera_control_on_a_host_serial_port(tmp_path: Path) -> None:
    """control = a pyserial URL: the camera's line is that port, the robot's AUX port is unused."""
    video = _video_file(tmp_path / "cam.avi")
    text = f"[camera]\nvideo = '{video}'\ncontrol = 'loop://'\n"
    conn = FakeConnection()
    cam = open_camera(load_config(write(tmp_path, text)), conn)  # type: ignore[arg-type]
    try:
        assert cam is not None
        assert isinstance(cam._line, SerialControlLine)  # type: ignore[attr-defined]
        assert not conn.handlers and not conn.sent
    finally:
        if cam is not None:
            cam.close()


@pytest.mark.parametrize(
    ("table", "flags", "refused"),
    [
        ("", [], True),  # SLAM (the default) with no laser anywhere
        ("", ["--laser", "none"], True),
        ("[laser]\nport = '/dev/sicklms0'\n", ["--laser", "none"], True),
        ("[laser]\nport = '/dev/sicklms0'\n", [], False),  # the laser named only in the file
        ("", ["--localization", "odometry"], False),
    ],
)
def test_slam_needs_a_laser_from_the_file_or_the_command_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], table: str, flags: list[str], refused: bool
) -> None:
    """Robot mode refuses SLAM without a laser before touching hardware; a laser named in the
    config file alone is enough (the systemd unit passes no --laser). A missing base port is
    the error otherwise, so no device is ever opened here."""
    p = write(tmp_path, table)
    argv = ["--config", str(p), "--role", "pursuer", "--id", "1", "--base", str(tmp_path / "ttyNONE"), *flags]
    assert main([*argv, "--no-multicast-scouting"]) == 2
    err = capsys.readouterr().err
    assert ("needs a laser" in err) == refused
    assert ("ttyNONE" in err) == (not refused)
