"""A STAND-IN camera for simulators without one (MobileSim, AMRISim, ``pe-agent emulate``).

MobileSim has no camera or blob finder, so a pursuer there would never see the evader.
``--camera mobilesim`` puts this detector in the camera's place. It is a simulation device, not a
driver of hardware: it knows where the evader is because the evader's own agent publishes its
SIMSTAT ground truth on a simulation-only Zenoh key, and it knows where this robot is from its
own SIMSTAT. From those it makes what the marker detector would have made of a camera image:
one :class:`~agent.types.Detection` (bearing and range in the robot frame, with seeded Gaussian
noise) when the evader is inside the camera's pan and field of view, within range, and not hidden
behind anything this robot's laser sees nearer along that bearing; a
:class:`~agent.types.DetectionSet` every ``period_s`` (empty: a negative observation), so the
agent core cannot tell it from the real camera path.

It refuses to run outside simulation: :meth:`MobileSimCamera.open` raises
:class:`~agent.errors.DriverError` when the base's link has reported no SIMSTAT (a real P2OS
never sends one). The laser it checks line of sight against is the robot's own, shared through
:class:`LaserTap` (the runner still gets every scan).
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.drivers.p2os_link import P2osConnection
from agent.errors import DriverError
from agent.ports import LaserDriver
from agent.types import BeamFlag, CameraFrame, Detection, DetectionSet, LaserScan, Pose2, wrap_angle


@dataclass(frozen=True, slots=True)
class StandInCameraConfig:
    """The stand-in's camera model (m, rad, s); defaults are the simulator's camera."""

    hfov_rad: float = math.radians(60.0)  # the simulated camera's field of view (SimConfig)
    max_range_m: float = 8.0  # farther than this the marker is too small to detect
    period_s: float = 0.2  # one detection set per frame, at the simulated camera's 5 Hz
    sigma_bearing_rad: float = math.radians(1.0)  # the marker detector's bearing error
    sigma_range_m: float = 0.05  # and its range error (as the simulator's detector model)
    evader_radius_m: float = 0.26  # the evader's body: laser returns from it are not occluders
    occlusion_margin_m: float = 0.25  # stamps differ by up to a cycle (0.75 m/s x 0.1 s) plus noise
    truth_max_age_s: float = 0.6  # an older evader truth is not used: no detection set at all
    sim_stat_wait_s: float = 3.0  # how long open() waits for the first SIMSTAT before refusing
    seed: int = 0


class TruthFeed:
    """The latest evader truth received on the simulation-only key (thread-safe): Zenoh's
    callback thread writes it, the camera reads it. Holds one pose, replaced on each update."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: tuple[Pose2, float] | None = None

    def update(self, pose: Pose2) -> None:
        with self._lock:
            self._latest = (pose, self._clock())

    def feed(self, payload: bytes) -> None:
        """Take one sample's payload (:func:`encode_truth`); malformed ones are dropped."""
        pose = decode_truth(payload)
        if pose is not None:
            self.update(pose)

    def latest(self, max_age_s: float) -> Pose2 | None:
        """The evader's true pose if one arrived in the last ``max_age_s`` seconds."""
        with self._lock:
            got = self._latest
        if got is None or self._clock() - got[1] > max_age_s:
            return None
        return got[0]


def encode_truth(pose: Pose2) -> bytes:
    """The simulation-only truth sample: the world-frame pose as JSON (m, rad)."""
    return json.dumps({"x_m": pose.x_m, "y_m": pose.y_m, "theta_rad": pose.theta_rad}).encode()


def decode_truth(payload: bytes) -> Pose2 | None:
    """The pose of a truth sample, or None if it is not one (never raises)."""
    try:
        d = json.loads(payload)
        pose = Pose2(float(d["x_m"]), float(d["y_m"]), float(d["theta_rad"]))
    except (ValueError, KeyError, TypeError):
        return None
    return pose if all(math.isfinite(v) for v in (pose.x_m, pose.y_m, pose.theta_rad)) else None


class LaserTap:
    """A :class:`~agent.ports.LaserDriver` passing another one's scans through unchanged,
    keeping the latest for the stand-in camera's line-of-sight check."""

    def __init__(self, laser: LaserDriver) -> None:
        self._laser = laser
        self.latest: LaserScan | None = None

    @property
    def fault(self) -> str | None:
        return self._laser.fault

    def poll(self) -> list[LaserScan]:
        scans = self._laser.poll()
        if scans:
            self.latest = scans[-1]
        return scans

    def close(self) -> None:
        self._laser.close()


