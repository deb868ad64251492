"""Configuration: frozen dataclasses, loaded from TOML and validated in one place.

A config file has a ``[game]`` table (shared by the team), a ``[robot]`` table (this robot's
limits and start pose), ``[laser]`` and ``[camera]`` for this robot's SICK LMS and PTZ camera
(robot mode only), ``[sim]`` for the simulated world and ``[zenoh]`` whose keys are Zenoh
config paths (``"scouting/multicast/enabled" = false``). Unknown keys are errors, so a typo
never silently falls back to a default; TOML has no null, so an optional key (``laser.port``,
``camera.video``, ``camera.hfov_deg``) is "unset" by leaving it out. Command-line flags override
file values (``--laser`` the laser port, ``--camera`` the camera's video source).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any


class PursuitPolicy(StrEnum):
    """``game.policy``: how the pursuers choose their targets (agent.coordination.policies)."""

    GLOBAL_MAX = "global-max"
    FRONTIER = "frontier"  # baseline: nearest unclaimed frontier (explore_lite-style), then straight pursuit
    LOCAL_MAX = "local-max"
    IMPROVED_GLOBAL_MAX = "improved-global-max"
    ASSIGNED_GLOBAL_MAX = "assigned-global-max"


class EvaderPolicy(StrEnum):
    """``game.evader_policy``: how the evader moves (agent.coordination.evasion)."""

    LIMIT_CYCLE = "limit-cycle"
    STATIC = "static"
    RANDOM = "random"
    SMART = "smart"
    NONE = "none"  # no evader: an exploration-only game, ended at game.explore_target coverage


class Localization(StrEnum):
    """``--localization``: the agent's pose source."""

    SLAM = "slam"  # FastSLAM on odometry and laser (the default)
    ODOMETRY = "odometry"  # odometry composed on the start pose
    TRUTH = "truth"  # ground truth (simulator or MobileSim only), for comparisons


PURSUIT_POLICIES = tuple(p.value for p in PursuitPolicy)
EVADER_POLICIES = tuple(p.value for p in EvaderPolicy)
LOCALIZATIONS = tuple(loc.value for loc in Localization)
SIM_BASES = ("sim", "p2os")  # simulated base driver, or the real P2OS driver on an emulated robot
SIM_LASERS = ("sim", "mobilesim", "sick")  # simulated, MobileSim's laser over P2OS, emulated SICK LMS
EVADER_SENSING = ("laser", "team")  # the evader's own laser tracks, or the pursuers' shared states
# unknown starts: how a pursuer finds a teammate's frame (its own evidence; heard links count too)
FRAME_SOURCES = ("map", "map+rendezvous", "rendezvous")
SIM_DETECTORS = ("oracle", "camera")  # the world's detector model, or rendered images + marker detection
MULTI_POLICIES = ("assign", "union")  # several evaders: Hungarian assignment, or the policy on the union
# What the drivers accept (agent.drivers.sick_lms / ptz_camera; tests/drivers/test_robot_config.py checks
# they agree, so loading a config never imports pyserial or OpenCV).
LMS_BAUDS = (9600, 19200, 38400, 500000)  # 38400 is the RS-232 maximum; 500000 needs RS-422
LMS_VARIANTS = ((180, 1.0), (180, 0.5), (100, 1.0), (100, 0.5), (100, 0.25))  # (fov_deg, resolution_deg)
LMS_UNITS = ("mm", "cm", "dm")  # mm: 8.191 m maximum range (13-bit values), cm: 81.91 m
LASER_MOBILESIM = "mobilesim"  # laser.port / --laser: MobileSim's laser over the P2OS link
PTZ_MODELS = ("evi-d30", "evi-d70", "vc-c4")  # Sony EVI-D30/D31, EVI-D70 (VISCA), Canon VC-C4
MAX_SIM_PEOPLE = 50  # sim.people: more would fill the built-in buildings
PTZ_AUX_PORTS = {"aux": 1, "aux1": 1, "aux2": 2}  # camera.control on the robot's AUX port (P2OS)


