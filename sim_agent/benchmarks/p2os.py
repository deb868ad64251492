"""Benchmark the P2OS driver: SIP decode rate, handshake time and command-to-SIP latency.

1. SIP decode rate (packets/s): a byte stream of standard SIPs from a robot driving an arc
   (MobileSim's SIP layout, with its 16 sonar readings and without sonar as this project's
   emulator sends it) goes through ``PacketReader.feed`` (framing, checksum) and
   ``decode_sip``, in reads of several sizes: a serial port hands over a few bytes per read,
   a socket whole cycles.
2. Handshake time (ms): ``P2osBase.connect()`` against ``sim_agent.emulators.p2os`` over
   loopback TCP, from opening the port to the first SIP whose flags say the motors are
   enabled (SYNC0/1/2, OPEN, ENABLE, then the first SIP cycle); median and max over N
   connects. It includes one SIP period, the emulator's first SIP comes that long after OPEN.
3. Command-to-SIP latency (ms): from ``command_velocity()`` to the first SIP whose wheel
   speeds show the new velocity; median, p99 and max over N commands. The emulated robot
   takes a command at once, so this is the driver's send path (including its coalescing of
   commands less than ``min_command_interval_s`` apart), the wait for the emulator's next SIP
   cycle (uniform in 0..period, as each command is issued at a random phase) and the
   driver's receive path. Split in two at the moment the emulator received the command.

Loopback TCP has no line time: at 9600 baud a 41-byte SIP takes 43 ms, an 89-byte one 93 ms.
MobileSim also spends a 100 ms cycle per SYNC and applies commands at its next cycle
(see mobilesim.md).

    python -m sim_agent.benchmarks.p2os [--packets 20000] [--connects 20] [--commands 200]
"""

from __future__ import annotations

import argparse
import math
import random
import statistics
import sys
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from agent.drivers.p2os import P2osBase
from agent.drivers.p2os_link import P2osConfig
from agent.types import LaserScan, Odometry, Pose2
from agent.wire.p2os import SIP_TYPES, Cmd, PacketReader, PacketType, build_packet
from agent.wire.p2os_sip import Sip, decode_sip
from sim_agent.emulators.p2os import P2osEmulator
from sim_agent.emulators.p2os_robot_side import encode_sip

CHUNKS = (8, 64, 4096)
"""Read sizes in bytes for the decode benchmark."""


class _InstantRobot:
    """SimRobotPort stand-in: a robot that takes each velocity command at once, at rest."""

    name = "bench/1"

    def __init__(self) -> None:
        self._v = self._w = 0.0

    def command(self, v_mps: float, w_radps: float) -> None:
        self._v, self._w = v_mps, w_radps

    def latest_odometry(self) -> Odometry:
        return Odometry(time.monotonic(), Pose2(0.0, 0.0, 0.0), self._v, self._w, battery_v=12.9)

    def latest_scan(self) -> LaserScan | None:
        return None

    def truth(self) -> Pose2:
        return Pose2(0.0, 0.0, 0.0)


def _progress(text: str) -> None:
    """One overwritten status line on a terminal's stderr; nothing when stderr is redirected."""
    if sys.stderr.isatty():
        print(f"\r{text:<60}", end="", file=sys.stderr, flush=True)


def sip_stream(n_packets: int, sonar: bool) -> tuple[bytes, int]:
    """``n_packets`` framed SIPs of a robot on a 2 m arc at 0.4 m/s (1000 distinct, repeated).

    Returns the stream and the size of one packet in bytes.
    """
    rng = np.random.default_rng(0)
    packets = []
    for k in range(1000):
        a = 0.2 * k * 0.1  # 0.2 rad/s, one SIP per 100 ms
        sonars = tuple((i, int(rng.integers(500, 18658))) for i in range(16)) if sonar else ()
        sip = Sip(
            packet_type=PacketType.SIP_MOVING,
            x_raw=round(2000.0 * math.sin(a) / 0.84) & 0x7FFF,
            y_raw=round(2000.0 * (1.0 - math.cos(a)) / 0.84) & 0x7FFF,
            theta_raw=(round(a * 4096 / (2 * math.pi)) + 2048) % 4096 - 2048,
            left_raw=380,
            right_raw=420,
            battery_dv=129,
            flags=0x1F if sonar else 0x01,
            sonars=sonars,
            grip_state=0, anport=0, analog_raw=0, digin=0xFF, digout=0xFF, battery_x10=129,
            charge_state=0, rot_vel_x10=115, fault_flags=0, lat_vel_raw=0, temperature_c=-127,
            state_of_charge=0,
        )  # fmt: skip
        packets.append(build_packet(encode_sip(sip)))
    sizes = {len(p) for p in packets}
    assert len(sizes) == 1
    return b"".join(packets[k % len(packets)] for k in range(n_packets)), sizes.pop()


