"""``pe-agent teleop``: drive one robot from the keyboard, through the agent's safety gate.

    pe-agent teleop --base /dev/pioneer0 --laser /dev/sicklms0
    pe-agent teleop --config /etc/pe-agent/pursuer1.toml --base /dev/pioneer0
    pe-agent teleop --base socket://127.0.0.1:8101 --laser mobilesim     (MobileSim, emulate)

It opens the robot's own ports (stop its ``pe-agent@`` service first: a serial port has one
owner) with the same drivers as robot mode, and every 100 ms sends the command of the key
held down through :func:`agent.navigation.safety.gate` with the laser's front clearance, so
the robot stops short of a wall as under the agent. Keys: ``w``/up forward, ``s``/down
back (slowly: nothing looks behind), ``a``/left and ``d``/right turn on the spot, ``+``/``-``
speed, space or ``x`` stop, ``q`` quit. Hold a key to keep going: when no driving key came
for ``timeout_s`` (a dead man, as ``teleop_twist_keyboard``'s key timeout) the robot stops.
A laser fault, a scan older than ``scan_stale_s`` or a base fault stops it too; without a
laser it only creeps (``blind_max_v_mps``).

When stdin is not a terminal, it reads one command per line instead: ``KEY [SECONDS]`` holds
the key that long (default: one time-out), e.g. ``printf 'w 2\\na 1\\n'``; end of input stops
the robot and quits. The key-to-command mapping is pure (:func:`key_command`,
:func:`on_key`, :func:`command_at`) and tested; the loop around it is the only I/O.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, TextIO, cast

from agent.config import Config, ConfigError, RobotConfig, load_config
from agent.errors import DriverError
from agent.navigation import safety
from agent.navigation.clearance import surroundings
from agent.navigation.move import NavConfig
from agent.types import LaserScan, Pose2, RobotId, Role

if TYPE_CHECKING:
    import curses

    from agent.maps.planning import PlanningGrid
    from agent.wiring import Drivers


@dataclass(frozen=True, slots=True)
class TeleopConfig:
    """Manual-driving limits and timing (SI units); clamped again by the robot's limits."""

    max_v_mps: float = 0.4  # walking pace: an operator next to the robot reacts in time
    max_w_radps: float = math.radians(60.0)  # turns slow enough to watch the laser's view swing
    max_reverse_mps: float = 0.15  # backing up is blind (the laser looks forward)
    blind_max_v_mps: float = 0.15  # no laser: no clearance check, so creep only
    speed_step: float = 0.1  # +/- change the speed by this fraction of the maximum
    start_speed: float = 0.5  # the speed setting at start, a fraction of the maximum
    timeout_s: float = 0.6  # dead man: longer than a terminal's key-repeat delay (250-500 ms)
    scan_stale_s: float = 0.5  # a scan older than this is no clearance: stop (LMS: 13-75 Hz)
    period_s: float = 0.1  # the P2OS cycle
    ready_s: float = 20.0  # scripted mode waits this long for the laser (an LMS boots in ~10 s)


DIRECTIONS: dict[str, tuple[float, float]] = {
    "w": (1.0, 0.0),
    "up": (1.0, 0.0),
    "s": (-1.0, 0.0),
    "down": (-1.0, 0.0),
    "a": (0.0, 1.0),
    "left": (0.0, 1.0),
    "d": (0.0, -1.0),
    "right": (0.0, -1.0),
}
"""Driving keys -> (forward, CCW turn) as signs; the speed setting scales them."""
STOP_KEYS = frozenset({" ", "space", "x", "stop"})
QUIT_KEYS = frozenset({"q", "quit"})
FASTER, SLOWER = frozenset({"+", "="}), frozenset({"-", "_"})


@dataclass(frozen=True, slots=True)
class TeleopState:
    """The speed setting (fraction of the maximum), the command asked for (m/s, rad/s) and
    when the last driving or stop key came (s, on the loop's clock)."""

    speed: float = TeleopConfig().start_speed
    command: tuple[float, float] = (0.0, 0.0)
    key_s: float = -math.inf
    quit: bool = False


def key_command(key: str, speed: float, cfg: TeleopConfig) -> tuple[float, float] | None:
    """The (v m/s, w rad/s) a key asks for at speed setting ``speed`` (0..1): zero for a stop
    key, None for a key that does not drive. Always within the teleop limits."""
    if key in STOP_KEYS:
        return 0.0, 0.0
    sign = DIRECTIONS.get(key)
    if sign is None:
        return None
    s = min(1.0, max(0.0, speed))
    v = sign[0] * s * cfg.max_v_mps
    v = max(-cfg.max_reverse_mps, min(cfg.max_v_mps, v))
    return v, sign[1] * s * cfg.max_w_radps


