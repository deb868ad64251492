"""Robot mode: one agent on real hardware (or MobileSim), on the host's monotonic clock.

``pe-agent --role pursuer --id 1 --base /dev/pioneer0 --laser /dev/sicklms0 --camera 0``
opens the P2OS base, the laser (MobileSim's over the P2OS link, or a SICK LMS on its own
port) and optionally the PTZ camera (control line on the robot's AUX port or a host serial
port), joins the team over Zenoh and ticks the same core as the simulation at 10 Hz.
Interrupting it (Ctrl-C, SIGTERM from systemd) stops the robot, disables the motors and leaves
the team cleanly.

The laser and camera are set up from the config's ``[laser]`` and ``[camera]`` tables (baud,
scan variant, units, mount; model, control line, resolution, field of view); ``--laser`` and
``--camera`` override only the laser's port and the camera's video source, so a robot's config
file can name its devices and the command line can point one run elsewhere (``none`` runs
without the device the file names, e.g. ``--laser mobilesim --camera none`` on MobileSim).

The robot knows only what it maps or is given: with ``--prior-map`` it plans on that map,
otherwise it starts on a blank map and builds it (never the built-in simulation map; the
evader needs a prior map of its building). The start pose in the team frame is the config's
``[robot]`` start pose when one is set (not all zero), else the prior map's ``RobotHome``
labelled ``<role><id>``, else its only ``RobotHome`` or ``Dock`` (where MobileSim starts a
robot), else (0, 0, 0); the agent logs which and how sure that is (:func:`start_pose`).

On MobileSim (``--camera mobilesim``): the pursuers' camera is the stand-in detector of
:mod:`agent.drivers.mobilesim_camera` and the evader publishes its SIMSTAT truth on the
simulation-only key :func:`truth_key` for it; both read SIMSTAT, so neither runs on a real
robot. ``--result-json`` writes this agent's view of the game when it stops (:func:`robot_result`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agent.clock import MonotonicClock
from agent.config import (
    LASER_MOBILESIM,
    PTZ_AUX_PORTS,
    CameraConfig,
    Config,
    ConfigError,
    LaserConfig,
    with_overrides,
)
from agent.core.state import AgentState
from agent.drivers.frames import parse_video_source
from agent.drivers.mobilesim_camera import (
    LaserTap,
    MobileSimCamera,
    StandInCameraConfig,
    TruthFeed,
    encode_truth,
)
from agent.drivers.p2os import MobileSimLaser, P2osBase
from agent.drivers.p2os_link import P2osConnection
from agent.drivers.ptz_camera import PtzCameraConfig, PtzCameraDriver, PtzModelName
from agent.drivers.ptz_lines import AuxControlLine
from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver
from agent.maps.grid import NamedPose
from agent.ports import BaseDriver, CameraDriver, Clock, LaserDriver, Visualizer
from agent.protocol import keys
from agent.runtime import AgentRunner, map_path_for, run_realtime, save_team_map
from agent.transport.session import open_session
from agent.transport.zenoh_bus import ZenohBus
from agent.types import Odometry, Pose2, RobotId, Role
from agent.viz.sink import RerunSink, open_recording
from agent.wire.mobilesim import decode_simstat
from agent.wire.p2os import PacketType
from agent.wire.sick_lms import Units
from agent.wiring import Drivers, RunMode, agent_map, build_runner

log = logging.getLogger(__name__)

STAND_IN_CAMERA = "mobilesim"
"""``--camera mobilesim``: the stand-in detector for simulators without a camera."""


@dataclass(frozen=True, slots=True)
class StartPose:
    """A start pose in the team frame, where it came from and how sure the agent is of it."""

    pose: Pose2
    source: str
    sure: bool


def start_pose(config: Config, me: RobotId, map_poses: Sequence[NamedPose] = ()) -> StartPose:
    """This robot's start pose in the team frame (see the module docstring for the order)."""
    r = config.robot
    if (r.start_x_m, r.start_y_m, r.start_theta_deg) != (0.0, 0.0, 0.0):
        pose = Pose2(r.start_x_m, r.start_y_m, math.radians(r.start_theta_deg))
        return StartPose(pose, "the config's [robot] start pose", True)
    label = f"{me.role.value}{me.number}"
    for p in map_poses:
        if p.kind == "RobotHome" and p.label == label:
            return StartPose(p.pose, f"the prior map's RobotHome {label!r}", True)
    for kind in ("RobotHome", "Dock"):
        cairns = [p for p in map_poses if p.kind == kind]
        if cairns:
            sure = len(cairns) == 1
            what = f"the prior map's {kind}" + (f" {cairns[0].label!r}" if cairns[0].label else "")
            more = "" if len(cairns) == 1 else f" (the first of {len(cairns)})"
            return StartPose(cairns[0].pose, what + more + ", where MobileSim starts its first robot", sure)
    return StartPose(Pose2(0.0, 0.0, 0.0), "nothing (no start pose configured, no home on a map)", False)