def bench_decode(stream: bytes, chunk: int, n_packets: int) -> float:
    """Packets per second through PacketReader.feed + decode_sip, ``chunk`` bytes a read."""
    reads = [stream[i : i + chunk] for i in range(0, len(stream), chunk)]
    reader = PacketReader()
    decoded = 0
    t0 = time.perf_counter()
    for data in reads:
        for payload in reader.feed(data):
            decode_sip(payload)
            decoded += 1
    elapsed = time.perf_counter() - t0
    if decoded != n_packets or reader.bad_checksum or reader.bad_length:
        raise RuntimeError(f"decoded {decoded} of {n_packets} SIPs")
    return decoded / elapsed


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.005)


def _received_at(emu: P2osEmulator, since_s: float, number: int, value: int) -> float:
    """When the emulator received the first command ``number`` with ``value`` after ``since_s``."""
    return next(t for t, c in emu.stats().recent if t >= since_s and c.number == number and c.value == value)


def _handshake_once(emu: P2osEmulator) -> tuple[float, float, float]:
    """One connect (s): to the motors-enabled SIP, to ENABLE 1 at the emulator, the rest."""
    base = P2osBase(P2osConfig(emu.url))
    enabled: list[float] = []

    def on_sip(payload: bytes, stamp_s: float) -> None:
        if not enabled and decode_sip(payload).motors_enabled:
            enabled.append(stamp_s)

    base.connection.subscribe(SIP_TYPES, on_sip)
    try:
        t0 = base.connection.now()
        base.connect()
        _wait(lambda: bool(enabled), 2.0, "a motors-enabled SIP")
        t_enable = _received_at(emu, t0, Cmd.ENABLE, 1)
    finally:
        base.close()
    _wait(lambda: not emu.stats().client_connected, 2.0, "the emulator to free its port")
    return enabled[0] - t0, t_enable - t0, enabled[0] - t_enable


def bench_handshake(n: int, sip_period_s: float) -> tuple[list[float], ...]:
    """Per connect (s): connect() -> motors-enabled SIP, connect() -> emulator has ENABLE 1,
    ENABLE 1 -> that SIP at the driver (mostly the wait for the first SIP cycle after OPEN)."""
    runs = []
    with P2osEmulator(_InstantRobot(), sip_period_s=sip_period_s) as emu:
        for k in range(n):
            _progress(f"handshake {k + 1}/{n}")
            runs.append(_handshake_once(emu))
    return tuple(list(column) for column in zip(*runs, strict=True))


