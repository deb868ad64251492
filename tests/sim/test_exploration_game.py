"""Exploration-only games (``game.evader_policy = none``): no evader, the world ends the game
when the team's map covers ``game.explore_target`` of the building."""

from __future__ import annotations

import json
from dataclasses import asdict

from agent.config import load_config
from agent.types import Role
from sim_agent.run.launcher import EXIT_CAPTURE, EXIT_TIMEOUT, exit_code, summary
from sim_agent.run.lockstep import LockstepGame
from sim_agent.world import scenario
from sim_agent.world.referee import GameResult


def game(target: float, max_time_s: float, localization: str, pursuers: int = 2) -> LockstepGame:
    cfg = load_config(
        None,
        sim={"seed": 0, "pursuers": pursuers},
        game={"evader_policy": "none", "explore_target": target, "max_time_s": max_time_s},
    )
    return LockstepGame(cfg, localization=localization)


def test_slam_pursuers_explore_the_corridor_to_the_target() -> None:
    g = game(0.3, 60.0, "slam")
    assert all(r.role is Role.PURSUER for r in g.world.robots) and len(g.world.robots) == 2
    assert Role.EVADER not in {r.role for r in g.runners}
    result = g.run()
    r = asdict(result)
    assert r["reason"] == "explored" and r["announced_by"] == "world/0"
    assert r["captured"] is False and r["capture_time_s"] is None and r["true_distance_m"] is None
    assert r["explore_time_s"] is not None and 0.0 < r["explore_time_s"] < 60.0
    assert r["sim_time_s"] >= r["explore_time_s"]
    assert 0.3 <= r["explored_fraction"] < 1.0
    assert r["prior_map"] is None
    assert set(r["explored_fraction_at"]) == {"30", "60", "120", "300"}
    assert all(r["explored_fraction_at"][k] is None for k in ("60", "120", "300"))
    assert set(r["path_length_m"]) == {"pursuer/1", "pursuer/2"}
    # the announcement reaches the launcher: goal reached, exit 0, and the summary says so
    assert exit_code(result) == EXIT_CAPTURE
    assert "explored 30% at" in summary(result, 0.3)
    # the result file round-trips (the multi-process launcher reads it back)
    assert GameResult(**json.loads(result.to_json())) == result


def test_exploration_game_times_out_and_records_the_marks() -> None:
    """A target one pursuer cannot reach in 30.2 s: time-out (exit 1), the 30 s snapshot taken,
    no explore time."""
    g = game(1.0, 30.2, "truth", pursuers=1)
    result = g.run()
    assert result.reason == "timeout" and result.explore_time_s is None
    at = result.explored_fraction_at
    # (a cell seen free can turn unknown again when a later hit lands next to it: a fraction
    # that is not monotone by a hair)
    assert at["30"] is not None and 0.0 < at["30"] <= result.explored_fraction + 0.01
    assert result.explored_fraction < 1.0
    assert at["60"] is None
    assert exit_code(result) == EXIT_TIMEOUT
    assert "not explored to 100%" in summary(result, 1.0)


def test_no_evader_plays_in_an_exploration_game() -> None:
    """The team of a game (what every run mode starts) has the evader only when one plays."""
    explore = load_config(None, sim={"pursuers": 3}, game={"evader_policy": "none"})
    pursuit = load_config(None, sim={"pursuers": 3})
    assert [str(r) for r in scenario.game_team(explore)] == ["pursuer/1", "pursuer/2", "pursuer/3"]
    assert [str(r) for r in scenario.game_team(pursuit)][-1] == "evader/0"
    assert scenario.exploration_only(explore) and not scenario.exploration_only(pursuit)