def truth_key(game: str, evader: RobotId | None = None) -> str:
    """The simulation-only key of an evader's SIMSTAT truth (every evader's when None)."""
    who = f"{evader.role.value}/{evader.number}" if evader is not None else f"{Role.EVADER.value}/*"
    return f"{keys.ROOT}/{game}/sim/{who}/truth"


TRUTH_HISTORY = 1200
"""True poses kept by :class:`OdometryMeter`: the last 2 min at MobileSim's 10 Hz."""


class OdometryMeter:
    """A :class:`~agent.ports.BaseDriver` passing another one through, adding up the path it
    drove by odometry and, on a simulator, by its truth (m), for the result file."""

    def __init__(self, base: BaseDriver) -> None:
        self.base = base
        self.path_m = 0.0
        self.true_path_m = 0.0
        self._last: Odometry | None = None
        self.truth: Pose2 | None = None
        self.truths: deque[tuple[float, Pose2]] = deque(maxlen=TRUTH_HISTORY)
        """(stamp s, true pose) of the recent readings, to find the truth at the game's end."""

    def truth_at(self, stamp_s: float) -> Pose2 | None:
        """The true pose of the reading nearest ``stamp_s`` (None without truth)."""
        if not self.truths:
            return None
        return min(self.truths, key=lambda st: abs(st[0] - stamp_s))[1]

    @property
    def fault(self) -> str | None:
        return self.base.fault

    def command_velocity(self, v_mps: float, w_radps: float) -> None:
        self.base.command_velocity(v_mps, w_radps)

    def stop(self) -> None:
        self.base.stop()

    def close(self) -> None:
        self.base.close()

    def poll(self) -> list[Odometry]:
        out = self.base.poll()
        for o in out:
            last = self._last
            if last is not None:
                self.path_m += last.pose.distance_to(o.pose)
                if last.truth is not None and o.truth is not None:
                    self.true_path_m += last.truth.distance_to(o.truth)
            self._last = o
            if o.truth is not None:
                self.truth = o.truth
                self.truths.append((o.stamp_s, o.truth))
        return out


def _pose_json(p: Pose2 | None) -> dict[str, float] | None:
    if p is None:
        return None
    return {"x_m": round(p.x_m, 3), "y_m": round(p.y_m, 3), "theta_deg": round(math.degrees(p.theta_rad), 1)}