class ConfigError(ValueError):
    """The configuration is invalid; the message says which key and why."""


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """This robot: motion limits of a Pioneer 2DX (ARIA p2dx.p defaults, MobileSim's model)
    and its known start pose in the team frame (m, degrees; simulation supplies its own)."""

    max_v_mps: float = 0.75
    max_w_radps: float = math.radians(100.0)
    accel_mps2: float = 0.3
    decel_mps2: float = 0.6
    radius_m: float = 0.26
    start_x_m: float = 0.0
    start_y_m: float = 0.0
    start_theta_deg: float = 0.0


@dataclass(frozen=True, slots=True)
class GameConfig:
    """Team-wide game settings; every robot must use the same values.

    ``capture_radius_m`` is the paper's r_s: capture when a pursuer is within r_s of the evader
    (0.8 m: larger than two Pioneer radii, so capture never needs contact).
    """

    game_id: str = "default"
    map: str = "corridor"  # the simulated world's building (--map); never read in robot mode
    prior_map: str | None = None  # a map the pursuers are given (--prior-map); None: blank maps
    explore_target: float = 0.9  # exploration-only games end at this explored fraction
    # the game's area, [x0, y0, x1, y1] in the team frame (m): the building's extent, where the
    # evader can be and plans may go on a blank map; left out, it grows with the team map (the
    # simulator sets it to the world map's extent)
    area_m: tuple[float, float, float, float] | None = None
    capture_radius_m: float = 0.8
    max_time_s: float = 300.0
    pursuer_speed_mps: float = 0.5
    evader_speed_mps: float = 0.4
    danger_distance_m: float = 4.0
    sighting_timeout_s: float = 6.0
    period_s: float = 0.1
    planning_resolution_m: float = 0.2
    clearance_margin_m: float = 0.12
    min_detection_confidence: float = 0.5
    policy: str = "improved-global-max"
    evader_policy: str = "limit-cycle"
    # the evader estimate: the JPDAF tracker over laser moving objects and marker sightings
    # (agent.estimation.tracking); false: the latest sighting with finite-difference velocity
    tracking: bool = True
    # how the evader knows where pursuers are: "laser" (its own laser through the tracker, as a
    # real evader) or "team" (the pursuers' shared states: omniscient; the smart evader's
    # worst case always uses them)
    evader_sensing: str = "laser"
    # whether the pursuers know each other's start poses: false (the default) puts every SLAM
    # frame at its configured start in one team frame; true (--unknown-starts) starts each
    # pursuer in its own frame, and the team's frames are found by map registration and
    # rendezvous before maps, poses and sightings are shared (agent.coordination.team_frames)
    unknown_starts: bool = False
    # unknown starts: the evidence a pursuer links frames by: map registration (the default),
    # rendezvous (seeing the teammate move), or both. Map registration alone: among walking
    # people a rendezvous fit was once wrong by 7 m (corridor seed 1, 10 people), and a wrong
    # merge is far worse than a late one; without people "map" linked as early and as well
    frame_sources: str = "map"
    # several evaders (issue 18): how many (evader/0..n-1), and each one's marker hue (OpenCV
    # hue 0-179, the band +-marker_hue_band around it; evader k wears marker_hues[k]). Yellow
    # first (the paper's marker), then hues apart from it, the posters' oranges and the
    # people's shirts (magenta, cyan, blue)
    evaders: int = 1
    marker_hues: tuple[int, ...] = (27, 150, 85, 120)
    marker_hue_band: int = 7
    # with several evaders, how the team splits: "assign" (Hungarian on travel time, each
    # evader's sub-team plays game.policy on its belief, the rest search the union) or "union"
    # (game.policy on the belief that some evader is in a cell, as for one evader)
    multi_policy: str = "assign"
    # ... and a pursuer left over once each tracked evader has one joins the tracked evader it
    # reaches soonest when that takes at most this long (s); else it searches for the unseen
    multi_join_s: float = 0.0


