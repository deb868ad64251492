"""Benchmark the SICK LMS driver: decode throughput, scan rate and scan delivery delay.

Decode throughput feeds a stream of 0xB0 telegrams (361 values, 180°/0.5°, mm) through
``TelegramReader`` (framing + CRC) and ``decode_measurements``, in reads of several sizes
(a serial port hands over a few bytes per read at 38400 baud, a socket whole telegrams).
Scan rate runs the real driver against the emulator over loopback TCP in real time and
compares the scans per second it parses with what the line allows. Delivery delay measures,
per scan, the time from the emulator finishing writing the telegram's last byte to
``driver.poll()`` returning it (the reader thread's wake-up, framing, CRC, decoding, the
queue and the poll loop); each polled scan is matched to its telegram by a sequence number
the test room writes into the range straight ahead, so a lost scan cannot shift the pairs.

    python -m sim_agent.benchmarks.laser [--scans 200] [--speedup 10] [--baud 38400]
"""

from __future__ import annotations

import argparse
import math
import statistics
import threading
import time
from collections.abc import Sequence
from typing import Final

import numpy as np

from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver
from agent.types import LaserScan, Odometry, Pose2
from agent.wire.sick_lms import BAUD_MODES, Units, Variant, decode_measurements
from agent.wire.sick_telegram import TelegramReader
from sim_agent.emulators.sick_lms import SickLmsEmulator, scan_period_s
from sim_agent.emulators.sick_lms_sensor_side import encode_measurements, encode_ranges

VARIANT = Variant(180, 50)


MARKS: Final = 5000
"""Sequence numbers modulo this are written into the range straight ahead (1 m + 1 mm each)."""


class _Room:
    """SimRobotPort stand-in: a fixed room-like 1° scan around the robot.

    The range straight ahead carries the number of scans taken so far (the emulator takes
    one per telegram, numbered like its ``on_scan_sent`` callback), see :func:`mark_of`.
    """

    name = "bench/1"

    def __init__(self) -> None:
        bearings = np.radians(np.arange(-180, 180))
        self._ranges = np.minimum(4.0 / np.maximum(np.abs(np.cos(bearings)), 1e-3), 7.5)
        self._ahead = 180  # index of bearing 0
        self.taken = 0

    def command(self, v_mps: float, w_radps: float) -> None:
        pass

    def latest_odometry(self) -> Odometry:
        return Odometry(0.0, Pose2(0.0, 0.0, 0.0), 0.0, 0.0)

    def latest_scan(self) -> LaserScan | None:
        self.taken += 1
        ranges = self._ranges.copy()
        ranges[self._ahead] = 1.0 + 0.001 * (self.taken % MARKS)
        return LaserScan(0.0, -math.pi, math.radians(1.0), ranges, 8.0)

    def truth(self) -> Pose2:
        return Pose2(0.0, 0.0, 0.0)


def mark_of(scan: LaserScan) -> int:
    """The sequence number (modulo :data:`MARKS`) a :class:`_Room` scan carries."""
    ahead = round(-scan.angle_min_rad / scan.angle_increment_rad)
    return round(float(scan.ranges_m[ahead]) * 1000.0) - 1000


def bench_decode(n_scans: int, chunk: int) -> float:
    """Scans per second through reader (framing + CRC) + decoder, fed ``chunk`` bytes a read."""
    rng = np.random.default_rng(0)
    telegrams = [
        encode_measurements(encode_ranges(rng.uniform(0.2, 8.5, VARIANT.values), Units.MM), Units.MM)
        for _ in range(16)
    ]
    stream = b"".join(telegrams[i % len(telegrams)] for i in range(n_scans))
    reader = TelegramReader({0x80})
    t0 = time.perf_counter()
    decoded = 0
    for i in range(0, len(stream), chunk):
        for tel in reader.feed(stream[i : i + chunk]):
            decode_measurements(tel, 0x00, VARIANT)
            decoded += 1
    elapsed = time.perf_counter() - t0
    if decoded != n_scans or reader.crc_errors or reader.framing_errors:
        raise RuntimeError(f"decoded {decoded} of {n_scans} telegrams")
    return decoded / elapsed


def bench_decode_only(n_scans: int) -> float:
    """Scans per second through decode_measurements alone (telegram already framed)."""
    telegram = encode_measurements(encode_ranges(np.full(VARIANT.values, 3.0), Units.MM), Units.MM)
    (tel,) = TelegramReader().feed(telegram)
    t0 = time.perf_counter()
    for _ in range(n_scans):
        decode_measurements(tel, 0x00, VARIANT)
    return n_scans / (time.perf_counter() - t0)