class _SipLog:
    """Receive time and wheel speeds (mm/s) of every SIP, for waiting on a command's effect."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._sips: list[tuple[float, int, int]] = []

    def __len__(self) -> int:
        with self._cond:
            return len(self._sips)

    def on_sip(self, payload: bytes, stamp_s: float) -> None:
        sip = decode_sip(payload)
        with self._cond:
            self._sips.append((stamp_s, sip.left_raw, sip.right_raw))
            self._cond.notify_all()

    def first_showing(self, mmps: int, start: int, timeout_s: float) -> float:
        """Receive time of the first SIP from index ``start`` on with both wheels at ``mmps``."""

        def found() -> float | None:
            return next((t for t, lw, rw in self._sips[start:] if lw == rw == mmps), None)

        with self._cond:
            if not self._cond.wait_for(lambda: found() is not None, timeout=timeout_s):
                raise RuntimeError(f"no SIP showed {mmps} mm/s within {timeout_s} s")
            t = found()
        assert t is not None
        return t


def bench_latency(n: int, sip_period_s: float, seed: int) -> tuple[list[float], ...]:
    """Per command (s): call -> SIP showing it, call -> robot has it, robot has it -> SIP."""
    rng = random.Random(seed)
    log = _SipLog()
    total: list[float] = []
    to_robot: list[float] = []
    to_sip: list[float] = []
    with (
        P2osEmulator(_InstantRobot(), sip_period_s=sip_period_s) as emu,
        P2osBase.open(P2osConfig(emu.url)) as base,
    ):
        base.connection.subscribe(SIP_TYPES, log.on_sip)
        for k in range(n):
            if k % 10 == 0:
                _progress(f"latency {k}/{n}")
            mmps = 100 * (1 + k % 4)  # consecutive commands always differ
            time.sleep(rng.uniform(0.0, sip_period_s))  # a random phase in the SIP cycle
            start = len(log)
            t0 = base.connection.now()
            base.command_velocity(mmps / 1000.0, 0.0)
            t_sip = log.first_showing(mmps, start, 2.0)
            t_rx = _received_at(emu, t0, Cmd.VEL, mmps)
            total.append(t_sip - t0)
            to_robot.append(t_rx - t0)
            to_sip.append(t_sip - t_rx)
        base.stop()
    return total, to_robot, to_sip


def _ms(values: Sequence[float]) -> tuple[float, float, float]:
    ms = [v * 1000.0 for v in values]
    return statistics.median(ms), float(np.percentile(ms, 99)), max(ms)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sim_agent.benchmarks.p2os",
        description=(
            "P2OS driver benchmark. (1) SIP decode rate: standard SIPs (MobileSim layout, with "
            "and without 16 sonar readings) through PacketReader.feed (framing, checksum) and "
            "decode_sip, fed in reads of 8, 64 and 4096 bytes; packets/s. (2) Handshake time: "
            "P2osBase.connect() against the P2OS emulator over loopback TCP, until the first SIP "
            "with the motors-enabled flag; ms, median and max (includes the first SIP period "
            "after OPEN). (3) Command-to-SIP latency: command_velocity() until the first SIP "
            "whose wheel speeds show the command; ms, median, p99 and max, also split at the "
            "moment the emulator received the command. No serial line time over TCP."
        ),
    )
    parser.add_argument("--packets", type=int, default=20_000, help="SIPs per decode run")
    parser.add_argument("--connects", type=int, default=20, help="connects for the handshake time")
    parser.add_argument("--commands", type=int, default=200, help="commands for the latency")
    parser.add_argument(
        "--sip-period-ms",
        type=float,
        default=100.0,
        help="the emulator's SIP cycle (100 ms on P2OS and MobileSim)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the command phases")
    args = parser.parse_args(argv)
    period_s = args.sip_period_ms / 1000.0

    rows = []
    for sonar in (False, True):
        stream, size = sip_stream(args.packets, sonar)
        for chunk in CHUNKS:
            _progress(f"decode, {size}-byte SIPs, {chunk}-byte reads")
            rows.append((size, sonar, chunk, bench_decode(stream, chunk, args.packets)))
    handshake = bench_handshake(args.connects, period_s)
    latency = bench_latency(args.commands, period_s, args.seed)
    _progress("")
    if sys.stderr.isatty():
        print("\r", end="", file=sys.stderr)

    print(f"SIP decode, PacketReader.feed + decode_sip ({args.packets} SIPs per run)")
    print(f"  {'SIP':<26} {'read size':>10} {'packets/s':>12}")
    for size, sonar, chunk, rate in rows:
        kind = f"{size} bytes, {'16 sonars' if sonar else 'no sonar'}"
        print(f"  {kind:<26} {chunk:>8} B {rate:>12,.0f}")
    print(f"\nAgainst the P2OS emulator over loopback TCP, SIP every {args.sip_period_ms:g} ms")
    print(f"  {'ms':<44} {'n':>4} {'median':>8} {'p99':>8} {'max':>8}")
    labels = (
        "handshake: connect() -> motors-enabled SIP",
        "  connect() -> emulator has ENABLE 1",
        "  ENABLE 1 -> first SIP at the driver",
        "command -> first SIP showing it",
        "  command -> emulator has it",
        "  emulator has it -> SIP at the driver",
    )
    for k, (label, values) in enumerate(zip(labels, (*handshake, *latency), strict=True)):
        med, p99, top = _ms(values)
        p99_text = f"{p99:8.1f}" if k >= 3 else f"{'':>8}"  # handshake: median and max only
        print(f"  {label:<44} {len(values):>4} {med:8.1f} {p99_text} {top:8.1f}")
    deferred = sum(d > 0.005 for d in latency[1])
    interval_ms = P2osConfig("").min_command_interval_s * 1000.0
    print(
        f"  coalesced: {deferred} of {len(latency[1])} commands came less than {interval_ms:g} ms "
        f"after a velocity packet\n  and went out at the reader's next tick (> 5 ms after "
        f"command_velocity())"
    )


if __name__ == "__main__":
    main()
