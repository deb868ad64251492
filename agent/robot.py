"""Robot mode: one agent on real hardware (or MobileSim), on the wall clock.

``pe-agent --role pursuer --id 1 --base /dev/pioneer0 --laser /dev/sicklms0 --camera 0``
opens the P2OS base, the laser (MobileSim's over the P2OS link, or a SICK LMS on its own
port) and optionally the PTZ camera (control line on the robot's AUX port), joins the team
over Zenoh and ticks the same core as the simulation at 10 Hz. Interrupting it (Ctrl-C,
SIGTERM from systemd) stops the robot, disables the motors and leaves the team cleanly.

The start pose in the team frame is the map's ``RobotHome`` labelled ``<role><id>`` (as in
the built-in map; MobileSim starts robots at a RobotHome), else the ``[robot]`` start pose
of the config.
"""

from __future__ import annotations

import argparse
import logging
import math
import threading

import zenoh

from agent.config import Config
from agent.core.step import build_context, initial_state
from agent.core.types import Pose2, RobotId
from agent.drivers.base import CameraDriver, LaserDriver
from agent.drivers.p2os import MobileSimLaser, P2osBase
from agent.drivers.ptz_camera import AuxControlLine, PtzCameraConfig, PtzCameraDriver
from agent.drivers.sick_lms import SickLmsConfig, SickLmsDriver
from agent.maps.loader import load_map
from agent.runtime import AgentRunner, map_path_for, run_realtime, save_team_map
from agent.transport.zenoh_bus import ZenohBus, make_zenoh_config
from agent.viz.rerun_viz import RerunSink, RerunViz, log_map, open_recording

log = logging.getLogger(__name__)


def start_pose(config: Config, me: RobotId, map_poses: dict[str, Pose2]) -> Pose2:
    """This robot's start pose in the team frame (see the module docstring)."""
    home = map_poses.get(f"{me.role.value}{me.number}")
    if home is not None:
        return home
    r = config.robot
    return Pose2(r.start_x_m, r.start_y_m, math.radians(r.start_theta_deg))


def run_robot(config: Config, args: argparse.Namespace, me: RobotId, stop: threading.Event) -> int:
    """Run until ``stop`` is set; returns the exit code (0 clean stop, 2 error)."""
    grid = load_map(config.game.map)
    start = start_pose(config, me, {p.label: p.pose for p in grid.poses})
    log.warning(
        "%s starting at (%.2f, %.2f, %.0f deg) on %s",
        me,
        start.x_m,
        start.y_m,
        math.degrees(start.theta_rad),
        grid.name,
    )
    truth = args.localization == "truth"  # only MobileSim reports its true pose
    base = P2osBase.open(
        args.base, sim_truth=truth, max_v_mps=config.robot.max_v_mps, max_w_radps=config.robot.max_w_radps
    )
    laser: LaserDriver | None = None
    camera: CameraDriver | None = None
    runner: AgentRunner | None = None
    try:
        if args.laser == "mobilesim":
            laser = MobileSimLaser(base.connection)
        elif args.laser:
            laser = SickLmsDriver(SickLmsConfig(port=args.laser))
        if args.camera is not None:
            aux = AuxControlLine(base.connection.send_aux, base.connection.request_aux)
            base.connection.on_aux(aux.feed)
            video: str | int = int(args.camera) if str(args.camera).isdigit() else args.camera
            camera = PtzCameraDriver.open(PtzCameraConfig(video=video), aux=aux)
        session = zenoh.open(
            make_zenoh_config(
                config.zenoh,
                mode=args.mode,
                connect=args.connect,
                listen=args.listen,
                no_multicast_scouting=args.no_multicast_scouting,
                cfg=args.cfg,
                config_file=args.zenoh_config,
            )
        )
        bus = ZenohBus(session, config.game.game_id, me)
        viz = None
        opened = open_recording(
            config.game.game_id, RerunSink(args.spawn, args.connect_viewer, args.save, args.serve)
        )
        if opened is not None:
            log_map(opened[0], grid)
            viz = RerunViz(opened[0], time_name="robot_time")
        ctx = build_context(me, config, grid, start, args.localization, config.sim.seed)
        runner = AgentRunner(initial_state(ctx), base, laser, camera, bus, viz)
        run_realtime(runner, config.game.period_s, stop)
        return 0
    finally:
        if runner is not None:
            runner.close()
            if args.save_map is not None:
                save_team_map(runner.state, map_path_for(args.save_map, me, several=False))
        else:
            for d in (camera, laser, base):
                if d is not None:
                    d.close()
