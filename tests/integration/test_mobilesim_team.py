"""The whole team on MobileSim (issue 19): SIM_SET_POSE, several robots in one emulated world on
consecutive ports, the stand-in camera, start poses from the prior map, and a whole three-robot
game through ``pe-agent team`` against the emulator in MobileSim's dialect, one process per agent.
Loopback only, multicast scouting off, every wait bounded."""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from agent.config import load_config, with_overrides
from agent.drivers.mobilesim_camera import (
    LaserTap,
    MobileSimCamera,
    StandInCameraConfig,
    TruthFeed,
    decode_truth,
    detect,
    encode_truth,
)
from agent.drivers.p2os import MobileSimLaser, P2osBase, sim_set_pose_packet
from agent.errors import DriverError
from agent.maps.grid import NamedPose
from agent.robot import start_pose, truth_key
from agent.tools import team
from agent.types import DetectionSet, LaserScan, Pose2, RobotId, Role
from agent.wire.mobilesim import decode_sim_laser
from agent.wire.p2os import PacketType

REPO = Path(__file__).resolve().parents[2]
P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)

ROOM = """2D-Map
LineMinPos: 0 0
LineMaxPos: 8000 5000
NumLines: 5
Cairn: RobotHome 1000 1500 0 "" ICON "pursuer1"
Cairn: RobotHome 1000 3500 0 "" ICON "pursuer2"
LINES
0 0 8000 0
8000 0 8000 5000
8000 5000 0 5000
0 5000 0 0
4000 0 4000 3400
DATA
"""
"""An 8 x 5 m room split by a wall with a 1.6 m gap: the pursuers' homes on one side, the evader
seeded far from them (behind the wall), so a game is short but starts out of sight."""


@pytest.fixture
def room(tmp_path: Path) -> Path:
    path = tmp_path / "room.map"
    path.write_text(ROOM)
    return path