def visible(scan: LaserScan | None, bearing_rad: float, range_m: float, cfg: StandInCameraConfig) -> bool:
    """Line of sight from the laser to a target at ``bearing_rad`` / ``range_m`` (laser frame):
    some beam across the target's body returns no nearer than the body's front (less a margin).
    A target outside the laser's field has no evidence and counts as hidden."""
    if scan is None or len(scan.ranges_m) == 0:
        return False
    half = math.atan2(cfg.evader_radius_m, max(range_m, cfg.evader_radius_m))
    off = scan.bearings_rad + scan.mount.theta_rad - bearing_rad
    off = (off + math.pi) % math.tau - math.pi
    near = np.abs(off) <= half + 0.5 * abs(scan.angle_increment_rad)
    if not near.any():
        return False
    ranges = np.asarray(scan.ranges_m, dtype=np.float64)[near]
    if scan.flags is not None:
        no_return = np.asarray(scan.flags)[near] == BeamFlag.NO_RETURN
        ranges = np.where(no_return, np.inf, ranges)
    front = range_m - cfg.evader_radius_m - cfg.occlusion_margin_m
    return bool(np.any(ranges >= front))


def detect(
    own: Pose2,
    evader: Pose2,
    pan_rad: float,
    scan: LaserScan | None,
    cfg: StandInCameraConfig,
    rng: np.random.Generator,
) -> tuple[Detection, ...]:
    """What the camera at pan ``pan_rad`` on a robot at ``own`` sees of the evader at ``evader``
    (both world frame): one noisy detection in the robot frame, or none."""
    dx, dy = evader.x_m - own.x_m, evader.y_m - own.y_m
    d = math.hypot(dx, dy)
    bearing = wrap_angle(math.atan2(dy, dx) - own.theta_rad)
    if d > cfg.max_range_m or abs(wrap_angle(bearing - pan_rad)) > cfg.hfov_rad / 2.0:
        return ()
    if scan is not None:
        at_laser = own.compose(scan.mount).inverse().compose(evader)
        lb, lr = math.atan2(at_laser.y_m, at_laser.x_m), math.hypot(at_laser.x_m, at_laser.y_m)
    else:
        lb, lr = bearing, d
    if not visible(scan, lb, lr, cfg):
        return ()
    nb, nr = rng.standard_normal(2)
    return (
        Detection(
            wrap_angle(bearing + cfg.sigma_bearing_rad * nb),
            max(0.0, d + cfg.sigma_range_m * nr),
            1.0,
            cfg.sigma_bearing_rad,
            cfg.sigma_range_m,
        ),
    )


class MobileSimCamera:
    """The stand-in :class:`~agent.ports.CameraDriver` (see the module docstring).

    ``own_truth`` reads this robot's latest SIMSTAT pose (None before one), ``evader`` is the
    feed of the evader's, ``laser`` the robot's laser tap, ``clock`` the agent's clock (stamps).
    """

    def __init__(
        self,
        own_truth: Callable[[], Pose2 | None],
        evader: TruthFeed,
        laser: LaserTap | None,
        cfg: StandInCameraConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._own = own_truth
        self._evader = evader
        self._laser = laser
        self._cfg = cfg or StandInCameraConfig()
        self._clock = clock
        self._rng = np.random.default_rng(self._cfg.seed)
        self._pan_rad = 0.0
        self._next_s = -math.inf
        self._closed = False

    @classmethod
    def open(
        cls,
        connection: P2osConnection,
        evader: TruthFeed,
        laser: LaserTap | None,
        cfg: StandInCameraConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> MobileSimCamera:
        """The stand-in on ``connection``'s robot, once its SIMSTAT shows this is a simulator.

        Raises:
            DriverError: no SIMSTAT within ``cfg.sim_stat_wait_s`` (not a simulator, or the base
                was opened without ``sim_truth``).
        """
        cfg = cfg or StandInCameraConfig()

        def own() -> Pose2 | None:
            stat = connection.latest_sim_stat
            return None if stat is None else stat.truth

        deadline = clock() + cfg.sim_stat_wait_s
        while own() is None:
            if clock() >= deadline:
                raise DriverError(
                    f"--camera mobilesim is a stand-in detector for simulators only, and "
                    f"{connection.config.url} sent no SIMSTAT ground truth in {cfg.sim_stat_wait_s:.0f} s: "
                    "this is not MobileSim (on a robot give the PTZ camera's video source)"
                )
            sleep(0.05)
        return cls(own, evader, laser, cfg, clock=clock)

    @property
    def fault(self) -> str | None:
        return "closed" if self._closed else None

    def point(self, pan_rad: float, tilt_rad: float, zoom: float) -> None:
        """Aim the stand-in camera (it pans at once; tilt and zoom do not matter to it)."""
        if math.isfinite(pan_rad):
            self._pan_rad = max(-math.pi, min(math.pi, pan_rad))

    def poll(self) -> list[CameraFrame | DetectionSet]:
        """At most one detection set per ``period_s``; none without this robot's or the evader's
        truth (no evidence either way)."""
        now = self._clock()
        cfg = self._cfg
        if self._closed or now < self._next_s:
            return []
        own = self._own()
        evader = self._evader.latest(cfg.truth_max_age_s)
        if own is None or evader is None:
            return []
        self._next_s = now + cfg.period_s
        scan = self._laser.latest if self._laser is not None else None
        found = detect(own, evader, self._pan_rad, scan, cfg, self._rng)
        return [DetectionSet(now, found, self._pan_rad, cfg.hfov_rad, cfg.max_range_m)]

    def close(self) -> None:
        self._closed = True
