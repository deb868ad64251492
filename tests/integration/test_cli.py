"""The command line: help, argument errors, config errors, lock-step result JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.cli import main
from agent.config import ConfigError, load_config


def test_help_explains_the_modes(capsys: pytest.CaptureFixture[str]) -> None:
    """--help names the modes and the Zenoh and Rerun flags."""
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for flag in (
        "--sim",
        "--lockstep",
        "--world-only",
        "--connect",
        "--no-multicast-scouting",
        "--spawn",
        "--save",
        "--result-json",
        "--map",
        "--pursuers",
    ):
        assert flag in text


@pytest.mark.parametrize(
    "argv",
    [["--role", "pursuer"], ["--world-only"], ["--sim", "--lockstep", "--role", "pursuer", "--id", "1"], []],
)
def test_inconsistent_arguments_exit_2(argv: list[str]) -> None:
    """Contradictory or missing mode flags are usage errors (exit 2)."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2


def test_missing_map_is_a_clear_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """A map that does not exist gives exit 2 and a message naming it."""
    assert main(["--sim", "--lockstep", "--map", str(tmp_path / "none.map")]) == 2
    assert "none.map" in capsys.readouterr().err


def test_config_file_errors_name_the_key(tmp_path: Path) -> None:
    """Unknown keys and wrong types in a TOML config are refused with the key's name."""
    p = tmp_path / "c.toml"
    p.write_text("[game]\ncapture_radius = 1.0\n")
    with pytest.raises(ConfigError, match="capture_radius"):
        load_config(p)
    p.write_text("[sim]\npursuers = 'two'\n")
    with pytest.raises(ConfigError, match=r"sim\.pursuers"):
        load_config(p)
    p.write_text("[game]\ncapture_radius_m = 1.2\n[zenoh]\n'scouting/multicast/enabled' = false\n")
    cfg = load_config(p, game={"max_time_s": 50.0})
    assert cfg.game.capture_radius_m == 1.2 and cfg.game.max_time_s == 50.0
    assert cfg.zenoh == {"scouting/multicast/enabled": False}


def test_lockstep_writes_the_result_json(tmp_path: Path) -> None:
    """--result-json holds the documented fields; exit code follows capture/time-out."""
    out = tmp_path / "r.json"
    code = main(["--sim", "--lockstep", "--seed", "3", "--max-time", "20", "--result-json", str(out)])
    r = json.loads(out.read_text())
    assert code == (0 if r["captured"] else 1)
    for key in (
        "captured",
        "capture_time_s",
        "captured_by",
        "sim_time_s",
        "robot_wall_collisions",
        "robot_robot_collisions",
        "min_pursuer_separation_m",
        "path_length_m",
        "seed",
        "map",
        "version",
    ):
        assert key in r
    assert r["seed"] == 3 and r["map"] == "corridor"


def test_missing_robot_port_is_a_clear_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """Robot mode on a port that does not exist exits 2 and names the port."""
    port = str(tmp_path / "ttyPIONEER")
    argv = ["--role", "pursuer", "--id", "1", "--base", port, "--laser", "mobilesim",
            "--no-multicast-scouting"]
    assert main(argv) == 2
    assert "ttyPIONEER" in capsys.readouterr().err


def test_save_map_writes_each_pursuers_slam_team_map_as_a_ros_map(tmp_path: Path) -> None:
    """--save-map after a short lock-step game: one ROS map per pursuer that loads back, with
    walls and free space where the corridor is (the start of pursuer 1 is free)."""
    from agent.maps.grid import FREE, OCCUPIED
    from agent.maps.loader import load_map
    from agent.maps.ros import load_ros_map

    argv = ["--sim", "--lockstep", "--seed", "3", "--max-time", "15", "--save-map", str(tmp_path / "m.yaml")]
    code = main(argv)
    assert code in (0, 1)
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == ["m.pursuer1.pgm", "m.pursuer1.yaml", "m.pursuer2.pgm", "m.pursuer2.yaml"]
    grid = load_ros_map(tmp_path / "m.pursuer1.yaml")
    home = load_map("corridor").pose("pursuer1")
    assert home is not None
    col = int((home.x_m - grid.origin_x_m) / grid.resolution_m)
    row = int((home.y_m - grid.origin_y_m) / grid.resolution_m)
    assert grid.data[row, col] == FREE
    assert (grid.data == OCCUPIED).sum() > 200 and (grid.data == FREE).sum() > 2000


@pytest.mark.parametrize(
    ("module", "absent"),
    [
        ("agent.cli", ("numpy", "scipy", "cv2", "zenoh", "rerun")),  # --help needs none of them
        ("agent.robot", ("rerun", "matplotlib")),  # a robot without a viewer never loads Rerun
        ("sim_agent.run.launcher", ("rerun", "matplotlib")),
    ],
)
def test_imports_stay_lazy(module: str, absent: tuple[str, ...]) -> None:
    """What a module loads at import (a fresh interpreter): the heavy libraries it must not."""
    import subprocess
    import sys

    code = f"import sys, {module}; print(' '.join(m for m in {absent!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == ""