def _wait(cond: Any, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return bool(cond())


# -- SIM_SET_POSE --------------------------------------------------------------------------------


def test_sim_set_pose_bytes_match_the_observed_packet(shared_dir: Path) -> None:
    """The protocol note's wire capture (there is no SIM_SET_POSE entry in vectors_public.json)."""
    vectors = json.loads((shared_dir / "protocols" / "vectors_public.json").read_text())["vectors"]
    assert not [v for v in vectors if v.get("decoded", {}).get("command_number") == 224]
    note = (shared_dir / "protocols" / "mobilesim.md").read_text()
    m = re.search(r"SIM_SET_POSE 1000,-3000,45\s+((?:[0-9A-F]{2} )+[0-9A-F]{2})", note)
    assert m is not None
    observed = bytes.fromhex(m.group(1))
    assert sim_set_pose_packet(Pose2(1.0, -3.0, math.radians(45.0))) == observed
    # the heading goes out normalised, in whole degrees
    assert sim_set_pose_packet(Pose2(1.0, -3.0, math.radians(45.0 + 360.0))) == observed


# -- several robots in one emulated world ---------------------------------------------------------


def test_emulated_robots_start_1_m_apart_see_each_other_and_teleport(room: Path) -> None:
    """Three robots on three ports: MobileSim's start (1 m apart from the first home), each in the
    others' lasers; SIM_SET_POSE moves the true pose (SIMSTAT), leaves odometry alone and flags the
    next extended laser packet "moved"."""
    from sim_agent.emulate import Emulation, PortSpec, emulated_team

    robots = emulated_team(3)
    assert robots == [P1, P2, E0]
    emu = Emulation(str(room), robots, 0)
    starts = [emu.start_poses[r] for r in robots]
    assert starts[0] == Pose2(1.0, 1.5, 0.0)
    assert [round(a.distance_to(b), 3) for a, b in itertools.pairwise(starts)] == [1.0, 1.0]
    # pursuer 2 stands 1 m to pursuer 1's left: its laser's +90 deg beam hits the body at ~1 m - r
    scan = emu.world.scan(P1)
    beam = int(np.argmin(np.abs(scan.bearings_rad - math.pi / 2)))
    assert scan.ranges_m[beam] == pytest.approx(1.0 - emu.config.robot.radius_m, abs=0.05)
    urls = [emu.serve_p2os(PortSpec("tcp"), r) for r in robots]
    assert len(set(urls)) == 3
    emu.run()
    flags: list[int] = []
    try:
        with P2osBase.open(urls[2], sim_truth=True) as base:
            laser = MobileSimLaser(base.connection, extended=True)
            base.connection.subscribe(
                (PacketType.SIM_LASER_EXT,),
                lambda payload, _t: flags.append(decode_sim_laser(payload).flags or 0),
            )
            assert _wait(lambda: base.truth() is not None and flags)
            odo_before = base.poll()[-1].pose
            target = Pose2(6.5, 2.0, math.radians(90.0))
            n_before = len(flags)
            assert base.sim_set_pose(target)
            assert _wait(lambda: (t := base.truth()) is not None and t.distance_to(target) < 0.01)
            assert _wait(lambda: len(flags) > n_before + 12)
            truth = base.truth()
            assert truth is not None and truth.theta_rad == pytest.approx(math.pi / 2, abs=0.01)
            assert base.poll()[-1].pose.distance_to(odo_before) < 0.01  # odometry unchanged
            assert sum(flags[n_before:]) == 1  # one packet says "moved", then none
            laser.close()
        with emu.lock:
            assert emu.world.robots[E0].pose.distance_to(target) < 0.01
            assert emu.world.robots[P1].pose == starts[0]
    finally:
        emu.stop()


def test_emulate_serves_robots_on_consecutive_ports_and_rejects_sick_with_several() -> None:
    from sim_agent import emulate

    with pytest.raises(SystemExit) as e:
        emulate.main(["--robots", "3", "--sick", "tcp:0"])
    assert e.value.code == 2
    base = _consecutive_free_ports(3)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_agent.emulate",
            "--robots",
            "3",
            "--p2os",
            f"tcp:{base}",
            "--max-time",
            "30",
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "serving" in line:
                break
        text = "".join(lines)
        for i, rid in enumerate(("pursuer/1", "pursuer/2", "evader/0")):
            assert f"P2OS robot {rid} on corridor" in text and f"socket://127.0.0.1:{base + i}" in text
        assert "pe-agent team --mobilesim" in text
    finally:
        proc.terminate()
        proc.wait(timeout=10)


# -- the stand-in camera -------------------------------------------------------------------------


def _scan(ranges_m: float | np.ndarray, n: int = 181) -> LaserScan:
    r = np.broadcast_to(np.asarray(ranges_m, dtype=np.float64), (n,)).copy()
    return LaserScan(0.0, -math.pi / 2, math.pi / (n - 1), r, 8.0)


CAM = StandInCameraConfig(sigma_bearing_rad=0.0, sigma_range_m=0.0)


def test_stand_in_sees_the_evader_in_view_with_noise_in_the_robot_frame() -> None:
    own = Pose2(1.0, 1.0, math.pi / 2)
    evader = Pose2(1.0, 4.0, 0.0)  # 3 m straight ahead
    rng = np.random.default_rng(0)
    (d,) = detect(own, evader, 0.0, _scan(8.0), CAM, rng)
    assert d.bearing_rad == pytest.approx(0.0, abs=1e-9) and d.range_m == pytest.approx(3.0)
    noisy = StandInCameraConfig(seed=1)
    got = [detect(own, evader, 0.0, _scan(8.0), noisy, np.random.default_rng(k))[0] for k in range(200)]
    assert np.std([g.bearing_rad for g in got]) == pytest.approx(noisy.sigma_bearing_rad, rel=0.25)
    assert np.mean([g.range_m or 0.0 for g in got]) == pytest.approx(3.0, abs=0.02)
    # the evader's own body in the laser (its front at d - r) does not hide it
    assert detect(own, evader, 0.0, _scan(3.0 - 0.26), CAM, rng)


def test_stand_in_misses_outside_the_field_of_view_the_range_and_behind_a_nearer_return() -> None:
    own, rng = Pose2(0.0, 0.0, 0.0), np.random.default_rng(0)
    ahead = Pose2(3.0, 0.0, 0.0)
    assert detect(own, ahead, math.radians(40.0), _scan(8.0), CAM, rng) == ()  # panned away (60 deg fov)
    assert detect(own, ahead, math.radians(25.0), _scan(8.0), CAM, rng)  # still inside the half-angle
    assert detect(own, Pose2(9.0, 0.0, 0.0), 0.0, _scan(8.0), CAM, rng) == ()  # beyond 8 m
    wall = np.full(181, 8.0)
    wall[85:96] = 1.5  # something 1.5 m ahead, across the evader's bearing
    assert detect(own, ahead, 0.0, _scan(wall), CAM, rng) == ()
    beside = wall.copy()
    beside[85:96] = 8.0
    beside[120:140] = 1.0  # a nearer return elsewhere does not matter
    assert detect(own, ahead, 0.0, _scan(beside), CAM, rng)
    behind = Pose2(-3.0, 0.0, 0.0)  # outside the laser's 180 deg: no evidence of a line of sight
    assert detect(own, behind, math.pi, _scan(8.0), CAM, rng) == ()


def test_stand_in_refuses_without_simstat_and_reports_detection_sets_on_its_period() -> None:
    now = [0.0]

    def clock() -> float:
        return now[0]

    def sleep(dt: float) -> None:
        now[0] += dt

    no_sim: Any = SimpleNamespace(latest_sim_stat=None, config=SimpleNamespace(url="/dev/pioneer0"))
    with pytest.raises(DriverError, match="stand-in detector for simulators only"):
        MobileSimCamera.open(no_sim, TruthFeed(clock), None, clock=clock, sleep=sleep)
    sim: Any = SimpleNamespace(
        latest_sim_stat=SimpleNamespace(truth=Pose2(0.0, 0.0, 0.0)), config=SimpleNamespace(url="x")
    )
    feed = TruthFeed(clock)
    tap = LaserTap(SimpleNamespace(poll=lambda: [_scan(8.0)], fault=None, close=lambda: None))  # type: ignore[arg-type]
    assert len(tap.poll()) == 1 and tap.latest is not None
    cam = MobileSimCamera.open(sim, feed, tap, CAM, clock=clock, sleep=sleep)
    assert cam.poll() == []  # no evader truth yet: no evidence either way
    feed.feed(encode_truth(Pose2(2.0, 0.0, 1.0)))
    feed.feed(b"not json")  # dropped
    (ds,) = cam.poll()
    assert isinstance(ds, DetectionSet) and len(ds.detections) == 1
    assert cam.poll() == []  # next frame after period_s
    now[0] += CAM.period_s
    cam.point(math.pi / 2, 0.0, 0.0)
    (ds,) = cam.poll()
    assert ds.detections == () and ds.camera_pan_rad == pytest.approx(math.pi / 2)  # a negative
    now[0] += CAM.truth_max_age_s + 1.0
    assert cam.poll() == []  # stale truth
    assert decode_truth(encode_truth(Pose2(1.0, 2.0, 3.0))) == Pose2(1.0, 2.0, 3.0)
    assert truth_key("g", E0) == "pe/g/sim/evader/0/truth" and truth_key("g") == "pe/g/sim/evader/*/truth"


# -- start poses ---------------------------------------------------------------------------------


def test_start_pose_comes_from_the_config_then_the_labelled_home_then_the_dock() -> None:
    cfg = load_config(None)
    home1 = NamedPose("RobotHome", "pursuer1", Pose2(12.0, 6.5, 0.0))
    dock = NamedPose("Dock", "", Pose2(-2.82, -2.94, math.radians(-92.0)))
    s = start_pose(cfg, P1, [home1, dock])
    assert s.pose == home1.pose and s.sure and "pursuer1" in s.source
    s = start_pose(cfg, P2, [dock])  # MobileSim's start at the map's dock
    assert s.pose == dock.pose and s.sure and "Dock" in s.source
    s = start_pose(cfg, P2, [home1, NamedPose("RobotHome", "x", Pose2(1.0, 1.0, 0.0))])
    assert s.pose == home1.pose and not s.sure  # two unlabelled-for-me homes: the first, unsure
    configured = with_overrides(cfg, "robot", start_x_m=1.0, start_y_m=2.0, start_theta_deg=90.0)
    s = start_pose(configured, P1, [home1])
    assert s.pose == Pose2(1.0, 2.0, math.radians(90.0)) and s.sure
    s = start_pose(cfg, P1, [])
    assert s.pose == Pose2(0.0, 0.0, 0.0) and not s.sure


# -- the launcher --------------------------------------------------------------------------------


def test_team_command_lines_and_summary() -> None:
    args = team.build_parser().parse_args(["--map", "room.map", "--seed", "4"])
    assert team.parse_hostport(args.mobilesim) == ("127.0.0.1", 8101)
    with pytest.raises(ValueError):
        team.parse_hostport("localhost")
    cmd = team.agent_command(
        args, E0, "socket://127.0.0.1:8103", "g", Path("e.toml"), Path("e.json"), "tcp/x:1"
    )
    joined = " ".join(cmd)
    for part in (
        "--role evader --id 0",
        "--laser mobilesim --camera mobilesim",
        "--prior-map room.map",
        "--result-json e.json",
        "--connect tcp/x:1",
        "--no-multicast-scouting",
    ):
        assert part in joined
    assert "--prior-map" not in team.agent_command(args, P1, "u", "g", Path("c"), Path("r"), "e")
    r = {
        "truth_at_game_over": {"x_m": 0.0, "y_m": 0.0},
        "reason": "capture",
        "captured": True,
        "captured_by": "pursuer/1",
        "game_over_s": 9.0,
    }
    near = {
        P1: {**r, "robot": "pursuer/1"},
        E0: {**r, "robot": "evader/0", "truth_at_game_over": {"x_m": 0.5, "y_m": 0.5}},
    }
    text, ok = team.summary(near, 0.8)
    assert ok and "CAPTURED by pursuer/1" in text
    far = {**near, E0: {**near[E0], "truth_at_game_over": {"x_m": 2.0, "y_m": 0.0}}}
    assert not team.summary(far, 0.8)[1]
    # the referee's tolerance: 0.85 m counts (r_s 0.8 + 0.1), 0.95 m does not
    edge = {**near, E0: {**near[E0], "truth_at_game_over": {"x_m": 0.85, "y_m": 0.0}}}
    assert team.summary(edge, 0.8)[1]
    beyond = {**near, E0: {**near[E0], "truth_at_game_over": {"x_m": 0.95, "y_m": 0.0}}}
    assert not team.summary(beyond, 0.8)[1]


def test_camera_mobilesim_needs_the_laser(capsys: pytest.CaptureFixture[str]) -> None:
    from agent.cli import main

    with pytest.raises(SystemExit) as e:
        main(
            [
                "--role",
                "pursuer",
                "--id",
                "1",
                "--base",
                "socket://127.0.0.1:9",
                "--camera",
                "mobilesim",
                "--laser",
                "none",
            ]
        )
    assert e.value.code == 2 and "stand-in" in capsys.readouterr().err


def _consecutive_free_ports(n: int) -> int:
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            base = int(s.getsockname()[1])
        if base + n > 65535:
            continue
        socks = []
        try:
            for i in range(n):
                t = socket.socket()
                socks.append(t)
                t.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no run of free ports")


@pytest.mark.slow  # about 25-30 s: three real-time agents play a whole game
@pytest.mark.timeout(180)
def test_a_whole_three_robot_game_through_the_launcher_to_capture(room: Path, tmp_path: Path) -> None:
    """`pe-agent team` against `emulate`'s three robots (MobileSim dialect: SIMSTAT, laser over
    P2OS, SIM_SET_POSE): it places the robots at the seeded starts, runs every agent in its own
    process (SLAM on the driver's odometry and laser, the stand-in camera) to capture, and the
    agents' result files agree with the simulator's truth: the capturing pursuer within r_s of
    the evader, the robots where their files say, each stopped."""
    from sim_agent.emulate import Emulation, PortSpec, emulated_team

    robots = emulated_team(3)
    emu = Emulation(str(room), robots, 0)
    base = _consecutive_free_ports(3)
    for i, rid in enumerate(robots):
        emu.serve_p2os(PortSpec("tcp", "127.0.0.1", base + i), rid)
    emu.run()
    out = tmp_path / "results"
    starts = team.game_starts(str(room), robots, 0)
    assert starts[E0].x_m > 4.0  # behind the wall, out of the pursuers' sight
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "agent.cli",
            "team",
            "--mobilesim",
            f"127.0.0.1:{base}",
            "--pursuers",
            "2",
            "--evaders",
            "1",
            "--seed",
            "0",
            "--map",
            str(room),
            "--max-time",
            "90",
            "--result-dir",
            str(out),
        ],
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        text, _ = proc.communicate(timeout=160)
        logs = "\n".join(p.read_text()[-1500:] for p in sorted(out.glob("*.log")))
        assert proc.returncode == 0, text + logs
        assert "CAPTURED by pursuer/" in text
        results = {
            RobotId.parse(json.loads(p.read_text())["robot"]): json.loads(p.read_text())
            for p in out.glob("*.json")
        }
        assert set(results) == {P1, P2, E0}
        by = RobotId.parse(results[E0]["captured_by"])
        assert all(r["captured"] and r["captured_by"] == str(by) for r in results.values())
        r_s = load_config(None).game.capture_radius_m

        def xy(d: dict[str, float]) -> tuple[float, float]:
            return d["x_m"], d["y_m"]

        at_end = math.dist(xy(results[by]["truth_at_game_over"]), xy(results[E0]["truth_at_game_over"]))
        assert at_end <= r_s + team.CAPTURE_TOLERANCE_M, text
        with emu.lock:
            for rid, r in results.items():
                body = emu.world.robots[rid]
                assert math.dist(xy(r["truth"]), (body.pose.x_m, body.pose.y_m)) < 0.05  # SIMSTAT = world
                assert body.v_mps == pytest.approx(0.0, abs=1e-6)  # every robot stopped
                assert r["true_path_length_m"] == pytest.approx(body.path_length_m, abs=0.3)
                assert r["pose_error_m"] < 0.5
        for e in emu.emulators:  # placement, then the agent: two sessions on every port
            stats = e.stats()  # type: ignore[union-attr]
            assert stats.sessions >= 2 and not stats.client_connected
        assert sum(e.teleports for e in emu.emulators if hasattr(e, "teleports")) == 3
    finally:
        if proc.poll() is None:
            proc.send_signal(2)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=20)
            if proc.poll() is None:
                proc.kill()
        emu.stop()


