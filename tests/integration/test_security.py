"""Who may speak on the team bus: sender binding in the bus, the TLS deployment's access
control list (certificates made here), the heartbeat, and a whole simulated game over TLS.
Loopback only, multicast scouting off, every wait bounded."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh

from agent.core.fold import fresh_peers
from agent.core.state import Peers, TeamTiming
from agent.protocol import keys
from agent.protocol import messages as wire
from agent.protocol.messages import EvaderReport, FrameLink, GameOver, Message, RobotState
from agent.tools import certs
from agent.transport.session import make_zenoh_config
from agent.transport.zenoh_bus import ZenohBus, binding_error
from agent.types import LogLevel, Pose2, RobotId, Role

REPO = Path(__file__).resolve().parents[2]
P1, P2, E0 = RobotId(Role.PURSUER, 1), RobotId(Role.PURSUER, 2), RobotId(Role.EVADER, 0)
WORLD = RobotId(Role.WORLD, 0)
G = "sec"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def state(sender: RobotId, t: float = 1.0) -> RobotState:
    return RobotState(sender, t, Pose2(1.0, 2.0, 0.0), 0.0, 0.0, "search")


def wait_until(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


# -- sender binding ------------------------------------------------------------------------------


def test_binding_ties_each_message_to_its_senders_key() -> None:
    own = keys.robot_topic(G, P1, "state")
    assert binding_error(own, state(P1), G) is None
    assert binding_error(keys.robot_topic(G, P2, "state"), state(P1), G) is not None  # another's key
    assert binding_error(keys.robot_topic(G, P1, "evader"), state(P1), G) is not None  # another kind's key
    assert binding_error(keys.robot_topic("other", P1, "state"), state(P1), G) is not None
    assert binding_error(own.replace("/1/", "/01/"), state(P1), G) is not None  # robot_from_key says P1
    link = FrameLink(P1, 1.0, P2, 0.0, 0.0, 0.0, 1.0, "map")
    assert binding_error(keys.robot_topic(G, P1, "frames"), link, G) is None
    assert binding_error(keys.robot_topic(G, P1, "state"), link, G) is not None
    report = EvaderReport(P2, 1.0, Pose2(0.0, 0.0, 0.0), None, None, 0.0, 1.0, 5.0)
    assert binding_error(keys.robot_topic(G, P2, "evader"), report, G) is None


@pytest.mark.parametrize(
    ("over", "ok"),
    [
        (GameOver(WORLD, 9.0, "timeout"), True),  # the referee (or the operator's stop) ends any game
        (GameOver(WORLD, 9.0, "abort"), True),
        (GameOver(P1, 9.0, "capture", P1, 0.5), True),  # a pursuer claims its own capture
        (GameOver(P1, 9.0, "capture", P2, 0.5), False),  # ... never another's
        (GameOver(P1, 9.0, "timeout"), False),  # a robot ends a game only by a capture
        (GameOver(E0, 9.0, "capture", P2, 0.5), True),  # the evader announces its own capture
        (GameOver(E0, 9.0, "capture", E0, 0.5), False),
    ],
)
def test_the_events_key_carries_only_plausible_ends(over: GameOver, ok: bool) -> None:
    assert (binding_error(keys.events(G), over, G) is None) is ok
    assert binding_error(keys.events(G), state(P1), G) is not None


def test_the_bus_drops_and_counts_a_message_on_another_robots_key() -> None:
    """A raw session puts pursuer 1's state under pursuer 2's key and a GameOver claiming
    another's capture: both counted in ``misbound``, never delivered; honest ones arrive."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    me = zenoh.open(make_zenoh_config(listen=[ep], no_multicast_scouting=True))
    other = zenoh.open(make_zenoh_config(connect=[ep], no_multicast_scouting=True))
    bus = ZenohBus(me, G, E0)
    try:
        got: list[Message] = []

        def drain() -> bool:
            got.extend(bus.drain().messages)
            return any(m == state(P2, 2.0) for m in got)

        wait_until(lambda: bool(list(other.info.peers_zid())), 5.0)
        deadline = time.monotonic() + 5.0
        # until every subscription reached the other side: both forged ones counted, the honest one here
        while not (drain() and bus.misbound >= 2) and time.monotonic() < deadline:
            other.put(keys.robot_topic(G, P2, "state"), wire.encode(state(P1), G))
            other.put(keys.events(G), wire.encode(GameOver(P2, 2.0, "capture", P1, 0.3), G))
            other.put(keys.robot_topic(G, P2, "state"), wire.encode(state(P2, 2.0), G))
            time.sleep(0.05)
        assert drain()
        assert bus.misbound >= 2 and bus.failed == 0
        assert all(m.sender == P2 and isinstance(m, RobotState) for m in got)
    finally:
        bus.close()
        other.close()


