"""The paper's scenario end to end: pursuers that start on blank maps, and what they are given."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import agent.maps.loader
import agent.robot
import agent.wiring
from agent.cli import main
from agent.config import load_config
from agent.types import Role
from sim_agent.run.lockstep import LockstepGame


@pytest.mark.slow  # a few seconds: the fast tier stays under two minutes
def test_a_blank_map_game_captures_on_the_map_the_team_builds() -> None:
    """Lock-step, ground-truth poses: the pursuers hold no map but their own, plan on it and
    capture; the world scores the team map they built."""
    cfg = load_config(None, game={"max_time_s": 120.0}, sim={"seed": 0})
    game = LockstepGame(cfg, localization="truth")
    pursuers = [r for rid, r in game.runners.items() if rid.role is Role.PURSUER]
    assert all(r.state.ctx.grid is None and r.state.ctx.blank for r in pursuers)
    result = game.run()
    assert result.captured and result.prior_map is None
    assert result.robot_robot_collisions == 0 and result.robot_wall_collisions == 0
    assert result.explored_fraction is not None and 0.2 < result.explored_fraction <= 1.0
    for r in pursuers:  # the map they planned on grew past the blank square they started on
        assert r.state.world.blank and r.state.world.built_s > 0.0
        assert r.state.world.grid.name == "team"


def test_robot_mode_without_a_prior_map_never_loads_a_map(monkeypatch: pytest.MonkeyPatch) -> None:
    """``pe-agent --role pursuer --id 1`` on a robot: no map is loaded (not the built-in one),
    the agent is built on a blank map."""
    loaded: list[str] = []
    built: list[Any] = []

    def no_load(spec: str, *a: object, **k: object) -> None:
        loaded.append(spec)
        raise AssertionError("robot mode loaded a map")

    def stop_here(mode: object, config: object, me: object, grid: object, *a: object, **k: object) -> None:
        built.append(grid)
        raise KeyboardInterrupt

    monkeypatch.setattr(agent.wiring, "load_map", no_load)
    monkeypatch.setattr(agent.maps.loader, "load_map", no_load)
    monkeypatch.setattr(agent.robot, "build_runner", stop_here)
    argv = ["--role", "pursuer", "--id", "1", "--base", "socket://127.0.0.1:9", "--localization",
            "odometry", "--no-multicast-scouting"]
    assert main(argv) == 2  # stopped (KeyboardInterrupt) right where the runner would be built
    assert built == [None] and loaded == []


def test_a_bad_prior_map_is_one_clear_error(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    """A missing or malformed --prior-map: exit 2 and one line naming the file, before any
    game is played."""
    assert main(["--sim", "--lockstep", "--prior-map", str(tmp_path / "gone.map")]) == 2
    assert "gone.map" in capsys.readouterr().err
    bad = tmp_path / "bad.map"
    bad.write_text("this is not an ARIA map\n")
    assert main(["--sim", "--lockstep", "--prior-map", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.map" in err and "Traceback" not in err


def test_the_evader_on_a_robot_needs_its_map(capsys: pytest.CaptureFixture[str]) -> None:
    """The evader plays on a map of its building: on a robot without --prior-map, exit 2."""
    argv = ["--role", "evader", "--id", "0", "--base", "socket://127.0.0.1:9", "--localization",
            "odometry", "--no-multicast-scouting"]
    assert main(argv) == 2
    assert "--prior-map" in capsys.readouterr().err


def test_map_is_refused_on_a_robot() -> None:
    """--map is the simulated world's building; on a robot it is a usage error."""
    with pytest.raises(SystemExit) as e:
        main(["--role", "pursuer", "--id", "1", "--base", "/dev/null", "--map", "corridor"])
    assert e.value.code == 2
