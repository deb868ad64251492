"""Whole multi-process games through the real drivers and the hardware emulators."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # multi-process games in real time

# Real time: these games run five processes with camera rendering and hardware emulators, and
# at a faster speed a loaded 2-core CI machine falls behind the robots' control loops.
# Ground-truth poses: these games test the drivers and emulators end to end. SLAM through
# the drivers in real time is exercised by the robot-mode test; in these five-process games
# it sometimes ends in a stand-off 4 m from the evader (see the issue 7 note).
CLI = [sys.executable, "-m", "agent.cli", "--sim", "--seed", "1", "--speed", "1", "--localization", "truth"]


def play(tmp_path: Path, *flags: str) -> dict[str, object]:
    out = tmp_path / "r.json"
    proc = subprocess.run(
        [*CLI, *flags, "--result-json", str(out)],
        capture_output=True,
        text=True,
        timeout=400,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.returncode == 0, proc.stdout[-1500:] + proc.stderr[-3000:]
    return json.loads(out.read_text())  # type: ignore[no-any-return]


@pytest.mark.timeout(420)
def test_game_through_p2os_driver_mobilesim_laser_and_camera_detection(tmp_path: Path) -> None:
    """--base p2os --laser mobilesim --detector camera: P2OS driver on emulated robots, MobileSim
    laser packets, evader seen in rendered images by the marker detector; ends in capture."""
    r = play(tmp_path, "--base", "p2os", "--laser", "mobilesim", "--detector", "camera")
    assert r["captured"] is True
    assert r["robot_robot_collisions"] == 0, r["robot_robot_contacts"]


@pytest.mark.timeout(420)
def test_game_through_the_sick_driver(tmp_path: Path) -> None:
    """--laser sick: every robot's laser through the SICK LMS driver and emulator; capture."""
    r = play(tmp_path, "--laser", "sick")
    assert r["captured"] is True
    assert r["robot_robot_collisions"] == 0, r["robot_robot_contacts"]