def run_driver(
    n_scans: int, baud: int, speedup: float, poll_s: float
) -> tuple[dict[int, float], list[tuple[float, LaserScan]]]:
    """The driver against the emulator over loopback TCP until ``n_scans`` were polled.

    Returns the emulator's send time of each telegram by sequence number (modulo
    :data:`MARKS`) and each polled scan with the time ``poll()`` returned it.
    """
    sent: dict[int, float] = {}
    lock = threading.Lock()

    def on_sent(seq: int, t: float) -> None:
        with lock:
            sent[seq % MARKS] = t

    emu = SickLmsEmulator(_Room(), baud=baud, speedup=speedup, on_scan_sent=on_sent)  # type: ignore[arg-type]
    emu.start_tcp()
    cfg = SickLmsConfig(
        port=emu.url,
        baud=baud,
        fov_deg=VARIANT.fov_deg,
        resolution_deg=VARIANT.resolution_cdeg / 100,
        settle_s=0.01,
        queue_size=n_scans + 16,
        reply_timeout_s=0.5,
    )
    driver = SickLmsDriver(cfg)
    polled: list[tuple[float, LaserScan]] = []
    try:
        driver.wait_ready(30.0)
        deadline = time.monotonic() + 60.0 + n_scans * scan_period_s(VARIANT, baud) / speedup
        while len(polled) < n_scans and time.monotonic() < deadline:
            scans = driver.poll()
            now = time.monotonic()
            polled += [(now, scan) for scan in scans]
            time.sleep(poll_s)
        time.sleep(0.05)  # let the emulator thread report its last send times
        stats = driver.stats()
    finally:
        driver.close()
        emu.stop()
    if len(polled) < n_scans:
        raise RuntimeError(f"only {len(polled)} of {n_scans} scans arrived")
    if stats.dropped_scans or stats.decode_errors or stats.crc_errors:
        raise RuntimeError(f"scans were lost: {stats}")
    with lock:
        return dict(sent), polled[:n_scans]


def delays_s(sent: dict[int, float], polled: list[tuple[float, LaserScan]]) -> list[float]:
    """Per scan: poll() time minus the emulator's send time of the same telegram.

    The send time is taken when the emulator's write returns, by then the driver may
    already have the scan: a delay can come out a few microseconds below zero.
    """
    out = []
    for t_poll, scan in polled:
        t_sent = sent.get(mark_of(scan))
        if t_sent is None or not -0.005 <= t_poll - t_sent < 1.0:
            raise RuntimeError(f"scan {mark_of(scan)} does not match a sent telegram")
        out.append(t_poll - t_sent)
    return out


def rate_hz(polled: list[tuple[float, LaserScan]]) -> float:
    """Scans per second parsed over the run (first to last poll)."""
    return (len(polled) - 1) / (polled[-1][0] - polled[0][0])


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sim_agent.benchmarks.laser",
        description=(
            "SICK LMS 2xx benchmark. (1) Decode throughput: 361-value 0xB0 telegrams through "
            "TelegramReader (framing, CRC) and decode_measurements, in scans/s, fed in reads of "
            "4096, 64 and 1 bytes. (2) Scan rate: the driver against the emulator over loopback "
            "TCP in real time, scans/s parsed against the rate the line allows. (3) Delivery "
            "delay: per scan, the time from the emulator writing the telegram's last byte to "
            "driver.poll() returning the scan (median, p99, max). The poll loop's own sleep is "
            "part of the delay."
        ),
    )
    parser.add_argument("--decode-scans", type=int, default=2000, help="telegrams to decode per read size")
    parser.add_argument(
        "--rate-scans", type=int, default=16, help="scans for the real-time rate measurement (0: skip)"
    )
    parser.add_argument("--scans", type=int, default=200, help="scans for the delay benchmark")
    parser.add_argument(
        "--baud",
        type=int,
        default=38400,
        choices=sorted(BAUD_MODES),
        help="operating rate the emulator paces the stream at",
    )
    parser.add_argument(
        "--speedup",
        type=float,
        default=10.0,
        help="divide the emulator's pacing in the delay benchmark (more scans per second; the "
        "delay per scan does not depend on it because each telegram is written in one piece)",
    )
    parser.add_argument("--poll-ms", type=float, default=0.2, help="sleep between driver.poll() calls")
    args = parser.parse_args(argv)

    print(f"SICK LMS 2xx, {VARIANT.values} values per scan ({VARIANT.fov_deg}°/0.5°, mm)")
    for chunk in (4096, 64, 1):
        n = args.decode_scans if chunk >= 64 else max(1, args.decode_scans // 10)
        what = f"reader (framing + CRC) + decode_measurements, {chunk:4d}-byte reads:"
        print(f"decode, {what} {bench_decode(n, chunk):8.0f} scans/s")
    what = "decode_measurements alone:".ljust(len(what))
    print(f"decode, {what} {bench_decode_only(args.decode_scans):8.0f} scans/s")

    expected = 1.0 / scan_period_s(VARIANT, args.baud)
    if args.rate_scans >= 2:
        _, polled = run_driver(args.rate_scans, args.baud, 1.0, args.poll_ms / 1e3)
        print(
            f"scan rate at {args.baud} baud, real time ({len(polled)} scans): expected "
            f"{expected:.2f} scans/s, measured {rate_hz(polled):.2f} scans/s"
        )

    sent, polled = run_driver(args.scans, args.baud, args.speedup, args.poll_ms / 1e3)
    delays_ms = [d * 1e3 for d in delays_s(sent, polled)]
    p99 = float(np.percentile(delays_ms, 99))
    print(
        f"delivery delay, last byte -> poll() over loopback TCP ({len(delays_ms)} scans, "
        f"{args.baud} baud pacing x{args.speedup:g}: expected {expected * args.speedup:.1f} scans/s, "
        f"measured {rate_hz(polled):.1f}; poll every {args.poll_ms:g} ms): "
        f"median {statistics.median(delays_ms):.2f} ms, p99 {p99:.2f} ms, max {max(delays_ms):.2f} ms"
    )


if __name__ == "__main__":
    main()