@dataclass(frozen=True, slots=True)
class SimConfig:
    """The simulated world: noise levels and sensor models (MobileSim-like defaults)."""

    seed: int = 0
    pursuers: int = 2
    odometry_error: float = 0.0075
    laser_beams: int = 181
    laser_fov_rad: float = math.pi
    laser_max_range_m: float = 8.0
    laser_noise_m: float = 0.005
    laser_period_s: float = 0.2
    camera_fov_rad: float = math.radians(60.0)
    camera_range_m: float = 8.0
    camera_period_s: float = 0.2
    detection_bearing_sigma_rad: float = math.radians(1.0)
    detection_range_sigma_m: float = 0.05
    map_resolution_m: float = 0.05
    watchdog_s: float = 2.0
    speed: float = 1.0
    base: str = "sim"
    laser: str = "sim"
    # rendered images through the marker detector, as on a robot; "oracle": the world's model
    detector: str = "camera"
    distractors: int = 4
    people: int = 0  # walkers in the world (sim_agent.world.people): laser and camera clutter, occluders


@dataclass(frozen=True, slots=True)
class LaserConfig:
    """This robot's SICK LMS 200/291 (robot mode; ``--laser`` overrides ``port``).

    ``port`` is a pyserial URL (``/dev/sicklms0``, ``rfc2217://host:port``, ``socket://host:port``)
    or ``"mobilesim"`` for MobileSim's laser over the P2OS link (which keeps MobileSim's own
    geometry: the other keys are for a SICK); left out, the robot has no laser unless ``--laser``
    names one. ``baud`` is the operating rate the driver switches the LMS to (bits/s): 38400 on
    RS-232, 500000 on RS-422 (9600 and 19200 also work). ``fov_deg`` (100 or 180) and
    ``resolution_deg`` (1, 0.5, or 0.25 at 100°) are the scan variant. ``units`` of the range
    values: ``"mm"`` (8.191 m maximum range), ``"cm"`` (81.91 m) or ``"dm"``. The mount is the
    scan centre on the robot: metres forward (``mount_x_m``) and left (``mount_y_m``) of the
    robot's centre of rotation, and the direction of the scan's 0° beam in degrees CCW from the
    robot's heading (``mount_theta_deg``).
    """

    port: str | None = None
    baud: int = 38400
    fov_deg: int = 180
    resolution_deg: float = 0.5
    units: str = "mm"
    mount_x_m: float = 0.0
    mount_y_m: float = 0.0
    mount_theta_deg: float = 0.0


@dataclass(frozen=True, slots=True)
class CameraConfig:
    """This robot's PTZ camera (robot mode; ``--camera`` overrides ``video``).

    ``video`` is the OpenCV ``VideoCapture`` source: a device index (``0``), a V4L2 path
    (``/dev/ptzcam0``) or a stream URL; left out, the robot has no camera unless ``--camera``
    names one. ``model``: ``"evi-d30"`` (Sony EVI-D30/D31), ``"evi-d70"`` (Sony EVI-D70) or
    ``"vc-c4"`` (Canon VC-C4). ``control`` is where the camera's serial control line is:
    ``"aux"`` (the robot's AUX1 port, through P2OS), ``"aux2"``, or a host serial port or
    pyserial URL (``/dev/ttyUSB1``; 9600 baud 8N1). Frames are delivered at ``width_px`` x
    ``height_px`` (pixels; resized if the capture gives another size). ``hfov_deg`` is the
    horizontal field of view at the widest zoom in degrees (left out: the model's datasheet
    value; calibrate it on the camera with its capture card). ``inverted_mount``: the camera hangs
    upside down. ``command_interval_s`` paces control commands (seconds; cameras are slow), and
    detections farther than ``max_range_m`` (metres) are dropped.
    """

    video: str | int | None = None
    model: str = "evi-d30"
    control: str = "aux"
    width_px: int = 320
    height_px: int = 240
    hfov_deg: float | None = None
    inverted_mount: bool = False
    command_interval_s: float = 0.3
    max_range_m: float = 8.0


