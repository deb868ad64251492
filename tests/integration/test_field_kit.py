"""The field kit: certificates, the router, the team-wide stop, teleop, the emulator and the
deploy/ files (Zenoh configs, systemd units, udev rules, robot configs). Loopback only,
multicast scouting off, every wait bounded."""

from __future__ import annotations

import datetime as dt
import json
import math
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from agent.cli import main as cli_main
from agent.config import RobotConfig, load_config
from agent.core.state import Inputs, build_context, initial_state
from agent.core.step import step
from agent.maps.loader import load_map
from agent.protocol import keys
from agent.protocol import messages as wire
from agent.protocol.messages import GameOver, RobotState
from agent.tools import certs, router, stop, teleop
from agent.tools.teleop import TeleopConfig, TeleopState, command_at, key_command, on_key
from agent.transport.session import make_zenoh_config
from agent.transport.zenoh_bus import ZenohBus
from agent.types import LaserScan, Odometry, Phase, Pose2, RobotId, Role
from agent.wiring import Drivers

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_session(listen: list[str] = (), connect: list[str] = ()) -> zenoh.Session:  # type: ignore[assignment]
    return zenoh.open(make_zenoh_config(listen=listen, connect=connect, no_multicast_scouting=True))


# -- certificates ------------------------------------------------------------------------------


def _load(path: Path):  # type: ignore[no-untyped-def]
    from cryptography import x509

    return x509.load_pem_x509_certificate(path.read_bytes())


def _verify(ca_path: Path, leaf_path: Path, name: str) -> None:
    """Full path validation with the server-name check a TLS client makes (raises if it fails)."""
    import ipaddress

    from cryptography import x509
    from cryptography.x509.verification import PolicyBuilder, Store

    try:
        subject: x509.DNSName | x509.IPAddress = x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        subject = x509.DNSName(name)
    verifier = (
        PolicyBuilder()
        .store(Store([_load(ca_path)]))
        .time(dt.datetime.now(dt.UTC))
        .build_server_verifier(subject)
    )
    verifier.verify(_load(leaf_path), [])


def test_certs_carry_the_endpoint_names_and_verify_against_the_team_ca(tmp_path: Path) -> None:
    """Every robot certificate names its DNS names and --hosts addresses as SANs, validates
    against the CA for exactly those names (not for another robot's), and keys are 0600."""
    pytest.importorskip("cryptography")
    from cryptography import x509

    out = tmp_path / "tls"
    code = cli_main(
        [
            "certs",
            "--out",
            str(out),
            "--robots",
            "pursuer1,pursuer2,evader0",
            "--hosts",
            "pursuer1=10.0.0.11,pursuer1=p1.lab,pursuer2=10.0.0.12",
        ]
    )
    assert code == 0
    expect = {
        "pursuer1": ({"pursuer1", "pursuer1.local", "p1.lab"}, {"10.0.0.11"}),
        "pursuer2": ({"pursuer2", "pursuer2.local"}, {"10.0.0.12"}),
        "evader0": ({"evader0", "evader0.local"}, set()),
    }
    ca = out / "ca.pem"
    for name, (dns, ips) in expect.items():
        leaf = _load(out / name / "robot.pem")
        san = leaf.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert set(san.get_values_for_type(x509.DNSName)) == dns
        assert {str(i) for i in san.get_values_for_type(x509.IPAddress)} == ips
        assert (out / name / "ca.pem").read_bytes() == ca.read_bytes()
        for n in dns | ips:
            _verify(ca, out / name / "robot.pem", n)
        assert (out / name / "robot.key").stat().st_mode & 0o777 == 0o600
    assert (out / "ca.key").stat().st_mode & 0o777 == 0o600
    with pytest.raises(x509.verification.VerificationError):
        _verify(ca, out / "pursuer1" / "robot.pem", "10.0.0.12")  # pursuer2's address
    with pytest.raises(x509.verification.VerificationError):
        _verify(ca, out / "evader0" / "robot.pem", "127.0.0.1")


