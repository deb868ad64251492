"""What the emulated Pioneer reports each cycle, computed from the simulated robot.

Pure functions for :class:`~sim_agent.emulators.p2os.P2osEmulator`: the SIP fields of a
MobileSim p2dx (raw firmware units from an SI odometry reading), the laser beams the client
asked for (the robot's scan resampled, MobileSim's no-return value where nothing was hit)
and the SIMSTAT ground truth. Encoding them to bytes is
:mod:`sim_agent.emulators.p2os_robot_side`'s job.
"""

from __future__ import annotations

import math

import numpy as np

from agent.types import LaserScan, Odometry, Pose2
from agent.wire.mobilesim import SimStat
from agent.wire.p2os import RobotParams
from agent.wire.p2os_sip import Sip

NO_RETURN_MM = 32767
"""What MobileSim's laser reports for a beam that hits nothing (its range_max)."""
MOVING_EPS = 1e-3
"""Speeds (m/s, rad/s) above this count as moving: SIP type 0x33, an ESTOP still braking."""


def sip_reading(
    odo: Odometry,
    rel: Pose2,
    p: RobotParams,
    *,
    motors: bool,
    sonar: bool,
    digout: int,
    battery_dv: int | None,
) -> Sip:
    """The SIP for odometry ``odo`` at pose ``rel`` (from the session's origin), MobileSim's tail.

    ``battery_dv`` overrides the robot's battery (BATTEST); None reports the robot's own
    (13.0 V when it has none).
    """
    half_diff_mmps = odo.w_radps / p.diff_conv_rad_per_mm
    v_mmps = odo.v_mps * 1000.0
    if battery_dv is None:
        battery_dv = 130 if odo.battery_v is None else round(odo.battery_v * 10.0)
    battery_dv = max(0, min(255, battery_dv))
    moving = abs(odo.v_mps) > MOVING_EPS or abs(odo.w_radps) > MOVING_EPS
    return Sip(
        packet_type=0x33 if moving else 0x32,
        x_raw=round(rel.x_m * 1000.0 / p.dist_conv_mm),
        y_raw=round(rel.y_m * 1000.0 / p.dist_conv_mm),
        theta_raw=round(rel.theta_rad / p.angle_conv_rad),
        left_raw=_int16((v_mmps - half_diff_mmps) / p.vel_conv_mmps),
        right_raw=_int16((v_mmps + half_diff_mmps) / p.vel_conv_mmps),
        battery_dv=battery_dv,
        stall_bumpers=0x0101 if odo.stalled else 0,
        flags=int(motors) | (0x1E if sonar else 0),
        grip_state=0,
        anport=0,
        analog_raw=0,
        digin=0xFF,
        digout=digout,
        battery_x10=battery_dv,
        charge_state=0,
        rot_vel_x10=_int16(math.degrees(odo.w_radps) * 10.0),
        fault_flags=0,
        lat_vel_raw=0,
        temperature_c=-127,
        state_of_charge=0,
        params=p,
    )


def laser_ranges_mm(scan: LaserScan, start_deg: float, end_deg: float, res_deg: float) -> list[int]:
    """Resample the robot's scan onto the client's requested beams (Stage is symmetric)."""
    fov = abs(end_deg - start_deg)
    count = math.ceil(fov / res_deg - 1e-9) + 1
    bearings = np.radians(-fov / 2.0 + res_deg * np.arange(count))
    out = np.full(count, NO_RETURN_MM, dtype=np.int64)
    n = len(scan.ranges_m)
    if n == 0 or scan.angle_increment_rad == 0.0:
        return out.tolist()
    idx = np.rint((bearings - scan.angle_min_rad) / scan.angle_increment_rad).astype(np.int64)
    valid = (idx >= 0) & (idx < n)
    ranges = np.asarray(scan.ranges_m, dtype=np.float64)[idx[valid]]
    hit = np.isfinite(ranges) & (ranges < scan.max_range_m)
    if scan.flags is not None:
        hit &= np.asarray(scan.flags)[idx[valid]] == 0
    mm = np.where(hit, np.clip(np.rint(np.nan_to_num(ranges) * 1000.0), 0, NO_RETURN_MM), NO_RETURN_MM)
    out[valid] = mm
    return out.tolist()


def simstat_reading(truth: Pose2, period_s: float, now: float, last_cycle_s: float) -> SimStat:
    """SIMSTAT for the true pose, a ``period_s`` cycle and the last cycle at ``last_cycle_s``."""
    period_ms = round(period_s * 1000.0)
    return SimStat(
        true_x_mm=round(truth.x_m * 1000.0),
        true_y_mm=round(truth.y_m * 1000.0),
        true_th_deg=round(math.degrees(truth.theta_rad)),
        sim_interval_ms=period_ms,
        real_interval_ms=period_ms,
        last_interval_ms=max(0, min(0xFFFF, round((now - last_cycle_s) * 1000.0))),
    )


def _int16(value: float) -> int:
    return max(-32768, min(32767, round(value)))
