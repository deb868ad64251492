"""CARMEN log reader (``.clf``, ``.log``, ``.gfs.log``): laser scans and odometry poses.

Reads ``FLASER`` (old front laser: 180 deg in front, pose twice), ``ROBOTLASER1`` (explicit
geometry, laser and robot pose) and ``ODOM`` lines; ``PARAM`` lines are kept as strings and
everything else is skipped. Every message ends in ``ipc_timestamp hostname logger_timestamp``;
``stamp_s`` is the ipc timestamp, the one relations files refer to. Readings at or above
``no_return_m`` (the SICK's 81.83/81.91 m "nothing seen" value) are flagged NO_RETURN.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from agent.types import BeamFlag, LaserScan, Pose2, readonly

NO_RETURN_M = 80.0  # below the 81.83 / 81.91 m no-return values of the Freiburg logs


class CarmenFormatError(ValueError):
    """A line that names a known message type but cannot be parsed."""


@dataclass(frozen=True, slots=True)
class CarmenLaser:
    """One laser message: the scan, the raw odometry pose at scan time (``odom``) and the
    message's first pose (``pose``: the corrected pose in corrected logs, else odometry)."""

    stamp_s: float
    logger_stamp_s: float
    scan: LaserScan
    odom: Pose2
    pose: Pose2


@dataclass(frozen=True, slots=True)
class CarmenOdom:
    """One ``ODOM`` message: pose, translational (m/s) and rotational (rad/s) velocity."""

    stamp_s: float
    logger_stamp_s: float
    pose: Pose2
    v_mps: float
    w_radps: float


@dataclass(frozen=True, slots=True)
class CarmenLog:
    """All laser and odometry messages of a log, in file order."""

    lasers: tuple[CarmenLaser, ...]
    odometry: tuple[CarmenOdom, ...]
    params: dict[str, str] = field(default_factory=dict)


def _pose(f: list[str], i: int) -> Pose2:
    return Pose2(float(f[i]), float(f[i + 1]), float(f[i + 2]))


def _scan(ranges: NDArray[np.float64], start: float, step: float, stamp: float,
          no_return_m: float, max_range_m: float, mount: Pose2) -> LaserScan:
    flags = np.where(ranges >= no_return_m, BeamFlag.NO_RETURN, BeamFlag.OK).astype(np.uint8)
    flags.flags.writeable = False
    ranges = np.where(flags == BeamFlag.NO_RETURN, max_range_m, ranges)
    return LaserScan(stamp, start, step, readonly(ranges), max_range_m, flags, mount)


def parse_message(
    line: str, *, no_return_m: float = NO_RETURN_M, laser_offset: Pose2 | None = None
) -> CarmenLaser | CarmenOdom | tuple[str, str] | None:
    """One log line as a laser or odometry message, a ``(name, value)`` PARAM pair, or None
    for comments and message types this reader does not use."""
    f = line.split()
    if not f or f[0].startswith("#"):
        return None
    kind = f[0]
    try:
        if kind == "FLASER":
            n = int(f[1])
            ranges = np.array(f[2 : 2 + n], dtype=np.float64)
            step = math.pi / (n - 1) if n % 2 else math.pi / n
            pose, odom = _pose(f, 2 + n), _pose(f, 5 + n)
            scan = _scan(ranges, -math.pi / 2.0, step, float(f[-3]), no_return_m,
                         no_return_m, laser_offset or Pose2(0.0, 0.0, 0.0))
            return CarmenLaser(float(f[-3]), float(f[-1]), scan, odom, pose)
        if kind == "ROBOTLASER1":
            start, res, max_r = float(f[2]), float(f[4]), float(f[5])
            n = int(f[8])
            ranges = np.array(f[9 : 9 + n], dtype=np.float64)
            i = 9 + n
            i += 1 + int(f[i])  # remission values
            laser, robot = _pose(f, i), _pose(f, i + 3)
            mount = robot.inverse().compose(laser)
            scan = _scan(ranges, start, res, float(f[-3]), min(no_return_m, max_r), max_r,
                         mount)
            return CarmenLaser(float(f[-3]), float(f[-1]), scan, robot, robot)
        if kind == "ODOM":
            return CarmenOdom(float(f[-3]), float(f[-1]), _pose(f, 1), float(f[4]), float(f[5]))
        if kind == "PARAM":
            return (f[1], " ".join(f[2:-3] if len(f) >= 6 else f[2:]))
    except (IndexError, ValueError) as e:
        raise CarmenFormatError(f"bad {kind} message: {e}") from e
    return None


def iter_carmen(
    lines: Iterable[str], *, no_return_m: float = NO_RETURN_M
) -> Iterator[CarmenLaser | CarmenOdom | tuple[str, str]]:
    """Messages of a log in order. A ``robot_frontlaser_offset`` PARAM (metres forward) sets
    the FLASER mount for the scans after it."""
    offset: Pose2 | None = None
    for lineno, line in enumerate(lines, start=1):
        try:
            msg = parse_message(line, no_return_m=no_return_m, laser_offset=offset)
        except CarmenFormatError as e:
            raise CarmenFormatError(f"line {lineno}: {e}") from e
        if msg is None:
            continue
        if isinstance(msg, tuple) and msg[0] == "robot_frontlaser_offset":
            offset = Pose2(float(msg[1].split()[0]), 0.0, 0.0)
        yield msg


def read_carmen(
    source: str | Path | Iterable[str], *, max_lasers: int | None = None,
    no_return_m: float = NO_RETURN_M,
) -> CarmenLog:
    """Read a log file (or an iterable of its lines), stopping after ``max_lasers`` scans."""
    lasers: list[CarmenLaser] = []
    odom: list[CarmenOdom] = []
    params: dict[str, str] = {}

    def run(lines: Iterable[str]) -> None:
        for msg in iter_carmen(lines, no_return_m=no_return_m):
            if isinstance(msg, CarmenLaser):
                lasers.append(msg)
                if max_lasers is not None and len(lasers) >= max_lasers:
                    return
            elif isinstance(msg, CarmenOdom):
                odom.append(msg)
            else:
                params[msg[0]] = msg[1]

    if isinstance(source, str | Path):
        with open(source, encoding="ascii", errors="replace") as fh:
            run(fh)
    else:
        run(source)
    return CarmenLog(tuple(lasers), tuple(odom), params)