def test_certs_refuse_to_overwrite_and_reuse_the_ca(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A second run over the same folder is refused (exit 2, files untouched) unless --force;
    --reuse-ca adds a robot signed by the CA already there; bad names are one-line errors."""
    pytest.importorskip("cryptography")
    out = tmp_path / "tls"
    assert certs.main(["--out", str(out), "--robots", "pursuer1"]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert certs.main(["--out", str(out), "--robots", "pursuer1"]) == 2
    assert "refusing to overwrite" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    more = ["--robots", "evader0", "--hosts", "evader0=127.0.0.1", "--reuse-ca"]
    assert certs.main(["--out", str(out), *more]) == 0
    assert (out / "ca.pem").read_bytes() == before[out / "ca.pem"]
    _verify(out / "ca.pem", out / "evader0" / "robot.pem", "127.0.0.1")
    assert certs.main(["--out", str(out), "--robots", "pursuer1", "--force"]) == 0
    assert (out / "ca.pem").read_bytes() != before[out / "ca.pem"]
    for argv in (["--robots", "pursuer1", "--hosts", "evader0=10.0.0.1"], ["--robots", "Bad_Name"]):
        assert certs.main(["--out", str(tmp_path / "other"), *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "error" in err


# -- deploy/ files -----------------------------------------------------------------------------


def test_every_zenoh_config_in_deploy_loads() -> None:
    files = sorted(DEPLOY.rglob("*.json5"))
    assert len(files) >= 3
    for f in files:
        conf = zenoh.Config.from_file(str(f))
        assert json.loads(conf.get_json("mode")) in ("peer", "router", "client"), f


def _tls_config(cert_dir: Path, listen: list[str], connect: list[str]) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "peer-tls.json5"))
    files = {
        "root_ca_certificate": "ca.pem",
        "listen_private_key": "robot.key",
        "listen_certificate": "robot.pem",
        "connect_private_key": "robot.key",
        "connect_certificate": "robot.pem",
    }
    for key, name in files.items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(str(cert_dir / name)))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


@pytest.mark.slow  # a few seconds: the fast tier stays under two minutes
@pytest.mark.timeout(60)
def test_stop_over_the_tls_config_with_certificates_from_certs(tmp_path: Path) -> None:
    """deploy/zenoh/peer-tls.json5 with `pe-agent certs` certificates: a robot listening on
    tls/127.0.0.1 gets the operator's stop and states flow back; a certificate that lacks
    the address dialled is refused (no message crosses)."""
    pytest.importorskip("cryptography")
    out = tmp_path / "tls"
    assert (
        certs.main(
            ["--out", str(out), "--robots", "pursuer1,operator,evader0", "--hosts", "pursuer1=127.0.0.1"]
        )
        == 0
    )
    port = free_port()
    robot = zenoh.open(_tls_config(out / "pursuer1", [f"tls/127.0.0.1:{port}"], []))
    operator = zenoh.open(_tls_config(out / "operator", [], [f"tls/127.0.0.1:{port}"]))
    bus = ZenohBus(robot, "tlsgame", P1)
    done = threading.Event()
    heard: list[GameOver] = []
    helper = threading.Thread(target=_answer_stops, args=(bus, P1, heard, done), daemon=True)
    helper.start()
    try:
        alive, stopped, _ = stop.send_stop(operator, "tlsgame", wait_s=15.0)
        assert heard and heard[0].reason == "abort" and heard[0].sender == stop.OPERATOR
        assert stopped == {P1} and alive <= stopped
    finally:
        done.set()
        helper.join(timeout=5)
        bus.close()
        operator.close()
    # evader0's certificate has no 127.0.0.1: the dialler refuses it
    port = free_port()
    listener = zenoh.open(_tls_config(out / "evader0", [f"tls/127.0.0.1:{port}"], []))
    dialler = zenoh.open(_tls_config(out / "operator", [], [f"tls/127.0.0.1:{port}"]))
    got = threading.Event()
    sub = listener.declare_subscriber("pe/tls/probe", lambda _s: got.set())
    try:
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not got.is_set():
            dialler.put("pe/tls/probe", b"x")
            time.sleep(0.1)
        assert not got.is_set()
    finally:
        sub.undeclare()
        listener.close()
        dialler.close()


# -- the team-wide stop ------------------------------------------------------------------------


def _answer_stops(
    bus: ZenohBus, me: RobotId, heard: list[GameOver], done: threading.Event, clock0_s: float = 0.0
) -> None:
    """A robot's agent, core included, on its own clock (starting at ``clock0_s``, as robots
    booted at different times): ticks its step on what the bus brings and publishes what the
    step says (its own state; phase ``stopped`` once the game is over)."""
    cfg = load_config(None)
    grid = load_map("corridor")
    s = initial_state(build_context(me, cfg, grid, Pose2(2.0, 7.0, 0.0)))
    t = clock0_s
    while not done.is_set():
        t += 0.1
        msgs = tuple(bus.drain().messages)
        heard.extend(m for m in msgs if isinstance(m, GameOver))
        odo = Odometry(t, Pose2(0.0, 0.0, 0.0), 0.0, 0.0, truth=Pose2(2.0, 7.0, 0.0))
        s, out = step(s, Inputs(odometry=(odo,), messages=msgs), t)
        if s.game_over is not None:
            assert out.command == (0.0, 0.0) and s.phase is Phase.STOPPED
        for m in out.publish:
            if isinstance(m, RobotState):
                bus.publish(m)
        time.sleep(0.05)


@pytest.mark.timeout(60)
def test_stop_reaches_every_agent_and_each_confirms(capsys: pytest.CaptureFixture[str]) -> None:
    """`pe-agent stop --game G -e ENDPOINT`: a subscriber on pe/G/events decodes GameOver
    'abort' from world/0; two agents' cores, on clocks 5000 s apart (robots booted at
    different times), stop their robots on it and report `stopped`; the command exits 0
    naming both."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    seed = loopback_session(listen=[ep])
    events: queue.Queue[wire.Message] = queue.Queue()
    sub = seed.declare_subscriber(
        keys.events("g1"), lambda s: events.put(wire.decode(s.payload.to_bytes(), "g1"))
    )
    buses = [ZenohBus(loopback_session(connect=[ep]), "g1", r) for r in (P2, E0)]
    done = threading.Event()
    heard: dict[RobotId, list[GameOver]] = {P2: [], E0: []}
    clock0 = {P2: 0.0, E0: 5000.0}
    threads = [
        threading.Thread(target=_answer_stops, args=(b, b.me, heard[b.me], done, clock0[b.me]), daemon=True)
        for b in buses
    ]
    for th in threads:
        th.start()
    try:
        code = cli_main(["stop", "--game", "g1", "-e", ep, "--no-multicast-scouting", "--wait", "20"])
        text = capsys.readouterr().out
        assert code == 0, text
        assert "pursuer/2" in text and "evader/0" in text
        msg = events.get(timeout=5)
        assert msg == GameOver(stop.OPERATOR, msg.stamp_s, "abort")
        for rid, h in heard.items():  # each got one stamped on its own clock
            assert any(math.isclose(g.stamp_s, clock0[rid], abs_tol=100.0) for g in h), (rid, h)
        assert all(h and h[0].reason == "abort" for h in heard.values())
    finally:
        done.set()
        for th in threads:
            th.join(timeout=5)
        for b in buses:
            b.close()
        sub.undeclare()
        seed.close()


