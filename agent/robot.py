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
evader needs a prior map of its building). The start pose in the team frame is the prior
map's ``RobotHome`` labelled ``<role><id>`` (MobileSim starts robots at a RobotHome), else
the ``[robot]`` start pose of the config.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import threading
from functools import partial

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
from agent.drivers.frames import parse_video_source
from agent.drivers.p2os import MobileSimLaser, P2osBase
from agent.drivers.p2os_link import P2osConnection
from agent.drivers.ptz_camera import PtzCameraConfig, PtzCameraDriver, PtzModelName
from agent.drivers.ptz_lines import AuxControlLine
from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver
from agent.ports import CameraDriver, Clock, LaserDriver, Visualizer
from agent.runtime import AgentRunner, map_path_for, run_realtime, save_team_map
from agent.transport.session import open_session
from agent.transport.zenoh_bus import ZenohBus
from agent.types import Pose2, RobotId, Role
from agent.viz.sink import RerunSink, open_recording
from agent.wire.sick_lms import Units
from agent.wiring import Drivers, RunMode, agent_map, build_runner

log = logging.getLogger(__name__)


def start_pose(config: Config, me: RobotId, map_poses: dict[str, Pose2]) -> Pose2:
    """This robot's start pose in the team frame (see the module docstring)."""
    home = map_poses.get(f"{me.role.value}{me.number}")
    if home is not None:
        return home
    r = config.robot
    return Pose2(r.start_x_m, r.start_y_m, math.radians(r.start_theta_deg))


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


def open_drivers(config: Config, base_port: str, sim_truth: bool, clock: Clock) -> Drivers:
    """The robot's drivers, stamping on ``clock``: the P2OS base on ``base_port`` (with
    MobileSim's true pose when ``sim_truth``), then the laser and the camera of ``config``
    (over the base's connection where they use it); closes what it opened if one fails."""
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
        camera = open_camera(config, base.connection, clock)
    except BaseException:
        Drivers(base, laser, camera).close()
        raise
    return Drivers(base, laser, camera)


def run_robot(config: Config, args: argparse.Namespace, me: RobotId, stop: threading.Event) -> int:
    """Run until ``stop`` is set; returns the exit code (0 clean stop, 2 error)."""
    config = with_driver_flags(config, laser=args.laser, camera=args.camera)
    if args.localization == "slam" and config.laser.port is None:  # before any device opens
        raise ConfigError(
            "--localization slam needs a laser: [laser] port in the config, --laser mobilesim or a "
            "SICK port; without one use --localization odometry"
        )
    grid = agent_map(config, me)  # the prior map, or None: a blank map (never the built-in one)
    if grid is None and me.role is Role.EVADER:
        raise ConfigError("the evader plays on a map of its building: give it --prior-map FILE")
    start = start_pose(config, me, {p.label: p.pose for p in grid.poses} if grid is not None else {})
    log.info(
        "%s starting at (%.2f, %.2f, %.0f deg) on %s",
        me,
        start.x_m,
        start.y_m,
        math.degrees(start.theta_rad),
        f"the prior map {config.game.prior_map}" if grid is not None else "a blank map",
    )
    truth = args.localization == "truth"  # only MobileSim reports its true pose
    viz: Visualizer | None = None
    runner: AgentRunner | None = None
    try:
        opened = open_recording(
            config.game.game_id, RerunSink(args.spawn, args.connect_viewer, args.save, args.serve)
        )
        if opened is not None:
            from agent.viz.rerun_viz import RerunViz, log_map

            if grid is not None:
                log_map(opened[0], grid)
            viz = RerunViz(opened[0], time_name="robot_time")
        runner = build_runner(
            RunMode.ROBOT,
            config,
            me,
            grid,
            start,
            localization=args.localization,
            open_drivers=partial(open_drivers, config, args.base, truth),
            open_bus=lambda: ZenohBus(open_session(config.zenoh, args), config.game.game_id, me),
            viz=viz,
        )
        run_realtime(runner, config.game.period_s, stop)
        return 0
    finally:
        if runner is not None:
            runner.close()
            if args.save_map is not None:
                save_team_map(runner.state, map_path_for(args.save_map, me, several=False))
        elif viz is not None:
            viz.close()