@dataclass(frozen=True, slots=True)
class Config:
    """Everything one process needs; ``zenoh`` maps Zenoh config paths to JSON values."""

    game: GameConfig = field(default_factory=GameConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    zenoh: dict[str, Any] = field(default_factory=dict)
    laser: LaserConfig = field(default_factory=LaserConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)


_SECTIONS: dict[str, type] = {
    "game": GameConfig,
    "robot": RobotConfig,
    "sim": SimConfig,
    "laser": LaserConfig,
    "camera": CameraConfig,
}


def _key_types(cls: type) -> dict[str, tuple[type, ...]]:
    """The types each key of a section accepts (``X | None`` accepts X: TOML has no null)."""
    out: dict[str, tuple[type, ...]] = {}
    for name, hint in typing.get_type_hints(cls).items():
        members = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
        out[name] = tuple(t for t in members if t is not type(None))
    return out


def _accepts(kind: type, value: Any) -> bool:
    args = typing.get_args(kind)
    if typing.get_origin(kind) is tuple and len(args) == 2 and args[1] is Ellipsis:  # tuple[int, ...]
        return isinstance(value, (list, tuple)) and all(_accepts(args[0], v) for v in value)
    if typing.get_origin(kind) is tuple:  # a fixed-length tuple of floats: a TOML array
        n = len(typing.get_args(kind))
        return isinstance(value, (list, tuple)) and len(value) == n and all(_accepts(float, v) for v in value)
    if kind is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if kind in (int, str):
        return isinstance(value, kind) and not isinstance(value, bool)
    return isinstance(value, kind)


def _build(cls: type, table: dict[str, Any], where: str) -> Any:
    known = _key_types(cls)
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(known))})")
        kind = next((t for t in known[key] if _accepts(t, value)), None)
        if kind is None:
            expected = " or ".join(t.__name__ for t in known[key])
            raise ConfigError(f"{where}.{key}: expected {expected}, got {value!r}")
        args = typing.get_args(kind)
        if typing.get_origin(kind) is tuple and len(args) == 2 and args[1] is Ellipsis:
            value = tuple(args[0](v) for v in value)
        elif typing.get_origin(kind) is tuple:
            value = tuple(float(v) for v in value)
        kwargs[key] = float(value) if kind is float else value
    return cls(**kwargs)


def _laser_checks(la: LaserConfig) -> list[tuple[bool, str]]:
    bauds = ", ".join(map(str, LMS_BAUDS))
    fovs = sorted({f for f, _ in LMS_VARIANTS})
    at_fov = [r for f, r in LMS_VARIANTS if f == la.fov_deg]
    return [
        (
            la.port is None or la.port.strip() != "",
            "laser.port must be a serial port or URL, or 'mobilesim' (leave it out for no laser)",
        ),
        (
            la.baud in LMS_BAUDS,
            f"laser.baud = {la.baud} is not an LMS rate: one of {bauds} (38400 on RS-232, 500000 on RS-422)",
        ),
        (la.fov_deg in fovs, f"laser.fov_deg = {la.fov_deg}: the LMS scans 100 or 180 degrees"),
        (
            not at_fov or la.resolution_deg in at_fov,
            f"laser.resolution_deg = {la.resolution_deg:g} is not available at {la.fov_deg} degrees: "
            f"use {' or '.join(f'{r:g}' for r in at_fov)}",
        ),
        (la.units in LMS_UNITS, f"laser.units = {la.units!r}: one of {', '.join(LMS_UNITS)}"),
        (
            all(math.isfinite(v) and abs(v) <= 1.0 for v in (la.mount_x_m, la.mount_y_m)),
            "laser.mount_x_m and laser.mount_y_m are metres from the robot's centre (within 1 m)",
        ),
        (
            math.isfinite(la.mount_theta_deg) and abs(la.mount_theta_deg) <= 180.0,
            "laser.mount_theta_deg must be in [-180, 180] degrees",
        ),
    ]