def robot_result(state: AgentState, meter: OdometryMeter | None, started_s: float) -> dict[str, Any]:
    """This agent's view of the game: how it ended (``game_over_s`` on this robot's clock,
    from its start), its path length, its final pose estimate and the simulator's truth."""
    over = state.game_over
    pose, truth = state.pose, (meter.truth if meter is not None else None)
    return {
        "robot": str(state.ctx.me),
        "game": state.ctx.config.game.game_id,
        "reason": over.reason if over is not None else None,
        "captured": over is not None and over.reason == "capture",
        "captured_by": str(over.captured_by) if over is not None and over.captured_by else None,
        "announced_by": str(over.sender) if over is not None else None,
        "announced_distance_m": over.distance_m if over is not None else None,
        "game_over_s": round(over.stamp_s - started_s, 2) if over is not None else None,
        "path_length_m": round(meter.path_m, 3) if meter is not None else None,
        "true_path_length_m": round(meter.true_path_m, 3) if meter is not None and truth else None,
        "pose": _pose_json(pose),
        "truth": _pose_json(truth),
        "truth_at_game_over": _pose_json(meter.truth_at(over.stamp_s)) if meter and over else None,
        "pose_error_m": round(pose.distance_to(truth), 3) if pose is not None and truth is not None else None,
    }