def on_key(state: TeleopState, key: str, now_s: float, cfg: TeleopConfig) -> TeleopState:
    """The state after one key press at ``now_s``."""
    if key in QUIT_KEYS:
        return replace(state, command=(0.0, 0.0), quit=True)
    if key in FASTER or key in SLOWER:
        step = cfg.speed_step if key in FASTER else -cfg.speed_step
        return replace(state, speed=round(min(1.0, max(cfg.speed_step, state.speed + step)), 6))
    cmd = key_command(key, state.speed, cfg)
    if cmd is None:
        return state
    return replace(state, command=cmd, key_s=now_s)


def command_at(state: TeleopState, now_s: float, cfg: TeleopConfig) -> tuple[float, float]:
    """What to drive at ``now_s``: the last key's command, zero once it is older than the
    dead-man time-out (or after quit)."""
    if state.quit or now_s - state.key_s > cfg.timeout_s:
        return 0.0, 0.0
    return state.command


def parse_line(line: str, cfg: TeleopConfig) -> tuple[str, float] | None:
    """One line of the non-terminal mode: ``KEY [SECONDS]`` -> (key, hold s); None if empty.
    Raises ValueError on a bad duration."""
    words = line.split()
    if not words:
        return None
    key = words[0].lower()
    hold = float(words[1]) if len(words) > 1 else cfg.timeout_s
    if not math.isfinite(hold) or hold < 0:
        raise ValueError(f"bad hold time {words[1]!r}")
    return key, hold


# -- the loop (I/O) ----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Status:
    """What one tick did, for the display."""

    asked: tuple[float, float]
    sent: tuple[float, float]
    clearance_m: float  # inf: nothing within the laser's range ahead, or no laser
    fault: str | None
    laser: bool
    odometry: Pose2 | None  # the base's odometric pose (from where it started)


_NAV = NavConfig()
_ME = RobotId(Role.WORLD, 0)  # teleop has no teammates: the gate's peer rules never apply


def front_clearance(scan: LaserScan, radius_m: float) -> float:
    """The laser's free distance ahead, as the agent computes it (no map needed)."""
    # watch_unmapped=False reads neither the pose nor the planning grid
    return surroundings(scan, None, cast("PlanningGrid", None), radius_m, _NAV, False).front_clearance_m


class Teleop:
    """The drivers, and the latest scan and odometric pose, which :meth:`tick` overwrites in
    place (the loop's I/O side: one owner, one thread); :meth:`tick` gates and sends one command."""

    def __init__(self, drivers: Drivers, robot: RobotConfig, cfg: TeleopConfig, clock: Callable[[], float]):
        self.drivers, self.robot, self.cfg, self.clock = drivers, robot, cfg, clock
        self.scan: LaserScan | None = None
        self.odometry: Pose2 | None = None

    def tick(self, state: TeleopState) -> Status:
        now = self.clock()
        asked = command_at(state, now, self.cfg)
        base, laser = self.drivers.base, self.drivers.laser
        readings = base.poll()
        if readings:
            self.odometry = readings[-1].pose
        fault = base.fault
        clearance = math.inf
        v, w = asked
        if laser is not None:
            scans = laser.poll()
            if scans:
                self.scan = scans[-1]
            if laser.fault:
                fault = fault or f"laser: {laser.fault}"
            elif self.scan is None or now - self.scan.stamp_s > self.cfg.scan_stale_s:
                fault = fault or "laser: no recent scan"
            if self.scan is not None:
                clearance = front_clearance(self.scan, self.robot.radius_m)
        else:
            v = min(v, self.cfg.blind_max_v_mps)
        sent = safety.gate(
            v,
            w,
            pose=Pose2(0.0, 0.0, 0.0),
            me=_ME,
            peers=[],
            front_clearance_m=clearance,
            limits=self.robot,
            faults=fault is not None,
        )
        base.command_velocity(*sent)
        return Status(asked, sent, clearance, fault, laser is not None, self.odometry)


def status_line(state: TeleopState, st: Status) -> str:
    clear = f"{st.clearance_m:4.2f} m" if math.isfinite(st.clearance_m) else "clear"
    clear = clear if st.laser else "no laser (creeping)"
    odo = st.odometry
    at = f"  odom ({odo.x_m:+.2f}, {odo.y_m:+.2f}, {math.degrees(odo.theta_rad):+4.0f} deg)" if odo else ""
    return (
        f"speed {state.speed * 100:3.0f}%"
        f"  asked v={st.asked[0]:+.2f} m/s w={math.degrees(st.asked[1]):+4.0f} deg/s"
        f"  sent v={st.sent[0]:+.2f} w={math.degrees(st.sent[1]):+4.0f}  front {clear}{at}"
        + (f"  STOPPED: {st.fault}" if st.fault else "")
    )