@pytest.mark.slow  # a robot-mode agent in real time: start-up, a few metres, the stop
@pytest.mark.timeout(180)
def test_stop_halts_a_robot_mode_agent_on_the_emulated_robot(tmp_path: Path) -> None:
    """`pe-agent --role pursuer --id 1 --base socket://...` searching on `emulate`'s robot
    stops when `pe-agent stop` is sent: the command confirms, the robot stands still, and the
    agent keeps running (holding it) until SIGINT, which exits 0."""
    from sim_agent.emulate import Emulation, PortSpec

    emu = Emulation("corridor", P1, 0)
    url = emu.serve_p2os(PortSpec("tcp"))
    emu.run()
    ep = f"tcp/127.0.0.1:{free_port()}"
    log = (tmp_path / "agent.log").open("w")
    agent = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "agent.cli",
            "--role",
            "pursuer",
            "--id",
            "1",
            "--base",
            url,
            "--laser",
            "mobilesim",
            "--game",
            "fkstop",
            "--no-multicast-scouting",
            "--listen",
            ep,
        ],
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        stderr=log,
        text=True,
    )
    body = emu.world.robots[P1]
    try:
        deadline = time.monotonic() + 90
        while body.path_length_m < 0.5 and time.monotonic() < deadline and agent.poll() is None:
            time.sleep(0.2)
        assert body.path_length_m >= 0.5, (tmp_path / "agent.log").read_text()[-2000:]
        assert stop.main(["--game", "fkstop", "-e", ep, "--no-multicast-scouting", "--wait", "20"]) == 0
        time.sleep(2.0)  # the base decelerates at 0.6 m/s2 from at most 0.75 m/s
        with emu.lock:
            at = body.path_length_m
        time.sleep(1.0)
        with emu.lock:
            assert body.path_length_m == pytest.approx(at, abs=1e-3) and body.v_mps == 0.0
        assert agent.poll() is None  # it holds the robot after the game's end
        agent.send_signal(signal.SIGINT)
        assert agent.wait(timeout=20) == 0
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait(timeout=5)
        log.close()
        emu.stop()