@pytest.mark.slow  # about 10-15 s: three agents start, then Ctrl-C
@pytest.mark.timeout(150)
def test_ctrl_c_on_the_launcher_stops_every_robot(room: Path, tmp_path: Path) -> None:
    """SIGINT to `pe-agent team` mid-game: every agent stops its robot, writes its result and
    exits; the launcher exits 2 (no result of the game) and leaves no client on any port."""
    import signal

    from sim_agent.emulate import Emulation, PortSpec, emulated_team

    robots = emulated_team(3)
    emu = Emulation(str(room), robots, 0)
    base = _consecutive_free_ports(3)
    for i, rid in enumerate(robots):
        emu.serve_p2os(PortSpec("tcp", "127.0.0.1", base + i), rid)
    emu.run()
    out = tmp_path / "results"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "agent.cli",
            "team",
            "--mobilesim",
            f"127.0.0.1:{base}",
            "--map",
            str(room),
            "--result-dir",
            str(out),
            "--localization",
            "truth",
        ],
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:

        def moving() -> bool:
            with emu.lock:
                return any(emu.world.robots[r].path_length_m > 0.2 for r in robots)

        assert _wait(moving, 90.0), "no robot moved"
        proc.send_signal(signal.SIGINT)
        text, _ = proc.communicate(timeout=60)
        assert proc.returncode == 2, text
        assert "interrupted" in text
        assert sorted(p.name for p in out.glob("*.json")) == [
            "evader0.json",
            "pursuer1.json",
            "pursuer2.json",
        ]
        time.sleep(1.5)  # the bases decelerate
        with emu.lock:
            assert all(emu.world.robots[r].v_mps == pytest.approx(0.0, abs=1e-6) for r in robots)
        assert not any(e.stats().client_connected for e in emu.emulators)  # type: ignore[union-attr]
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        emu.stop()