def run_lines(tele: Teleop, lines: Iterable[str], out: TextIO, cfg: TeleopConfig) -> int:
    """Non-terminal mode: each ``KEY [SECONDS]`` line holds the key, then the next; EOF stops."""
    state = TeleopState(speed=cfg.start_speed)
    if tele.drivers.laser is not None:  # a script's first command should not be spent waiting
        deadline = tele.clock() + cfg.ready_s
        while (st := tele.tick(state)).fault and tele.clock() < deadline:
            time.sleep(cfg.period_s)
        print(f"laser: {st.fault or 'ready'}", file=out, flush=True)
    for n, line in enumerate(lines, 1):
        try:
            parsed = parse_line(line, cfg)
        except ValueError as e:
            print(f"line {n}: {e}", file=out)
            continue
        if parsed is None:
            continue
        key, hold = parsed
        end = tele.clock() + hold
        while True:
            state = on_key(state, key, tele.clock(), cfg)  # as a held key repeats
            if state.quit:
                return 0
            st = tele.tick(state)
            if tele.clock() >= end:
                break
            time.sleep(cfg.period_s)
        print(f"{key} {hold:g}s: {status_line(state, st)}", file=out, flush=True)
    return 0


_CURSES_KEYS = {"KEY_UP": "up", "KEY_DOWN": "down", "KEY_LEFT": "left", "KEY_RIGHT": "right"}


def _keys(screen: curses.window) -> Iterator[str]:
    """Keys waiting on the terminal (non-blocking)."""
    import curses

    while True:
        try:
            k = screen.get_wch()
        except curses.error:  # nothing waiting
            return
        if isinstance(k, int):
            yield _CURSES_KEYS.get(curses.keyname(k).decode(), "")
        else:
            yield k.lower() if k.isalpha() else k


def run_curses(tele: Teleop, cfg: TeleopConfig) -> int:
    import curses

    def loop(screen: curses.window) -> int:
        screen.nodelay(True)
        screen.keypad(True)
        state = TeleopState(speed=cfg.start_speed)
        help_text = "w/up fwd  s/down back  a/left d/right turn  +/- speed  space stop  q quit (hold keys)"
        while not state.quit:
            for k in _keys(screen):
                state = on_key(state, k, tele.clock(), cfg)
            st = tele.tick(state)
            screen.erase()
            screen.addnstr(0, 0, help_text, max(1, screen.getmaxyx()[1] - 1))
            screen.addnstr(2, 0, status_line(state, st), max(1, screen.getmaxyx()[1] - 1))
            screen.refresh()
            time.sleep(cfg.period_s)
        return 0

    return curses.wrapper(loop)


def build_parser() -> argparse.ArgumentParser:
    d = TeleopConfig()
    p = argparse.ArgumentParser(
        prog="pe-agent teleop",
        description=(
            "Drive one robot from the keyboard through the agent's safety gate (laser front "
            "clearance, limits, faults stop it). Stop the robot's pe-agent service first."
        ),
        epilog="Not a terminal: reads 'KEY [SECONDS]' lines from stdin (w, s, a, d, stop, q).",
    )
    p.add_argument("--base", required=True, help="the P2OS port: /dev/pioneer0, socket://host:8101")
    p.add_argument("--laser", help="a SICK LMS port, 'mobilesim' or 'none' (default: the config's [laser])")
    p.add_argument("--config", help="the robot's TOML config ([robot] limits, [laser] settings)")
    p.add_argument("--max-v", type=float, default=d.max_v_mps, help=f"top speed, m/s (default {d.max_v_mps})")
    p.add_argument("--max-w", type=float, default=math.degrees(d.max_w_radps),
                   help=f"top turn rate, deg/s (default {math.degrees(d.max_w_radps):.0f})")
    return p


def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: Sequence[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    if args.max_v <= 0 or args.max_w <= 0:
        p.error("--max-v and --max-w must be positive")
    from agent.clock import MonotonicClock
    from agent.robot import open_drivers, with_driver_flags

    try:
        config: Config = with_driver_flags(
            load_config(args.config), laser=args.laser, camera="none"
        )
        cfg = replace(
            TeleopConfig(),
            max_v_mps=min(args.max_v, config.robot.max_v_mps),
            max_w_radps=min(math.radians(args.max_w), config.robot.max_w_radps),
        )
        clock = MonotonicClock()
        drivers = open_drivers(config, args.base, False, clock)
    except (ConfigError, DriverError, ValueError, OSError) as e:
        print(f"pe-agent teleop: error: {e}", file=sys.stderr)
        return 2
    tele = Teleop(drivers, config.robot, cfg, clock.now)
    signal.signal(signal.SIGTERM, _interrupt)  # systemd, kill: leave through the stop below
    try:
        if sys.stdin.isatty() and sys.stdout.isatty():
            return run_curses(tele, cfg)
        return run_lines(tele, sys.stdin, sys.stdout, cfg)
    except KeyboardInterrupt:
        return 0
    finally:
        try:
            drivers.base.stop()
        finally:
            drivers.close()


if __name__ == "__main__":
    sys.exit(main())