# -- the access control list --------------------------------------------------------------------


def test_the_acl_lets_a_robot_put_only_under_its_own_keys() -> None:
    acl = certs.team_acl(["base", "pursuer2", "evader0", "world", "operator", "laptop"])
    rules = {r["id"]: r for r in acl["rules"]}  # type: ignore[attr-defined]
    policies = {p["id"]: p["rules"] for p in acl["policies"]}  # type: ignore[attr-defined]
    assert acl["default_permission"] == "deny"
    own = ["pe/*/pursuer/2/**", "pe/*/sim/pursuer/2/cmd", "pe/*/events"]
    assert rules["pursuer2 puts"]["key_exprs"] == own
    assert rules["pursuer2 alive"]["key_exprs"] == ["pe/*/alive/pursuer/2"]
    assert rules["evader0 alive"]["key_exprs"] == ["pe/*/alive/evader/0"]
    assert rules["operator puts"]["key_exprs"] == ["pe/*/events"]
    assert rules["base puts"]["key_exprs"] == ["pe/**"]  # the router relays everyone's
    assert policies["laptop"] == ["listen", "send"]  # a name the list does not know listens only
    assert all(f == ["ingress"] for r in rules.values() if r["id"] != "send" for f in [r["flows"]])


def test_deploy_peer_tls_carries_the_documented_teams_acl() -> None:
    """deploy/zenoh/peer-tls.json5 holds the list ``pe-agent certs`` makes for the field guide's team."""
    conf = zenoh.Config.from_file(str(REPO / "deploy" / "zenoh" / "peer-tls.json5"))
    got = json.loads(conf.get_json("access_control"))
    want = json.loads(zenoh.Config.from_json5(json.dumps(
        {"access_control": certs.team_acl(["base", "pursuer1", "pursuer2", "evader0", "operator"])}
    )).get_json("access_control"))
    assert got == want
    assert json.loads(conf.get_json("transport/link/tx/lease")) <= 3000


def test_certs_writes_each_robots_config_with_the_whole_teams_acl(tmp_path: Path) -> None:
    pytest.importorskip("cryptography")
    out = tmp_path / "tls"
    first = ["--out", str(out), "--robots", "base,pursuer1,evader0", "--hosts", "base=10.0.0.10"]
    assert certs.main(first) == 0
    assert certs.main(["--out", str(out), "--robots", "pursuer2", "--reuse-ca"]) == 0
    for name in ("base", "pursuer1", "pursuer2", "evader0"):
        conf = zenoh.Config.from_file(str(out / name / "zenoh.json5"))
        subjects = [s["id"] for s in json.loads(conf.get_json("access_control"))["subjects"]]
        assert sorted(subjects) == ["base", "evader0", "pursuer1", "pursuer2"], name
    p1 = zenoh.Config.from_file(str(out / "pursuer1" / "zenoh.json5"))
    assert json.loads(p1.get_json("connect/endpoints")) == ["tls/10.0.0.10:7447"]
    assert json.loads(p1.get_json("transport/link/tls/root_ca_certificate")) == "/etc/pe-agent/tls/ca.pem"
    assert json.loads(zenoh.Config.from_file(str(out / "base" / "zenoh.json5")).get_json("mode")) == "router"


