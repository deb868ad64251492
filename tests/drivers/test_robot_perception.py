"""The robot-mode perception path: real drivers on their emulators, the runner, the core.

Before the perception stage existed, the camera driver ran the marker detector itself and on
a robot was never handed a laser scan, so every real detection had no range, and the core
took a confident sighting without range for a miss. Here the PTZ driver reads a video (an
image sequence of a rendered scene: the evader 2.5 m ahead), the SICK LMS driver talks to its
byte-exact emulator, and the runner pairs each frame with the tick's scan.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from agent.clock import MonotonicClock
from agent.config import load_config
from agent.core.state import build_context, initial_state
from agent.maps.grid import OCCUPIED, OccupancyGrid
from agent.protocol.messages import EvaderReport, Message
from agent.robot import open_camera, open_laser
from agent.runtime import AgentRunner
from agent.types import LaserScan, Odometry, Pose2, RobotId, Role
from sim_agent.world.camera_render import MarkerPanel, RenderedRobot, render_frame, simulate_scan

ME = RobotId(Role.PURSUER, 1)
ROBOT = Pose2(1.5, 5.0, 0.0)
EVADER = RenderedRobot(Pose2(4.0, 5.0, 0.3), marker=MarkerPanel())


def room() -> OccupancyGrid:
    res = 0.05
    data = np.zeros((200, 280), dtype=np.int8)
    data[[0, -1], :] = OCCUPIED
    data[:, [0, -1]] = OCCUPIED
    return OccupancyGrid(data, res, 0.0, 0.0, name="room")


class ScanOfTheScene:
    """What the LMS emulator needs of a robot: this scene's laser scan (180°, 1°)."""

    name = "pursuer/1"

    def __init__(self, grid: OccupancyGrid) -> None:
        self._scan = simulate_scan(grid, ROBOT, [EVADER], n_beams=181, sigma_m=0.0)

    def latest_scan(self) -> LaserScan | None:
        return self._scan


class StandingBase:
    """A base that stands at ROBOT (odometry with ground truth), as a parked Pioneer."""

    fault = None

    def command_velocity(self, v_mps: float, w_radps: float) -> None:
        return None

    def stop(self) -> None:
        return None

    def poll(self) -> list[Odometry]:
        return [Odometry(time.monotonic(), Pose2(0.0, 0.0, 0.0), 0.0, 0.0, truth=ROBOT)]

    def close(self) -> None:
        return None


class QuietBus:
    def __init__(self) -> None:
        self.sent: list[Message] = []

    def publish(self, msg: Message) -> None:
        self.sent.append(msg)

    def drain(self):  # type: ignore[no-untyped-def]
        from agent.ports import Inbox

        return Inbox()

    def close(self) -> None:
        return None


class FakeAux:
    """The AUX half of a P2OS connection (the camera's control bytes go nowhere)."""

    def send_aux(self, data: bytes, aux: int = 1) -> bool:
        return True

    def request_aux(self, count: int, aux: int = 1) -> bool:
        return True

    def on_aux(self, handler, aux: int = 1):  # type: ignore[no-untyped-def]
        return lambda: None


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_real_camera_and_sick_drivers_give_detections_with_laser_range(tmp_path: Path) -> None:
    from sim_agent.emulators.sick_lms import SickLmsEmulator

    grid = room()
    frame = render_frame(grid, ROBOT, math.radians(48.8), 320, 240, [EVADER], camera_height_m=0.45)
    for i in range(300):
        assert cv2.imwrite(str(tmp_path / f"frame_{i:03d}.png"), frame.image)
    emu = SickLmsEmulator(ScanOfTheScene(grid), baud=9600, speedup=20.0)  # type: ignore[arg-type]
    emu.start_tcp()
    text = (
        f"[laser]\nport = '{emu.url}'\nbaud = 38400\nfov_deg = 180\nresolution_deg = 1.0\nunits = 'mm'\n"
        f"[camera]\nvideo = '{tmp_path / 'frame_%03d.png'}'\nmodel = 'evi-d30'\ncontrol = 'aux'\n"
        "width_px = 320\nheight_px = 240\nhfov_deg = 48.8\n"
    )
    (tmp_path / "robot.toml").write_text(text)
    cfg = load_config(tmp_path / "robot.toml", game={"map": "corridor"})
    laser = open_laser(cfg, FakeAux())  # type: ignore[arg-type]
    assert laser is not None
    laser.wait_ready(30.0)  # type: ignore[attr-defined]
    camera = open_camera(cfg, FakeAux())  # a video file plays as fast as it is read: open it now
    assert camera is not None
    ctx = build_context(ME, cfg, grid, ROBOT, "truth")
    bus = QuietBus()
    clock = MonotonicClock()
    runner = AgentRunner(initial_state(ctx), StandingBase(), laser, camera, bus, clock=clock)  # type: ignore[arg-type]
    try:
        deadline = time.monotonic() + 30.0
        sightings: list[EvaderReport] = []
        while len(sightings) < 3 and time.monotonic() < deadline:
            runner.tick(clock.now())
            sightings += [m for m in bus.sent if isinstance(m, EvaderReport) and m.position is not None]
            bus.sent.clear()
            time.sleep(0.05)
    finally:
        runner.close()
        emu.stop()
    assert sightings, "no detection with a laser range from the real drivers"
    for r in sightings:
        assert math.dist(r.position, (4.0, 5.0)) < 0.35  # type: ignore[arg-type]
