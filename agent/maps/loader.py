"""Open any supported map file by its suffix, and the maps shipped with the package."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from agent.maps.aria import MapFormatError, load_aria_map
from agent.maps.grid import OccupancyGrid
from agent.maps.ros import load_ros_map

BUILTIN_MAPS = ("corridor",)


def resolve_map_path(spec: str) -> Path:
    """A built-in map name (``corridor``) or a path to an existing ``.map``/``.yaml`` file."""
    if spec in BUILTIN_MAPS:
        return Path(str(resources.files("agent.maps") / "builtin" / f"{spec}.map"))
    path = Path(spec)
    if not path.is_file():
        raise MapFormatError(
            f"map {spec!r} not found: give a built-in name ({', '.join(BUILTIN_MAPS)}) "
            "or a path to an ARIA .map or ROS .yaml file"
        )
    return path


def load_map(spec: str, resolution_m: float = 0.05) -> OccupancyGrid:
    """Load a map by built-in name or path; ARIA maps are rasterised at ``resolution_m``."""
    path = resolve_map_path(spec)
    suffix = path.suffix.lower()
    if suffix == ".map":
        return load_aria_map(path, resolution_m=resolution_m)
    if suffix in (".yaml", ".yml"):
        return load_ros_map(path)
    raise MapFormatError(f"{path}: unknown map type {suffix!r} (expected .map or .yaml)")
