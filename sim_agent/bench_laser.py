"""Benchmark the SICK LMS driver: telegram decode throughput and scan delivery delay.

Decode throughput feeds a stream of 0xB0 telegrams (361 values, 180°/0.5°, mm) through
``TelegramReader`` (framing + CRC) and ``decode_measurements``. Delivery delay runs the real
driver against the emulator over loopback TCP and measures, per scan, the time from the
emulator finishing writing the telegram's last byte to ``driver.poll()`` returning it
(the reader thread's wake-up, framing, CRC, decoding, the queue and the poll loop).

    python -m sim_agent.bench_laser [--scans 200] [--speedup 10] [--baud 38400]
"""

from __future__ import annotations

import argparse
import math
import statistics
import threading
import time
from collections.abc import Sequence

import numpy as np

from agent.core.types import LaserScan, Odometry, Pose2
from agent.drivers.sick_lms import (
    BAUD_MODES,
    SickLmsConfig,
    SickLmsDriver,
    TelegramReader,
    Units,
    Variant,
    decode_measurements,
    encode_measurements,
    encode_ranges,
)
from sim_agent.sick_emulator import SickLmsEmulator, scan_period_s

VARIANT = Variant(180, 50)


class _Room:
    """SimRobotPort stand-in: a fixed room-like 1° scan around the robot."""

    name = "bench/1"

    def __init__(self) -> None:
        bearings = np.radians(np.arange(-180, 180))
        ranges = np.minimum(4.0 / np.maximum(np.abs(np.cos(bearings)), 1e-3), 7.5)
        self._scan = LaserScan(0.0, -math.pi, math.radians(1.0), ranges, 8.0)

    def command(self, v_mps: float, w_radps: float) -> None:
        pass

    def latest_odometry(self) -> Odometry:
        return Odometry(0.0, Pose2(0.0, 0.0, 0.0), 0.0, 0.0)

    def latest_scan(self) -> LaserScan | None:
        return self._scan

    def truth(self) -> Pose2:
        return Pose2(0.0, 0.0, 0.0)


def bench_decode(n_scans: int) -> tuple[float, float]:
    """Scans per second through reader + decoder, and through the decoder alone."""
    rng = np.random.default_rng(0)
    ranges = rng.uniform(0.2, 8.5, VARIANT.values)
    telegram = encode_measurements(encode_ranges(ranges, Units.MM), Units.MM)
    stream = telegram * n_scans
    reader = TelegramReader({0x80})
    t0 = time.perf_counter()
    decoded = 0
    for i in range(0, len(stream), 4096):
        for tel in reader.feed(stream[i : i + 4096]):
            decode_measurements(tel, 0x00, VARIANT)
            decoded += 1
    full = decoded / (time.perf_counter() - t0)
    (tel,) = TelegramReader().feed(telegram)
    t0 = time.perf_counter()
    for _ in range(n_scans):
        decode_measurements(tel, 0x00, VARIANT)
    return full, n_scans / (time.perf_counter() - t0)


def bench_delay(n_scans: int, baud: int, speedup: float, poll_s: float) -> list[float]:
    """Per-scan delay (s) from the emulator's last byte to the scan leaving ``poll()``."""
    sent: list[float] = []
    lock = threading.Lock()

    def on_sent(_seq: int, t: float) -> None:
        with lock:
            sent.append(t)

    emu = SickLmsEmulator(_Room(), baud=baud, speedup=speedup, on_scan_sent=on_sent)
    emu.start_tcp()
    cfg = SickLmsConfig(port=emu.url, baud=baud, settle_s=0.01, queue_size=n_scans + 16, reply_timeout_s=0.5)
    driver = SickLmsDriver(cfg)
    polled: list[float] = []
    try:
        driver.wait_ready(30.0)
        deadline = time.monotonic() + 60.0 + n_scans * scan_period_s(VARIANT, baud) / speedup
        while len(polled) < n_scans and time.monotonic() < deadline:
            scans = driver.poll()
            now = time.monotonic()
            polled += [now] * len(scans)
            time.sleep(poll_s)
        time.sleep(0.05)  # let the emulator thread report its last send times
        if driver.stats().dropped_scans:
            raise RuntimeError("scans were dropped; the delay pairing would be wrong")
    finally:
        driver.close()
        emu.stop()
    with lock:
        return [t_poll - t_sent for t_poll, t_sent in zip(polled, sent, strict=False)]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sim_agent.bench_laser",
        description=(
            "SICK LMS 2xx benchmark. (1) Decode throughput: 361-value 0xB0 telegrams through "
            "TelegramReader (framing, CRC) and decode_measurements, in scans/s. (2) Delivery "
            "delay: the driver against the emulator over loopback TCP; per scan, the time from "
            "the emulator writing the telegram's last byte to driver.poll() returning the scan "
            "(median, p99, max). The poll loop's own sleep is part of the delay."
        ),
    )
    parser.add_argument("--decode-scans", type=int, default=2000, help="telegrams to decode")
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
        help="divide the emulator's pacing (more scans per second; the delay per scan "
        "does not depend on it because each telegram is written in one piece)",
    )
    parser.add_argument("--poll-ms", type=float, default=0.2, help="sleep between driver.poll() calls")
    args = parser.parse_args(argv)

    full, decode_only = bench_decode(args.decode_scans)
    print(f"SICK LMS 2xx, {VARIANT.values} values per scan ({VARIANT.fov_deg}°/0.5°, mm)")
    print(f"decode, reader (framing + CRC) + decode_measurements: {full:8.0f} scans/s")
    print(f"decode, decode_measurements alone:                    {decode_only:8.0f} scans/s")

    delays = bench_delay(args.scans, args.baud, args.speedup, args.poll_ms / 1e3)
    delays_ms = [d * 1e3 for d in delays]
    rate = args.speedup / scan_period_s(VARIANT, args.baud)
    p99 = float(np.percentile(delays_ms, 99))
    print(
        f"delivery delay, last byte -> poll() over loopback TCP ({len(delays_ms)} scans, "
        f"{args.baud} baud pacing x{args.speedup:g} = {rate:.1f} scans/s, poll every "
        f"{args.poll_ms:g} ms): median {statistics.median(delays_ms):.2f} ms, "
        f"p99 {p99:.2f} ms, max {max(delays_ms):.2f} ms"
    )


if __name__ == "__main__":
    main()