def write_result(path: Path, result: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")


NO_DEVICE = "none"
"""``--laser none`` / ``--camera none``: run without the laser or camera the config file names."""


def with_driver_flags(config: Config, laser: str | None = None, camera: str | None = None) -> Config:
    """``config`` with ``--laser`` as ``laser.port`` and ``--camera`` as ``camera.video``
    (flags not given, or empty, leave the file's values; ``none`` removes the device);
    validated like the file."""
    if laser == NO_DEVICE:
        config = dataclasses.replace(config, laser=dataclasses.replace(config.laser, port=None))
    if camera == NO_DEVICE:
        config = dataclasses.replace(config, camera=dataclasses.replace(config.camera, video=None))
    port = laser if laser != NO_DEVICE else None
    video = parse_video_source(camera) if camera and camera != NO_DEVICE else None
    return with_overrides(with_overrides(config, "laser", port=port or None), "camera", video=video)


def sick_lms_config(laser: LaserConfig) -> SickLmsConfig:
    """The SICK LMS driver's configuration for a ``[laser]`` table with a port."""
    if laser.port is None or laser.port == LASER_MOBILESIM:
        raise ConfigError("laser.port must name the SICK LMS's serial port (or give --laser)")
    try:
        return SickLmsConfig(
            port=laser.port,
            baud=laser.baud,
            fov_deg=laser.fov_deg,
            resolution_deg=laser.resolution_deg,
            units=Units[laser.units.upper()],
            mount=Pose2(laser.mount_x_m, laser.mount_y_m, math.radians(laser.mount_theta_deg)),
        )
    except (KeyError, ValueError) as e:  # validate() should have caught it: say which table
        raise ConfigError(f"[laser]: {e}") from e


def aux_port(camera: CameraConfig) -> int | None:
    """The robot's AUX port number the camera's control line is on, None for a host port."""
    return PTZ_AUX_PORTS.get(camera.control.strip().lower())


def ptz_camera_config(camera: CameraConfig) -> PtzCameraConfig:
    """The PTZ camera driver's configuration for a ``[camera]`` table with a video source."""
    if camera.video is None:
        raise ConfigError("camera.video must name the camera's video source (or give --camera)")
    try:
        model = PtzModelName(camera.model)
    except ValueError as e:
        raise ConfigError(f"camera.model: {e}") from e
    return PtzCameraConfig(
        model=model,
        video=parse_video_source(camera.video),
        width_px=camera.width_px,
        height_px=camera.height_px,
        hfov_wide_deg=camera.hfov_deg,
        serial_url=None if aux_port(camera) is not None else camera.control.strip(),
        inverted_mount=camera.inverted_mount,
        command_interval_s=camera.command_interval_s,
    )


def open_laser(config: Config, connection: P2osConnection, clock: Clock | None = None) -> LaserDriver | None:
    """The laser of ``config.laser``: MobileSim's over ``connection`` (stamped on the
    connection's clock), a SICK LMS stamping on ``clock`` (default: the host's monotonic
    clock, the robot's), or none."""
    port = config.laser.port
    if port is None:
        return None
    if port == LASER_MOBILESIM:
        return MobileSimLaser(connection)
    return SickLmsDriver(sick_lms_config(config.laser), clock=(clock or MonotonicClock()).now)


def open_camera(
    config: Config, connection: P2osConnection, clock: Clock | None = None
) -> CameraDriver | None:
    """The PTZ camera of ``config.camera`` (None without a video source), stamping frames on
    ``clock`` (the runner's); its control line on the robot's AUX port through ``connection``,
    or on the host serial port it names."""
    if config.camera.video is None:
        return None
    cfg = ptz_camera_config(config.camera)
    now = (clock or MonotonicClock()).now
    n = aux_port(config.camera)
    if n is None:
        return PtzCameraDriver.open(cfg, clock=now)
    aux = AuxControlLine(
        lambda data: connection.send_aux(data, aux=n), lambda count: connection.request_aux(count, aux=n)
    )
    connection.on_aux(aux.feed, aux=n)
    return PtzCameraDriver.open(cfg, aux=aux, clock=now)


def stand_in_camera_config(config: Config, seed: int) -> StandInCameraConfig:
    """The stand-in camera of ``--camera mobilesim``: the ``[camera]`` table's field of view
    and range where it sets them, the simulated camera's otherwise; noise seeded by ``seed``."""
    c = config.camera
    hfov = math.radians(c.hfov_deg) if c.hfov_deg is not None else config.sim.camera_fov_rad
    return StandInCameraConfig(
        hfov_rad=hfov,
        max_range_m=min(c.max_range_m, config.sim.camera_range_m),
        sigma_bearing_rad=config.sim.detection_bearing_sigma_rad,
        sigma_range_m=config.sim.detection_range_sigma_m,
        evader_radius_m=config.robot.radius_m,
        seed=seed,
    )


def open_drivers(
    config: Config,
    base_port: str,
    sim_truth: bool,
    clock: Clock,
    *,
    stand_in: TruthFeed | None = None,
    seed: int = 0,
) -> Drivers:
    """The robot's drivers, stamping on ``clock``: the P2OS base on ``base_port`` (with
    MobileSim's true pose when ``sim_truth``), then the laser and the camera of ``config``
    (over the base's connection where they use it); with ``stand_in`` (the evader's truth
    feed) the camera is the stand-in detector instead (:mod:`agent.drivers.mobilesim_camera`,
    which needs ``sim_truth``). Closes what it opened if one fails."""
    base = P2osBase.open(
        base_port,
        clock=clock.now,
        sim_truth=sim_truth,
        max_v_mps=config.robot.max_v_mps,
        max_w_radps=config.robot.max_w_radps,
    )
    laser: LaserDriver | None = None
    camera: CameraDriver | None = None
    try:
        laser = open_laser(config, base.connection, clock)
        if stand_in is not None:
            tap = LaserTap(laser) if laser is not None else None
            laser = tap
            camera = MobileSimCamera.open(
                base.connection, stand_in, tap, stand_in_camera_config(config, seed), clock=clock.now
            )
        else:
            camera = open_camera(config, base.connection, clock)
    except BaseException:
        Drivers(base, laser, camera).close()
        raise
    return Drivers(base, laser, camera)


def run_robot(config: Config, args: argparse.Namespace, me: RobotId, stop: threading.Event) -> int:
    """Run until ``stop`` is set; returns the exit code (0 clean stop, 2 error)."""
    stand_in = args.camera is not None and args.camera.strip().lower() == STAND_IN_CAMERA
    config = with_driver_flags(config, laser=args.laser, camera=NO_DEVICE if stand_in else args.camera)
    if args.localization == "slam" and config.laser.port is None:  # before any device opens
        raise ConfigError(
            "--localization slam needs a laser: [laser] port in the config, --laser mobilesim or a "
            "SICK port; without one use --localization odometry"
        )
    if stand_in and config.laser.port is None:
        raise ConfigError("--camera mobilesim checks line of sight against the laser: give --laser mobilesim")
    grid = agent_map(config, me)  # the prior map, or None: a blank map (never the built-in one)
    if grid is None and me.role is Role.EVADER:
        raise ConfigError("the evader plays on a map of its building: give it --prior-map FILE")
    start = start_pose(config, me, grid.poses if grid is not None else ())
    (log.info if start.sure else log.warning)(
        "%s starting at (%.2f, %.2f, %.0f deg) from %s (%s) on %s",
        me,
        start.pose.x_m,
        start.pose.y_m,
        math.degrees(start.pose.theta_rad),
        start.source,
        "sure" if start.sure else "NOT sure: configure [robot] start_x_m/start_y_m/start_theta_deg",
        f"the prior map {config.game.prior_map}" if grid is not None else "a blank map",
    )
    truth = args.localization == "truth" or stand_in  # only MobileSim reports its true pose
    feed = TruthFeed() if stand_in and me.role is Role.PURSUER else None
    opened: dict[str, Any] = {}

    def _open(clock: Clock) -> Drivers:
        seed = config.sim.seed * 1009 + 17 * me.number + (0 if me.role is Role.PURSUER else 7)
        drivers = open_drivers(config, args.base, truth, clock, stand_in=feed, seed=seed)
        opened["base"] = drivers.base
        meter = OdometryMeter(drivers.base)
        opened["meter"] = meter
        return dataclasses.replace(drivers, base=meter)

    def _bus() -> ZenohBus:
        bus = ZenohBus(open_session(config.zenoh, args), config.game.game_id, me)
        opened["bus"] = bus
        return bus

    viz: Visualizer | None = None
    runner: AgentRunner | None = None
    sim_link: Callable[[], None] | None = None
    started_s = 0.0
    try:
        opened_rec = open_recording(
            config.game.game_id, RerunSink(args.spawn, args.connect_viewer, args.save, args.serve)
        )
        if opened_rec is not None:
            from agent.viz.rerun_viz import RerunViz, log_map

            if grid is not None:
                log_map(opened_rec[0], grid)
            viz = RerunViz(opened_rec[0], time_name="robot_time")
        runner = build_runner(
            RunMode.ROBOT,
            config,
            me,
            grid,
            start.pose,
            localization=args.localization,
            open_drivers=_open,
            open_bus=_bus,
            viz=viz,
        )
        started_s = runner.clock.now()
        if stand_in:
            sim_link = _link_sim_truth(opened["bus"], opened["base"], me, feed)
        run_realtime(runner, config.game.period_s, stop)
        return 0
    finally:
        if sim_link is not None:
            sim_link()
        if runner is not None:
            runner.close()
            if args.save_map is not None:
                save_team_map(runner.state, map_path_for(args.save_map, me, several=False))
            if args.result_json is not None:
                write_result(args.result_json, robot_result(runner.state, opened.get("meter"), started_s))
        elif viz is not None:
            viz.close()


def _link_sim_truth(bus: ZenohBus, base: P2osBase, me: RobotId, feed: TruthFeed | None) -> Callable[[], None]:
    """The simulation-only truth link: the evader publishes each SIMSTAT pose on
    :func:`truth_key`, a pursuer's stand-in camera (``feed``) receives them. Returns the undo."""
    game = bus.game
    if me.role is Role.EVADER:
        pub = bus.session.declare_publisher(truth_key(game, me))

        def on_stat(payload: bytes, _stamp_s: float) -> None:
            try:
                pub.put(encode_truth(decode_simstat(payload).truth))
            except Exception:  # a bad packet or a closing session must not stop the reader
                log.debug("truth not published", exc_info=True)

        remove = base.connection.subscribe((PacketType.SIM_STAT,), on_stat)

        def undo_pub() -> None:
            remove()
            pub.undeclare()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped

        return undo_pub
    if feed is None:
        return lambda: None
    sub = bus.session.declare_subscriber(truth_key(game), lambda sample: feed.feed(sample.payload.to_bytes()))
    return lambda: sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh leaves it untyped