def test_stop_stamps_one_message_per_group_of_robot_clocks() -> None:
    """Stamps are the robots' clocks now (last stamp + age), one per group within 1 s."""
    stamps = stop.robot_clock_stamps([(10.0, 0.5), (10.2, 0.1), (5000.0, 0.0), (10.1, 0.2)])
    assert stamps == pytest.approx([10.5, 5000.0])
    assert stop.robot_clock_stamps([]) == []


def test_stop_with_nobody_listening_says_so_and_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    assert stop.main(["--game", "nobody", "-l", ep, "--no-multicast-scouting", "--wait", "0.3"]) == 1
    assert "no robot of game 'nobody' answered" in capsys.readouterr().err


def test_stop_with_a_bad_endpoint_is_one_line_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert stop.main(["--game", "g", "-e", "garbage", "--no-multicast-scouting"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ".rs:" not in err


# -- the router --------------------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_router_routes_between_two_clients(capsys: pytest.CaptureFixture[str]) -> None:
    """`pe-agent router -l ENDPOINT` prints its id and bound endpoint and routes client traffic."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    halt = threading.Event()
    result: list[int] = []
    th = threading.Thread(
        target=lambda: result.append(router.main(["-l", ep, "--no-multicast-scouting"], stop=halt)),
        daemon=True,
    )
    th.start()
    clients: list[zenoh.Session] = []
    try:
        deadline = time.monotonic() + 10
        text = ""  # accumulated: each readouterr() returns only what came since the last one
        while "serving" not in (text := text + capsys.readouterr().out) and time.monotonic() < deadline:
            time.sleep(0.05)
        conf = [make_zenoh_config(mode="client", connect=[ep], no_multicast_scouting=True) for _ in range(2)]
        clients = [zenoh.open(c) for c in conf]
        got = threading.Event()
        sub = clients[0].declare_subscriber("pe/r/x", lambda _s: got.set())
        deadline = time.monotonic() + 10
        while not got.is_set() and time.monotonic() < deadline:
            clients[1].put("pe/r/x", b"1")
            got.wait(0.1)
        sub.undeclare()
        assert got.is_set()
    finally:
        for c in clients:
            c.close()
        halt.set()
        th.join(timeout=10)
    assert result == [0]
    assert "zenoh router" in text and ep in text


# -- teleop ------------------------------------------------------------------------------------

KEYS = [*teleop.DIRECTIONS, " ", "x", "+", "-", "q", "z", "?"]


@pytest.mark.parametrize("speed", [0.0, 0.3, 1.0, 7.0, -2.0])
def test_teleop_keys_stay_within_the_limits(speed: float) -> None:
    cfg = TeleopConfig()
    for key in KEYS:
        cmd = key_command(key, speed, cfg)
        if key in teleop.DIRECTIONS or key in teleop.STOP_KEYS:
            assert cmd is not None
        if cmd is None:
            continue
        v, w = cmd
        assert -cfg.max_reverse_mps - 1e-12 <= v <= cfg.max_v_mps + 1e-12
        assert abs(w) <= cfg.max_w_radps + 1e-12
    assert key_command(" ", 1.0, cfg) == (0.0, 0.0)
    assert key_command("w", 1.0, cfg) == (cfg.max_v_mps, 0.0)
    assert key_command("down", 1.0, cfg) == (-cfg.max_reverse_mps, 0.0)
    assert key_command("left", 0.5, cfg) == (0.0, 0.5 * cfg.max_w_radps)


def test_teleop_stops_on_space_on_timeout_and_on_quit() -> None:
    cfg = TeleopConfig()
    s = on_key(TeleopState(), "w", 10.0, cfg)
    assert command_at(s, 10.0 + cfg.timeout_s * 0.5, cfg)[0] > 0.0
    assert command_at(s, 10.0 + cfg.timeout_s * 1.01, cfg) == (0.0, 0.0)  # the dead man
    assert command_at(on_key(s, " ", 10.1, cfg), 10.1, cfg) == (0.0, 0.0)
    assert command_at(on_key(s, "?", 10.1, cfg), 10.1, cfg) == s.command  # not a driving key
    assert command_at(on_key(s, "q", 10.1, cfg), 10.1, cfg) == (0.0, 0.0)
    fast = s
    for _ in range(30):
        fast = on_key(fast, "+", 10.2, cfg)
    slow = s
    for _ in range(30):
        slow = on_key(slow, "-", 10.2, cfg)
    assert fast.speed == 1.0 and 0.0 < slow.speed <= cfg.speed_step
    assert command_at(on_key(fast, "w", 11.0, cfg), 11.0, cfg) == (cfg.max_v_mps, 0.0)


class _FakeBase:
    def __init__(self) -> None:
        self.sent: list[tuple[float, float]] = []
        self.fault: str | None = None

    def poll(self) -> list[Odometry]:
        return [Odometry(0.0, Pose2(1.0, 0.0, 0.0), 0.0, 0.0)]

    def command_velocity(self, v: float, w: float) -> None:
        self.sent.append((v, w))

    def stop(self) -> None: ...
    def close(self) -> None: ...


class _FakeLaser:
    def __init__(self, wall_m: float, stamp_s: float) -> None:
        n = 181
        self.scan = LaserScan(
            stamp_s, -math.pi / 2, math.pi / (n - 1), np.full(n, wall_m), 8.0, np.zeros(n, dtype=np.uint8)
        )
        self.fault: str | None = None

    def poll(self) -> list[LaserScan]:
        return [self.scan]

    def close(self) -> None: ...


def test_teleop_drives_through_the_safety_gate() -> None:
    """A wall 0.5 m ahead caps forward speed as the agent's gate does; a laser fault, a stale
    scan or a base fault stop the robot; turning in place stays allowed; no laser: creep."""
    cfg = TeleopConfig()
    now = [100.0]
    base, laser = _FakeBase(), _FakeLaser(0.5, 100.0)
    tele = teleop.Teleop(Drivers(base, laser), RobotConfig(), cfg, lambda: now[0])  # type: ignore[arg-type]
    full = on_key(TeleopState(speed=1.0), "w", now[0], cfg)
    st = tele.tick(full)
    assert st.asked == (cfg.max_v_mps, 0.0) and 0.0 <= st.sent[0] <= 0.5 - 0.4 + 1e-9 and st.fault is None
    assert base.sent[-1] == st.sent
    laser.scan = _FakeLaser(5.0, 100.0).scan
    assert tele.tick(full).sent == (cfg.max_v_mps, 0.0)
    assert tele.tick(on_key(full, "a", now[0], cfg)).sent == (0.0, cfg.max_w_radps)
    laser.fault = "initialising"
    assert tele.tick(full).sent == (0.0, 0.0)
    laser.fault = None
    now[0] += cfg.scan_stale_s * 0.5
    laser.scan = _FakeLaser(5.0, 100.0 - cfg.scan_stale_s).scan  # arrived, but old
    tele.scan = None
    assert tele.tick(on_key(full, "w", now[0], cfg)).sent == (0.0, 0.0)
    laser.scan = _FakeLaser(5.0, now[0]).scan
    base.fault = "link down"
    assert tele.tick(on_key(full, "w", now[0], cfg)).sent == (0.0, 0.0)
    blind = teleop.Teleop(Drivers(_FakeBase()), RobotConfig(), cfg, lambda: now[0])  # type: ignore[arg-type]
    assert blind.tick(on_key(full, "w", now[0], cfg)).sent == (cfg.blind_max_v_mps, 0.0)


@pytest.mark.slow  # real time: the drive, then the turn
@pytest.mark.timeout(60)
def test_teleop_in_a_terminal_drives_the_emulated_robot() -> None:
    """`pe-agent teleop` on a terminal (a pty here, curses): held `w` drives forward, the
    right-arrow key turns clockwise, `q` quits with exit 0 and the robot stopped."""
    import select

    from sim_agent.emulate import Emulation, PortSpec

    emu = Emulation("corridor", P1, 0)
    url = emu.serve_p2os(PortSpec("tcp"))
    emu.run()
    master, slave = os.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "teleop", "--base", url, "--laser", "mobilesim"],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        cwd=REPO,
        env={**os.environ, "TERM": "xterm"},
        start_new_session=True,
    )
    os.close(slave)
    body = emu.world.robots[P1]

    def hold(key: bytes, seconds: float) -> None:  # as a terminal's key repeat, draining the screen
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if key:
                os.write(master, key)
            if select.select([master], [], [], 0.1)[0]:
                try:
                    os.read(master, 65536)
                except OSError:
                    return

    try:
        hold(b"", 3.0)  # start-up: the driver's handshake
        hold(b"w", 3.0)
        assert body.path_length_m > 0.2
        heading = body.pose.theta_rad
        hold(b"\x1bOC", 1.0)  # right arrow (xterm's keypad mode)
        assert body.pose.theta_rad < heading - 0.1
        hold(b"q", 0.5)
        assert proc.wait(timeout=10) == 0
        time.sleep(1.5)
        assert body.v_mps == 0.0 and body.w_radps == 0.0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)
        os.close(master)
        emu.stop()


# -- emulate -----------------------------------------------------------------------------------


def _lines(proc: subprocess.Popen[str]) -> Iterator[str]:
    q: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            q.put(line)
        q.put(None)

    threading.Thread(target=pump, daemon=True).start()
    while (line := q.get(timeout=30)) is not None:
        yield line


@pytest.mark.slow  # about 5 s: the LMS's baud negotiation runs at the real line's pace
@pytest.mark.timeout(90)
def test_emulate_serves_a_p2os_robot_and_a_sick_lms_to_the_real_drivers() -> None:
    """`python -m sim_agent.emulate --p2os tcp:0 --sick tcp:0`: the real P2OS driver reads a SIP
    (odometry) from its robot port, the real SICK driver gets a scan from its laser port; SIGINT
    ends it with exit 0."""
    from agent.drivers.p2os import P2osBase
    from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver

    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_agent.emulate", "--p2os", "tcp:0", "--sick", "tcp:0"],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        urls: dict[str, str] = {}
        for line in _lines(proc):
            m = re.match(r"(P2OS robot|SICK LMS 200)[^:]*: (socket://127\.0\.0\.1:\d+)", line)
            if m:
                urls[m.group(1)] = m.group(2)
            if "serving" in line:
                break
        assert set(urls) == {"P2OS robot", "SICK LMS 200"}
        with P2osBase.open(urls["P2OS robot"]) as base:
            deadline = time.monotonic() + 10
            odo: list[Odometry] = []
            while not odo and time.monotonic() < deadline:
                odo = base.poll()
                time.sleep(0.05)
            assert odo and odo[0].battery_v is not None
        with SickLmsDriver(SickLmsConfig(port=urls["SICK LMS 200"])) as lms:
            lms.wait_ready(30)
            deadline = time.monotonic() + 10
            scans: list[LaserScan] = []
            while not scans and time.monotonic() < deadline:
                scans = lms.poll()
                time.sleep(0.05)
            assert scans and len(scans[0].ranges_m) == 361
            assert 0.1 < float(np.min(scans[0].ranges_m)) < 8.0  # walls of the corridor map
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=5)


def test_emulate_rejects_a_bad_port_spec() -> None:
    from sim_agent import emulate

    with pytest.raises(SystemExit) as e:
        emulate.main(["--p2os", "udp:8101"])
    assert e.value.code == 2
    assert emulate.parse_port("tcp:8101", "--p2os") == emulate.PortSpec("tcp", "127.0.0.1", 8101)
    assert emulate.parse_port("tcp:0.0.0.0:9", "--sick") == emulate.PortSpec("tcp", "0.0.0.0", 9)


# -- the command line and the deploy files -----------------------------------------------------


def test_top_level_help_lists_the_subcommands_and_each_has_its_own(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        cli_main(["--help"])
    text = capsys.readouterr().out
    for name in ("certs", "router", "stop", "teleop", "emulate", "team"):
        assert f"pe-agent {name}" in text
        with pytest.raises(SystemExit) as e:
            cli_main([name, "--help"])
        assert e.value.code == 0
        assert f"usage: pe-agent {name}" in capsys.readouterr().out


def _udev_rules() -> list[dict[str, str]]:
    rules = []
    for line in (DEPLOY / "99-pioneer.rules").read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            rules.append(dict(re.findall(r'([A-Z_]+(?:\{[^}]+\})?)\s*[=!+:]?=\s*"([^"]*)"', line)))
    return rules


def test_udev_rules_name_the_configured_devices_and_no_webcam() -> None:
    rules = _udev_rules()
    links = {r["SYMLINK"] for r in rules if "SYMLINK" in r}
    assert {"pioneer0", "sicklms0", "ptzcam0"} <= links
    for r in rules:
        assert r.get("ATTRS{idVendor}") != "046d", r  # Logitech
        if r.get("SUBSYSTEM") == "tty":
            assert "ATTRS{serial}" in r or "KERNEL" in r, r  # FT232s share VID:PID
    for f in ("pursuer1.toml", "evader0.toml"):
        cfg = load_config(DEPLOY / f)
        for dev in (cfg.laser.port, cfg.camera.video):
            if isinstance(dev, str) and dev.startswith("/dev/"):
                assert dev.removeprefix("/dev/") in links, (f, dev)


def test_robot_configs_and_systemd_units_fit_together() -> None:
    """The robot configs load; the agent unit reads the sample env file, every ${VAR} of its
    command line is set there, and it never restarts after a clean end or a time-out."""
    evader = load_config(DEPLOY / "evader0.toml")
    assert evader.game.prior_map is not None and evader.camera.video is None
    assert load_config(DEPLOY / "pursuer1.toml").game.game_id == evader.game.game_id
    unit = (DEPLOY / "pe-agent@.service").read_text()
    env = dict(
        line.split("=", 1)
        for line in (DEPLOY / "pe-agent.env").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    )
    assert "EnvironmentFile=/etc/pe-agent/pe-agent.env" in unit
    exec_start = next(line for line in unit.splitlines() if line.startswith("ExecStart="))
    used = set(re.findall(r"\$\{?([A-Z_]+)\}?", exec_start))
    assert used and used <= set(env)
    settings = dict(
        line.split("=", 1) for line in unit.splitlines() if "=" in line and not line.startswith("#")
    )
    assert settings["Restart"] == "on-failure"
    assert {"0", "1"} <= set(settings["RestartPreventExitStatus"].split())
    assert settings["KillSignal"] == "SIGINT"
    router_unit = (DEPLOY / "pe-agent-router.service").read_text()
    assert "pe-agent router" in router_unit