def _camera_checks(c: CameraConfig) -> list[tuple[bool, str]]:
    video_ok = (
        c.video is None
        or (isinstance(c.video, int) and c.video >= 0)
        or (isinstance(c.video, str) and c.video.strip() != "")
    )
    control = c.control.strip().lower()
    return [
        (
            video_ok,
            "camera.video must be a device index (0), a V4L2 path or a stream URL "
            "(leave it out for no camera)",
        ),
        (c.model in PTZ_MODELS, f"camera.model = {c.model!r}: one of {', '.join(PTZ_MODELS)}"),
        (
            control in PTZ_AUX_PORTS or (control != "" and not control.startswith("aux")),
            f"camera.control = {c.control!r}: 'aux' (AUX1), 'aux2' or a serial port / pyserial URL",
        ),
        (
            0 < c.width_px <= 4096 and 0 < c.height_px <= 4096,
            "camera.width_px and camera.height_px must be in 1..4096 pixels",
        ),
        (
            c.hfov_deg is None or 0.0 < c.hfov_deg < 180.0,
            "camera.hfov_deg must be in (0, 180) degrees (leave it out for the model's value)",
        ),
        (c.command_interval_s > 0, "camera.command_interval_s must be positive"),
        (c.max_range_m > 0, "camera.max_range_m must be positive"),
    ]


def _hues_apart(hues: tuple[int, ...], band: int) -> bool:
    """Whether the hue bands are valid and pairwise apart (hue is circular, 180 a turn)."""
    if band < 0 or any(not 0 <= h <= 179 for h in hues):
        return False
    return all(min(abs(a - b), 180 - abs(a - b)) > 2 * band for i, a in enumerate(hues) for b in hues[i + 1:])


