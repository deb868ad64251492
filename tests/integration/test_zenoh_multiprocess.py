"""Agents as separate processes over Zenoh on loopback (multicast scouting off)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from agent.protocol import keys
from agent.protocol import messages as wire
from agent.protocol.messages import RobotState
from agent.transport.session import make_zenoh_config
from agent.transport.zenoh_bus import ZenohBus
from agent.types import RobotId, Role

P1, P2 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2)
pytestmark = pytest.mark.slow  # multi-process games in real time

CLI = [sys.executable, "-m", "agent.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}

CHILD_BUS = """
import sys, time, zenoh
from agent.transport.session import make_zenoh_config
from agent.transport.zenoh_bus import ZenohBus
from agent.protocol.messages import RobotState
from agent.types import Pose2, Role, RobotId

conf = make_zenoh_config(connect=[sys.argv[1]], listen=["tcp/127.0.0.1:0"], no_multicast_scouting=True)
s = zenoh.open(conf)
bus = ZenohBus(s, "t1", RobotId(Role.PURSUER, 2))
for k in range(600):
    bus.publish(RobotState(bus.me, k * 0.1, Pose2(1.0, 2.0, 0.0), 0.0, 0.0, "search"))
    time.sleep(0.05)
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.timeout(60)
def test_bus_delivers_rejects_garbage_and_notices_a_killed_peer() -> None:
    """Messages arrive; garbage is counted and dropped; SIGKILL of a peer is noticed < 1 s."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(make_zenoh_config(listen=[ep], no_multicast_scouting=True))
    bus = ZenohBus(session, "t1", P1)
    child = subprocess.Popen([sys.executable, "-c", CHILD_BUS, ep], env=ENV)
    try:
        got: list[RobotState] = []
        deadline = time.monotonic() + 30
        while not got and time.monotonic() < deadline:
            got = [m for m in bus.drain().messages if isinstance(m, RobotState)]
            time.sleep(0.05)
        assert got and got[0].sender == P2
        session.put(keys.robot_topic("t1", P2, "state"), b"\x93garbage")
        session.put(keys.robot_topic("t1", P2, "state"), wire.encode(got[0], "other-game"))
        deadline = time.monotonic() + 5
        while bus.invalid < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert bus.invalid == 2
        child.send_signal(signal.SIGKILL)
        killed = time.monotonic()
        lost: list[RobotId] = []
        while not lost and time.monotonic() - killed < 5:
            lost = bus.drain().lost
            time.sleep(0.01)
        assert lost == [P2]
        assert time.monotonic() - killed < 1.0
    finally:
        child.kill()
        child.wait(timeout=10)
        bus.close()


@pytest.mark.timeout(240)
def test_multiprocess_game_ends_in_capture(tmp_path: Path) -> None:
    """`pe-agent --sim` (world + 3 agent processes over Zenoh) ends in capture, exit code 0."""
    out = tmp_path / "result.json"
    proc = subprocess.run(
        [*CLI, "--sim", "--seed", "1", "--speed", "2", "--result-json", str(out)],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=220,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["captured"] is True
    assert r["robot_robot_collisions"] == 0, r["robot_robot_contacts"]
    assert "CAPTURED" in proc.stdout


@pytest.mark.timeout(240)
def test_killing_a_pursuer_mid_game(tmp_path: Path) -> None:
    """Kill pursuer 2 mid-game: pursuer 1 notices through liveliness within 1 s and plays on."""
    game = f"kill{os.getpid()}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    common = [
        "--sim",
        "--game",
        game,
        "--seed",
        "2",
        "--speed",
        "2",
        "--max-time",
        "150",
        "--no-multicast-scouting",
    ]
    out = tmp_path / "r.json"
    procs = {
        "world": subprocess.Popen(
            [*CLI, *common, "--world-only", "--listen", ep, "--result-json", str(out)],
            env=ENV,
            stderr=subprocess.DEVNULL,
        )
    }
    for role, n in (("pursuer", 1), ("pursuer", 2), ("evader", 0)):
        procs[f"{role}{n}"] = subprocess.Popen(
            [*CLI, *common, "--role", role, "--id", str(n), "--connect", ep, "--listen", "tcp/127.0.0.1:0"],
            env=ENV,
            stderr=subprocess.PIPE,
            text=True,
        )
    noticed: list[float] = []

    def watch() -> None:
        stream = procs["pursuer1"].stderr
        assert stream is not None
        for line in stream:
            if "peer pursuer/2 lost" in line and not noticed:
                noticed.append(time.monotonic())

    threading.Thread(target=watch, daemon=True).start()
    statuses: list[dict[str, object]] = []
    session = zenoh.open(make_zenoh_config(connect=[ep], no_multicast_scouting=True))
    sub = session.declare_subscriber(
        keys.sim_status(game), lambda s: statuses.append(msgpack.unpackb(s.payload.to_bytes()))
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any(float(s["t"]) > 20.0 for s in statuses):  # type: ignore[arg-type]
            time.sleep(0.1)
        assert statuses, "the world never reported status"
        procs["pursuer2"].send_signal(signal.SIGKILL)
        killed = time.monotonic()
        at_kill = float(statuses[-1]["path_m"]["pursuer/1"])  # type: ignore[index]
        assert procs["world"].wait(timeout=150) in (0, 1)
        assert noticed and noticed[0] - killed < 1.0
        after = [s for s in statuses if "pursuer/2" not in s["active"]]  # type: ignore[operator]
        assert after, "the world never took the dead pursuer out"
        r = json.loads(out.read_text())
        # pursuer 1 kept playing: it drove on after the kill (or captured the evader)
        assert r["captured_by"] == "pursuer/1" or r["path_length_m"]["pursuer/1"] > at_kill + 3.0
    finally:
        sub.undeclare()
        session.close()
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


def _children(pid: int) -> list[int]:
    """PIDs of the direct children of ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.timeout(120)
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc to find the child processes")
def test_interrupting_the_launcher_stops_every_process() -> None:
    """SIGINT to `pe-agent --sim` mid-game: the launcher passes it on, the world and every agent
    exit, and it exits 2 saying it was interrupted, without a traceback."""
    proc = subprocess.Popen(
        [*CLI, "--sim", "--seed", "1", "--max-time", "200", "--no-multicast-scouting"],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    children: list[int] = []
    try:
        assert proc.stdout is not None and proc.stderr is not None
        lines: list[str] = []
        playing = False
        deadline = time.monotonic() + 60
        for line in proc.stderr:  # progress lines go to stderr: the game is on
            lines.append(line)
            if line.startswith("t=") or time.monotonic() > deadline:
                playing = line.startswith("t=")
                break
        assert playing, "".join(lines)[-2000:]
        threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True).start()  # type: ignore[arg-type]
        children += _children(proc.pid)
        assert len(children) == 4  # world + 3 agents
        proc.send_signal(signal.SIGINT)
        proc.stdout.read()
        assert proc.wait(timeout=30) == 2
        time.sleep(0.5)
        err = "".join(lines)
        assert "interrupted" in err and "Traceback" not in err, err[-2000:]
        for pid in children:
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
    finally:  # a failed test leaves nothing running
        for pid in [proc.pid, *children]:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.wait(timeout=10)
