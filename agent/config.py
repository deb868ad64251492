"""Configuration: frozen dataclasses, loaded from TOML and validated in one place.

A config file has a ``[game]`` table (shared by the team), a ``[robot]`` table (this robot's
limits and start pose), ``[sim]`` for the simulated world and ``[zenoh]`` whose keys are Zenoh
config paths (``"scouting/multicast/enabled" = false``). Unknown keys are errors, so a typo
never silently falls back to a default. Command-line flags override file values.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

PURSUIT_POLICIES = ("global-max", "local-max", "improved-global-max", "assigned-global-max")
EVADER_POLICIES = ("limit-cycle", "static", "random", "smart")
SIM_BASES = ("sim", "p2os")  # simulated base driver, or the real P2OS driver on an emulated robot
SIM_LASERS = ("sim", "mobilesim", "sick")  # simulated, MobileSim's laser over P2OS, emulated SICK LMS
SIM_DETECTORS = ("oracle", "camera")  # the world's detector model, or rendered images + marker detection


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
    map: str = "corridor"
    capture_radius_m: float = 0.8
    max_time_s: float = 300.0
    pursuer_speed_mps: float = 0.5
    evader_speed_mps: float = 0.4
    danger_distance_m: float = 4.0
    sighting_timeout_s: float = 6.0
    period_s: float = 0.1
    planning_resolution_m: float = 0.2
    clearance_margin_m: float = 0.12
    search_spacing_m: float = 3.0
    min_detection_confidence: float = 0.5
    policy: str = "improved-global-max"
    evader_policy: str = "limit-cycle"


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
    detector: str = "oracle"
    distractors: int = 4


@dataclass(frozen=True, slots=True)
class Config:
    """Everything one process needs; ``zenoh`` maps Zenoh config paths to JSON values."""

    game: GameConfig = field(default_factory=GameConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    zenoh: dict[str, Any] = field(default_factory=dict)


_SECTIONS: dict[str, type] = {"game": GameConfig, "robot": RobotConfig, "sim": SimConfig}


def _build(cls: type, table: dict[str, Any], where: str) -> Any:
    known = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in table.items():
        if key not in known:
            raise ConfigError(f"{where}: unknown key {key!r} (known: {', '.join(sorted(known))})")
        default = getattr(cls(), key)
        if isinstance(default, bool) or not isinstance(default, (int, float, str)):
            ok = isinstance(value, type(default))
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        else:
            ok = isinstance(value, type(default)) and not isinstance(value, bool)
        if not ok:
            raise ConfigError(f"{where}.{key}: expected {type(default).__name__}, got {value!r}")
        kwargs[key] = float(value) if isinstance(default, float) else value
    return cls(**kwargs)


def validate(cfg: Config) -> Config:
    """Check ranges that would make a game meaningless; returns ``cfg`` unchanged."""
    g, r, s = cfg.game, cfg.robot, cfg.sim
    checks = [
        (g.capture_radius_m > 2 * r.radius_m * 0.5, "game.capture_radius_m must exceed a robot radius"),
        (g.max_time_s > 0, "game.max_time_s must be positive"),
        (0 < g.pursuer_speed_mps <= r.max_v_mps, "game.pursuer_speed_mps must be in (0, robot.max_v_mps]"),
        (0 < g.evader_speed_mps <= r.max_v_mps, "game.evader_speed_mps must be in (0, robot.max_v_mps]"),
        (0.01 <= g.period_s <= 1.0, "game.period_s must be in [0.01, 1] s"),
        (g.policy in PURSUIT_POLICIES, f"game.policy must be one of {', '.join(PURSUIT_POLICIES)}"),
        (
            g.evader_policy in EVADER_POLICIES,
            f"game.evader_policy must be one of {', '.join(EVADER_POLICIES)}",
        ),
        (s.pursuers >= 1, "sim.pursuers must be at least 1"),
        (s.laser_beams >= 2, "sim.laser_beams must be at least 2"),
        (s.speed > 0, "sim.speed must be positive"),
        (s.base in SIM_BASES, f"sim.base must be one of {', '.join(SIM_BASES)}"),
        (s.laser in SIM_LASERS, f"sim.laser must be one of {', '.join(SIM_LASERS)}"),
        (s.detector in SIM_DETECTORS, f"sim.detector must be one of {', '.join(SIM_DETECTORS)}"),
        (not (s.laser == "mobilesim" and s.base != "p2os"), "sim.laser = mobilesim needs sim.base = p2os"),
        (
            g.game_id.replace("-", "").replace("_", "").isalnum(),
            "game.game_id must be alphanumeric (- and _ allowed)",
        ),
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