@pytest.fixture(scope="module")
def team_tls(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    pytest.importorskip("cryptography")
    return certs.sim_tls(tmp_path_factory.mktemp("tls"), ["pursuer1", "pursuer2", "evader0"])


def _open(conf_path: Path, listen: list[str], connect: list[str]) -> zenoh.Session:
    flags = {"listen": listen, "connect": connect, "no_multicast_scouting": True}
    return zenoh.open(make_zenoh_config(config_file=str(conf_path), **flags))  # type: ignore[arg-type]


@pytest.fixture()
def mesh(team_tls: dict[str, Path]) -> Iterator[dict[str, zenoh.Session]]:
    """The referee listening on TLS, the others dialling it and listening for each other."""
    seed = f"tls/127.0.0.1:{free_port()}"
    s = {"world": _open(team_tls["world"], [seed], [])}
    for name in ("pursuer1", "pursuer2", "evader0"):
        s[name] = _open(team_tls[name], ["tls/127.0.0.1:0"], [seed])
    try:
        # a full mesh: everyone links to everyone (peers do not relay for each other)
        assert wait_until(lambda: all(len(list(x.info.peers_zid())) == 3 for x in s.values()), 10.0)
        yield s
    finally:
        for x in s.values():
            x.close()


def test_an_insider_certificate_cannot_speak_as_another_robot(mesh: dict[str, zenoh.Session]) -> None:
    """pursuer 2's valid certificate: its puts under pursuer 1's keys and the world's keys and its
    token ``alive/pursuer/1`` reach no one; its own state and token reach everyone."""
    heard: dict[str, list[str]] = {n: [] for n in ("world", "pursuer1", "evader0")}
    lock = threading.Lock()

    def listener(name: str) -> Callable[[zenoh.Sample], None]:
        def on(sample: zenoh.Sample) -> None:
            with lock:
                heard[name].append(f"{str(sample.kind).rsplit('.', 1)[-1]} {sample.key_expr}")
        return on

    subs = [mesh[n].declare_subscriber(f"pe/{G}/**", listener(n)) for n in heard]
    subs += [mesh[n].liveliness().declare_subscriber(f"pe/{G}/alive/**", listener(n), history=True)
             for n in heard]
    insider = mesh["pursuer2"]
    forged = [keys.robot_topic(G, P1, t) for t in ("state", "evader", "map", "frames")]
    forged += [keys.sim_topic(G, P1, "cmd"), keys.sim_topic(G, P1, "sensors"), keys.sim_status(G)]
    time.sleep(0.3)  # the subscriptions' declarations reach the insider
    tokens = [insider.liveliness().declare_token(keys.alive(G, P1)),
              insider.liveliness().declare_token(keys.alive(G, P2))]
    honest = keys.robot_topic(G, P2, "state")
    try:
        def all_heard_honest() -> bool:
            with lock:
                return all(f"PUT {honest}" in h and f"PUT {keys.alive(G, P2)}" in h for h in heard.values())

        deadline = time.monotonic() + 5.0
        while not all_heard_honest() and time.monotonic() < deadline:
            for k in forged:
                insider.put(k, wire.encode(state(P1), G))
            insider.put(honest, wire.encode(state(P2), G))
            time.sleep(0.05)
        time.sleep(0.3)  # anything forged still in flight
        assert all_heard_honest(), heard
        with lock:
            for name, h in heard.items():
                bad = [x for x in h if x.split()[1] in forged or x.endswith(keys.alive(G, P1))]
                assert not bad, (name, h)
        # the insider may still announce on events (pursuers claim their captures there)
        insider.put(keys.events(G), wire.encode(GameOver(P2, 1.0, "capture", P2, 0.4), G))
        assert wait_until(lambda: f"PUT {keys.events(G)}" in heard["world"], 3.0)
        # the evader may not put on pursuer 1's keys either
        mesh["evader0"].put(forged[0], b"x")
        time.sleep(0.3)
        assert not [x for x in heard["pursuer1"] + heard["world"] if x == f"PUT {forged[0]}"]
    finally:
        for t in tokens:
            t.undeclare()
        for sub in subs:
            sub.undeclare()


# -- the heartbeat -------------------------------------------------------------------------------


def test_a_silent_peer_is_lost_within_the_heartbeat_and_back_when_it_speaks() -> None:
    stale_s = TeamTiming().peer_stale_s
    assert stale_s <= 1.5  # a frozen agent noticed within 2 s at the 0.1 s tick
    peers = Peers(states={P1: state(P1, 10.0), P2: state(P2, 10.0)}, seen_s={P1: 10.0, P2: 11.0})
    log: list[tuple[LogLevel, str]] = []
    fresh = fresh_peers(peers, 11.0 + stale_s - 0.05, stale_s, log)
    assert [p.sender for p in fresh.fresh] == [P2] and fresh.lost == {P1}
    assert P1 in fresh.states  # its last state is kept
    assert len(log) == 1 and log[0][0] is LogLevel.WARN and "pursuer/1" in log[0][1]
    again = fresh_peers(fresh, 11.0 + stale_s - 0.04, stale_s, log)
    assert again.lost == {P1} and len(log) == 1  # logged once
    assert fresh_peers(peers, 10.0 + stale_s - 0.01, stale_s).lost == frozenset()


# -- a whole game over TLS -----------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_whole_simulated_game_over_tls_with_the_acl(tmp_path: Path) -> None:
    """``pe-agent --sim --tls``: the world and every agent on mutual TLS with the team's ACL;
    the game plays to its end (time-out here) with every robot driven by its agent."""
    pytest.importorskip("cryptography")
    result = tmp_path / "result.json"
    cmd = [sys.executable, "-m", "agent.cli", "--sim", "--tls", "--quiet", "--seed", "1", "--max-time", "12",
           "--speed", "3", "--result-json", str(result)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=110, cwd=REPO, check=False)
    assert run.returncode in (0, 1), run.stderr[-2000:]
    r = json.loads(result.read_text())
    assert r["reason"] in ("timeout", "capture") and not r.get("false_captures")
    assert r["sim_time_s"] >= 12.0 or r["captured"]
    assert all(v > 0.3 for v in r["path_length_m"].values()), r["path_length_m"]  # commands crossed TLS


CHILD = """
import sys, time, zenoh
from agent.transport.session import make_zenoh_config
from agent.transport.zenoh_bus import ZenohBus
from agent.protocol.messages import RobotState
from agent.types import Pose2, Role, RobotId

s = zenoh.open(make_zenoh_config(connect=[sys.argv[1]], no_multicast_scouting=True))
bus = ZenohBus(s, "sec", RobotId(Role.PURSUER, 2))
for k in range(1200):  # an agent's loop: its state every tick
    bus.publish(RobotState(bus.me, k * 0.1, Pose2(1.0, 2.0, 0.0), 0.0, 0.0, "search"))
    time.sleep(0.1)
"""


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_a_frozen_agent_is_lost_by_the_heartbeat_within_2_s_and_by_its_lease_later() -> None:
    """SIGSTOP of a pursuer's process (its socket stays open, its token lives): the heartbeat
    (:func:`fresh_peers` on the states the bus brings, the agent's own clock) loses it within
    2 s; Zenoh's lease (the team's 3 s) then withdraws its token."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(make_zenoh_config(listen=[ep], no_multicast_scouting=True))
    bus = ZenohBus(session, G, P1)
    child = subprocess.Popen([sys.executable, "-c", CHILD, ep], cwd=REPO)
    stale_s = TeamTiming().peer_stale_s
    peers = Peers()
    try:
        def tick() -> tuple[Peers, list[RobotId]]:
            nonlocal peers
            box = bus.drain()
            now = time.monotonic()
            for m in box.messages:
                if isinstance(m, RobotState):  # what fold_messages keeps of a peer's state
                    states, seen = {**peers.states, m.sender: m}, {**peers.seen_s, m.sender: now}
                    peers = Peers(states, seen, (), peers.lost)
            peers = fresh_peers(peers, now, stale_s)
            return peers, list(box.lost)

        assert wait_until(lambda: bool(tick()[0].fresh), 15.0)
        time.sleep(0.5)
        t_stop = time.monotonic()
        child.send_signal(signal.SIGSTOP)
        assert wait_until(lambda: P2 in tick()[0].lost, 3.0)
        heartbeat_s = time.monotonic() - t_stop
        assert heartbeat_s < 2.0, heartbeat_s
        assert wait_until(lambda: P2 in tick()[1], 6.0)  # the lease: the token goes too
        lease_s = time.monotonic() - t_stop
        assert heartbeat_s < lease_s < 4.5, lease_s
        print(f"frozen agent lost by the heartbeat after {heartbeat_s:.2f} s, its token {lease_s:.2f} s")
    finally:
        child.kill()
        child.wait(timeout=5)
        bus.close()


def test_through_the_routers_acl_an_insider_reaches_no_one_as_another(tmp_path: Path) -> None:
    """Robots that reach each other only through the base station's router (``base``; Zenoh
    clients here: a router does not relay between two peers, who link directly by gossip). The
    router applies the list to what robots send it: pursuer 2's put under pursuer 1's key
    reaches no one; its own state reaches pursuer 1 through the router."""
    pytest.importorskip("cryptography")
    names = ["base", "pursuer1", "pursuer2"]
    certs.make_team(tmp_path, certs.identities(names, [f"{n}=127.0.0.1" for n in names]), configs=False)
    seed = f"tls/127.0.0.1:{free_port()}"

    def open_as(name: str, listen: list[str], connect: list[str]) -> zenoh.Session:
        conf = certs.zenoh_config(name, names, str(tmp_path / name), listen=listen, connect=connect)
        if name != "base":
            conf["mode"] = "client"
        return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))

    base = open_as("base", [seed], [])
    p1, p2 = open_as("pursuer1", [], [seed]), open_as("pursuer2", [], [seed])
    heard: list[str] = []
    sub = p1.declare_subscriber(f"pe/{G}/**", lambda s: heard.append(str(s.key_expr)))
    try:
        assert wait_until(lambda: bool(list(p1.info.routers_zid()) and list(p2.info.routers_zid())), 10.0)
        honest, forged = keys.robot_topic(G, P2, "state"), keys.robot_topic(G, P1, "state")
        deadline = time.monotonic() + 5.0
        while honest not in heard and time.monotonic() < deadline:
            p2.put(forged, b"x")
            p2.put(honest, b"x")
            time.sleep(0.05)
        time.sleep(0.2)
        assert honest in heard and forged not in heard
    finally:
        sub.undeclare()
        for s in (p1, p2, base):
            s.close()


@pytest.mark.parametrize(
    ("extra", "says"),
    [(["--lockstep"], "--tls makes throw-away"), (["--zenoh-config", "x.json5"], "drop --zenoh-config"),
     (["--world-only"], "--tls makes throw-away")],
)
def test_tls_is_for_a_whole_game_with_its_own_configs(
    extra: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from agent.cli import main

    assert main(["--sim", "--tls", *extra]) == 2
    assert says in capsys.readouterr().err