def validate(cfg: Config) -> Config:
    """Check ranges that would make a game meaningless, or that a driver cannot do; returns
    ``cfg`` unchanged."""
    g, r, s = cfg.game, cfg.robot, cfg.sim
    checks = [
        (g.capture_radius_m > 2 * r.radius_m * 0.5, "game.capture_radius_m must exceed a robot radius"),
        (g.max_time_s > 0, "game.max_time_s must be positive"),
        (0 < g.pursuer_speed_mps <= r.max_v_mps, "game.pursuer_speed_mps must be in (0, robot.max_v_mps]"),
        (0 < g.evader_speed_mps <= r.max_v_mps, "game.evader_speed_mps must be in (0, robot.max_v_mps]"),
        (0.01 <= g.period_s <= 1.0, "game.period_s must be in [0.01, 1] s"),
        (0.0 < g.explore_target <= 1.0, "game.explore_target must be in (0, 1]"),
        (
            g.area_m is None or (g.area_m[2] > g.area_m[0] and g.area_m[3] > g.area_m[1]),
            "game.area_m must be [x0, y0, x1, y1] with x1 > x0 and y1 > y0 (m)",
        ),
        (g.policy in PURSUIT_POLICIES, f"game.policy must be one of {', '.join(PURSUIT_POLICIES)}"),
        (
            g.evader_policy in EVADER_POLICIES,
            f"game.evader_policy must be one of {', '.join(EVADER_POLICIES)}",
        ),
        (
            g.evader_sensing in EVADER_SENSING,
            f"game.evader_sensing must be one of {', '.join(EVADER_SENSING)}",
        ),
        (
            not (g.unknown_starts and g.prior_map is not None),
            "game.unknown_starts needs blank maps: a pursuer given a prior map knows its frame"
            " (leave out game.prior_map / --prior-map)",
        ),
        (
            not (g.unknown_starts and (g.evader_sensing == "team" or g.evader_policy == "smart")),
            "game.unknown_starts: the evader must sense with its own laser (evader_sensing = laser,"
            " not the smart evader): the pursuers' shared poses are in frames it cannot place",
        ),
        (
            g.frame_sources in FRAME_SOURCES,
            f"game.frame_sources must be one of {', '.join(FRAME_SOURCES)}",
        ),
        (s.pursuers >= 1, "sim.pursuers must be at least 1"),
        (
            1 <= g.evaders <= len(g.marker_hues),
            f"game.evaders = {g.evaders}: 1 to len(game.marker_hues) = {len(g.marker_hues)} (one hue each)",
        ),
        (_hues_apart(g.marker_hues, g.marker_hue_band), "game.marker_hues must be in 0..179 and their"
         " bands (+-game.marker_hue_band) must not overlap: the detector tells evaders apart by hue"),
        (g.multi_policy in MULTI_POLICIES, f"game.multi_policy must be one of {', '.join(MULTI_POLICIES)}"),
        (s.laser_beams >= 2, "sim.laser_beams must be at least 2"),
        (s.speed > 0, "sim.speed must be positive"),
        (
            0 <= s.people <= MAX_SIM_PEOPLE,
            f"sim.people = {s.people}: the number of walkers must be in 0..{MAX_SIM_PEOPLE}",
        ),
        (s.base in SIM_BASES, f"sim.base must be one of {', '.join(SIM_BASES)}"),
        (s.laser in SIM_LASERS, f"sim.laser must be one of {', '.join(SIM_LASERS)}"),
        (s.detector in SIM_DETECTORS, f"sim.detector must be one of {', '.join(SIM_DETECTORS)}"),
        (not (s.laser == "mobilesim" and s.base != "p2os"), "sim.laser = mobilesim needs sim.base = p2os"),
        (
            g.game_id.replace("-", "").replace("_", "").isalnum(),
            "game.game_id must be alphanumeric (- and _ allowed)",
        ),
        *_laser_checks(cfg.laser),
        *_camera_checks(cfg.camera),
    ]
    for ok, msg in checks:
        if not ok:
            raise ConfigError(msg)
    return cfg


def load_config(path: str | Path | None, **overrides: dict[str, Any]) -> Config:
    """Load a TOML file (or defaults when ``path`` is None) and apply per-section overrides.

    ``overrides`` maps a section name to ``{key: value}`` (values of None are ignored), so the
    CLI can pass ``game={"seed": 3}`` without knowing the file.
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(p.read_text())
        except OSError as e:
            raise ConfigError(f"{p}: cannot read config: {e.strerror}") from e
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: invalid TOML: {e}") from e
    unknown = set(data) - set(_SECTIONS) - {"zenoh"}
    if unknown:
        raise ConfigError(f"unknown config section(s): {', '.join(sorted(unknown))}")
    sections: dict[str, Any] = {}
    for name, cls in _SECTIONS.items():
        table = dict(data.get(name, {}))
        table.update({k: v for k, v in overrides.get(name, {}).items() if v is not None})
        sections[name] = _build(cls, table, name)
    zen = data.get("zenoh", {})
    if not isinstance(zen, dict):
        raise ConfigError("[zenoh] must be a table of config paths")
    return validate(Config(zenoh=dict(zen), **sections))


def with_overrides(cfg: Config, section: str, **values: Any) -> Config:
    """A copy of ``cfg`` with some keys of one section replaced (None values ignored)."""
    current = getattr(cfg, section)
    changes = {k: v for k, v in values.items() if v is not None}
    return validate(dataclasses.replace(cfg, **{section: dataclasses.replace(current, **changes)}))
