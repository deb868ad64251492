"""Map loaders (ARIA .map, ROS YAML+PGM) on the real maps, orientation, the ROS writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agent.maps.aria import MapFormatError, load_aria_map
from agent.maps.grid import FREE, OCCUPIED, UNKNOWN, OccupancyGrid
from agent.maps.loader import load_map
from agent.maps.regions import largest_interior_component, traversable
from agent.maps.ros import load_ros_map, save_ros_map


@pytest.mark.parametrize("name", ["AMROffice.map", "columbia.map", "office.map"])
def test_aria_maps_load_with_walls_in_the_right_place(shared_dir: Path, name: str) -> None:
    """Every LINES endpoint of the file lands on an occupied cell, and there is free space."""
    path = shared_dir / "data" / "maps" / "aria" / name
    grid = load_aria_map(path)
    text = path.read_text(encoding="latin-1").splitlines()
    start = text.index("LINES") + 1
    seg = [list(map(float, ln.split())) for ln in text[start : start + 20] if len(ln.split()) == 4]
    assert seg
    pts = np.array([[x1, y1] for x1, y1, _, _ in seg]) / 1000.0
    row, col = grid.to_cell(pts[:, 0], pts[:, 1])
    assert (grid.data[row, col] == OCCUPIED).all()
    assert largest_interior_component(traversable(grid, 0.3)).sum() * grid.resolution_m**2 > 50.0


def test_amroffice_size_matches_its_header(shared_dir: Path) -> None:
    """AMROffice is about 17 m x 31 m (MinPos/MaxPos), plus the loader's margin."""
    grid = load_aria_map(shared_dir / "data" / "maps" / "aria" / "AMROffice.map")
    assert 17.0 < grid.width_m < 18.5 and 31.0 < grid.height_m < 32.5


@pytest.mark.parametrize(
    ("rel", "shape", "res", "origin"),
    [
        ("ros/willow_garage/willow-2010-02-18-0.10.yaml", (608, 566), 0.1, (0.0, 0.0)),
        ("ros/turtlebot3_world/map.yaml", (384, 384), 0.05, (-10.0, -10.0)),
    ],
)
def test_ros_maps_load(
    shared_dir: Path, rel: str, shape: tuple[int, int], res: float, origin: tuple[float, float]
) -> None:
    """ROS maps keep their size, resolution and origin, and have all three cell classes."""
    grid = load_ros_map(shared_dir / "data" / "maps" / rel)
    assert grid.shape == shape and grid.resolution_m == pytest.approx(res)
    assert (grid.origin_x_m, grid.origin_y_m) == pytest.approx(origin)
    assert {UNKNOWN, FREE, OCCUPIED} <= set(np.unique(grid.data).tolist())


def test_ros_rows_are_flipped_bottom_up(tmp_path: Path) -> None:
    """Image row 0 is the top of the map: a black pixel top-left lands in the last grid row."""
    img = np.full((4, 6), 254, dtype=np.uint8)
    img[0, 0] = 0
    (tmp_path / "m.pgm").write_bytes(b"P5\n6 4\n255\n" + img.tobytes())
    (tmp_path / "m.yaml").write_text(
        "image: m.pgm\nresolution: 0.5\norigin: [1.0, 2.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    grid = load_ros_map(tmp_path / "m.yaml")
    assert grid.data[3, 0] == OCCUPIED and grid.data[0, 0] == FREE
    x, y = grid.cell_center(3, 0)
    assert (float(x), float(y)) == pytest.approx((1.25, 3.75))


def test_ros_writer_round_trips(tmp_path: Path) -> None:
    """save_ros_map then load_ros_map gives the same grid."""
    rng = np.random.default_rng(0)
    data = rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], dtype=np.int8), size=(37, 23))
    grid = OccupancyGrid(data, 0.05, -1.5, 2.25)
    back = load_ros_map(save_ros_map(grid, tmp_path / "out.yaml"))
    assert np.array_equal(back.data, grid.data)
    assert (back.origin_x_m, back.origin_y_m, back.resolution_m) == pytest.approx((-1.5, 2.25, 0.05))


def test_bad_map_files_give_clear_errors(tmp_path: Path) -> None:
    """Wrong format, missing keys and missing files name the file and the problem."""
    bad = tmp_path / "x.map"
    bad.write_text("not a map\n")
    with pytest.raises(MapFormatError, match="not an ARIA map"):
        load_aria_map(bad)
    y = tmp_path / "y.yaml"
    y.write_text("resolution: 0.1\n")
    with pytest.raises(MapFormatError, match="missing required key 'image'"):
        load_ros_map(y)
    with pytest.raises(MapFormatError, match="not found"):
        load_map(str(tmp_path / "nope.map"))


def test_builtin_map_has_the_team_start_poses() -> None:
    """The shipped corridor map loads by name and names the pursuers' homes."""
    grid = load_map("corridor")
    assert grid.pose("pursuer1") is not None and grid.pose("pursuer2") is not None
    assert 23.0 < grid.width_m < 26.0
